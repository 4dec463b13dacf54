"""OCP transcription for any System: multiple shooting, RK4 substeps, free final time, IPOPT.

The decision vector is exactly the paper's trajectory vector: all knot states (knot by knot), the
N - 1 controls, then tf. The NLP is built ONCE (per worker) with the initial state and the goal
target as NLP parameters, one interval's SX function mapped over the knots; one IPOPT solver is
made for cold starts and one for warm starts (primal + bound and constraint multipliers,
``warm_start_init_point``, small ``mu_init`` and bound pushes). Neither solver object is
picklable: build a ``Transcription`` inside each worker.

    min  time_weight * tf + sum_k dt * u_k' R u_k,      dt = tf / (N - 1)
    s.t. x_0 = x0,  x_{k+1} = RK4^substeps(x_k, u_k, dt),  x_N[i] = target[i] (target[i] not None)
         u_lower <= u_k <= u_upper,  x_lower <= x_k <= x_upper,  tf in tf_bounds
         h(x) >= 0 at every knot and RK4 substep state (the OCP's ``path_constraints``, if any)
"""

from __future__ import annotations

import os
import re
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from optimal_control.system import System, rk4

#: The NLP solvers a plan can be polished with (the generator uses IPOPT).
SOLVERS = ("ipopt", "fatrop")

#: IPOPT return statuses that count as converged.
CONVERGED = frozenset({"Solve_Succeeded"})

COLD_OPTIONS = {
    "ipopt.print_level": 0,
    "print_time": False,
    "record_time": False,
    "ipopt.sb": "yes",
    "ipopt.linear_solver": "mumps",
    "ipopt.max_iter": 1000,
    "ipopt.tol": 1e-8,
}

WARM_OPTIONS = {
    **COLD_OPTIONS,
    "ipopt.warm_start_init_point": "yes",
    "ipopt.mu_init": 1e-4,
    "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_bound_frac": 1e-6,
    "ipopt.warm_start_slack_bound_push": 1e-6,
    "ipopt.warm_start_slack_bound_frac": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6,
    "ipopt.max_iter": 300,
}


#: A polish from a guess near the optimum (a learned prediction, no multipliers): the warm start
#: with zero multipliers, the barrier parameter and the pushes off the bounds small enough that
#: an exact solution comes back in 1-4 iterations, and the barrier adapted to the iterate (from
#: the MoE's guesses of the quadrotor, whose path constraints the guesses cross: 10 iterations
#: against 16 with the monotone barrier, and 3 more of 100 states reach the optimum).
# the planner's solves run inside rollouts, thousands of them: a guess that meets a NaN or an
# inf fails and its status says so, instead of one stderr line per failed evaluation
POLISH_OPTIONS = {**WARM_OPTIONS, "ipopt.mu_init": 1e-9, "ipopt.mu_strategy": "adaptive",
                  "show_eval_warnings": False,
                  **{f"ipopt.warm_start_{k}": 1e-9 for k in (
                      "bound_push", "bound_frac", "slack_bound_push", "slack_bound_frac",
                      "mult_bound_push")}}

#: A polish that starts from a nearby optimum's multipliers (``MultiplierMemory``): those steps
#: are no longer short, so the monotone barrier from 1e-9 takes fewer iterations than the
#: adaptive one, and IPOPT stops at a scaled KKT error of 1e-4 (the quadrotor's MoE guesses, 600
#: validation states outside the planner benchmark's: 4 iterations against 6 at 1e-8, the same
#: costs within 0.1 %; the constraints then hold to IPOPT's constr_viol_tol, 1e-4).
MULTIPLIER_POLISH_OPTIONS = {**POLISH_OPTIONS, "ipopt.mu_strategy": "monotone",
                             "ipopt.tol": 1e-4}


@dataclass
class SolveResult:
    """One IPOPT solve. ``z`` is the trajectory vector (paper layout)."""

    status: str
    converged: bool
    cost: float
    iterations: int
    time: float
    z: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray


def goal_terminal(goal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A goal's NLP parameter target (0 where free) and the bounds of x_N - target (free
    entries unbounded)."""
    free = np.array([v is None for v in goal.target])
    target = np.array([0.0 if v is None else float(v) for v in goal.target])
    return target, np.where(free, -np.inf, 0.0), np.where(free, np.inf, 0.0)


def interval_function(system: System):
    """One interval of the OCP as an SX function ``(x, u, h) -> (x_end, H)``: the state after
    ``substeps`` RK4 steps of size h with u held, and the path constraints (H >= 0) at each
    substep's start (empty without path constraints)."""
    import casadi as ca

    f, path_fn = system.dynamics_function(), system.path_function()
    x, u, h = ca.SX.sym("x", system.nx), ca.SX.sym("u", system.nu), ca.SX.sym("h")
    x_end, path = x, []
    for _ in range(system.ocp.substeps):
        if path_fn is not None:
            path.append(path_fn(x_end))
        x_end = rk4(f, x_end, u, h)
    return ca.Function("interval", [x, u, h], [x_end, ca.vertcat(*path)])


def build_nlp(system: System) -> dict:
    """The OCP's NLP as CasADi's ``{"x", "p", "f", "g"}``: ``x`` the trajectory vector, ``p``
    (x0, target), ``g`` the initial, gap and terminal constraints, then the path constraints."""
    import casadi as ca

    o = system.ocp
    nx, nu, N = system.nx, system.nu, o.n_knots
    path_fn = system.path_function()
    # one interval is one SX function mapped over the knots: the generated code holds its
    # derivatives once, not N - 1 times, so it compiles in seconds and its Hessian evaluates
    # several times faster
    interval = interval_function(system)

    w = ca.MX.sym("w", system.trajectory_dim)
    p = ca.MX.sym("p", 2 * nx)  # x0, target (free entries are ignored through the bounds)
    X = ca.reshape(w[: N * nx], nx, N)
    U = ca.reshape(w[N * nx : N * nx + (N - 1) * nu], nu, N - 1)
    tf = w[-1]
    dt = tf / (N - 1)
    X_end, H = interval.map(N - 1)(X[:, : N - 1], U, dt / o.substeps)
    J = o.time_weight * tf + dt * ca.dot(ca.DM(o.control_weights), ca.sum2(U**2))
    g = [X[:, 0] - p[:nx], ca.vec(X_end - X[:, 1:]), X[:, N - 1] - p[nx:]]
    if path_fn is not None:
        g += [ca.vec(H), path_fn(X[:, N - 1])]
    return {"x": w, "p": p, "f": J, "g": ca.vertcat(*g)}


class Transcription:
    """The NLP of ``system``'s OCP, built once, solved for any (x0, goal, initial guess).

    Args:
        system: the System.
        library: the NLP compiled by ``compile_library``; without one (or when it does not
            load) CasADi interprets the NLP. ``self.jit`` tells which.
        options: extra IPOPT/nlpsol options for both solvers (over the system's
            ``ocp.ipopt_options``).
    """

    def __init__(self, system: System, *, library: str | None = None,
                 options: dict | None = None):
        self.system = system
        o = system.ocp
        nx, nu, N = system.nx, system.nu, o.n_knots
        self.nx, self.nu, self.N = nx, nu, N
        self.nw = system.trajectory_dim
        nlp = build_nlp(system)
        n_eq = (N + 1) * nx
        self.ng = nlp["g"].shape[0]

        u_lo, u_hi = o.plan_bounds()  # the control margin is left to the feedback
        lbx = np.concatenate([np.tile(o.x_lower, N), np.tile(u_lo, N - 1), [o.tf_bounds[0]]])
        ubx = np.concatenate([np.tile(o.x_upper, N), np.tile(u_hi, N - 1), [o.tf_bounds[1]]])
        self.lbx, self.ubx = lbx.astype(float), ubx.astype(float)
        # per goal: parameter target (0 where free) and terminal constraint bounds
        self.goal_targets, self.goal_lbg, self.goal_ubg = [], [], []
        for goal in o.goals:
            t, lower, upper = goal_terminal(goal)
            lb = np.zeros(self.ng)
            ub = np.zeros(self.ng)
            lb[n_eq - nx:n_eq], ub[n_eq - nx:n_eq] = lower, upper
            ub[n_eq:] = np.inf  # the path constraints h >= 0
            self.goal_targets.append(t)
            self.goal_lbg.append(lb)
            self.goal_ubg.append(ub)

        extra = {**system.ocp.ipopt_options, **(options or {})}
        self.nlp = nlp
        self._extra = extra
        self._polish = {}  # polish solvers by (iteration cap, multipliers given)
        self._rollout = None
        self.library = library
        try:
            self._cold = self.nlpsol("cold", COLD_OPTIONS)
        except Exception:  # a library that does not load: the interpreted functions still work
            self.library = None
            self._cold = self.nlpsol("cold", COLD_OPTIONS)
        self._warm = self.nlpsol("warm", WARM_OPTIONS)
        self.jit = self.library is not None

    def nlpsol(self, name: str, options: dict):
        """An IPOPT solver of this NLP with ``options`` (the system's over them): the compiled
        library's functions, else the graph expanded for CasADi's SX virtual machine (which
        interprets it ~2x faster than the mapped graph)."""
        import casadi as ca

        if self.library is not None:
            return ca.nlpsol(name, "ipopt", self.library, {**options, **self._extra})
        return ca.nlpsol(name, "ipopt", self.nlp, {**options, "expand": True, **self._extra})

    # -----------------------------------------------------------------------------------------
    def guess(self, x0, goal: int, guess: str) -> np.ndarray:
        """The system's cold initial guess as a trajectory vector."""
        s = self.system
        if s.ocp.initial_guess == "rollout":
            if self._rollout is None:
                from optimal_control.guesses import RolloutGuess

                self._rollout = RolloutGuess(s)
            X, U, tf = self._rollout(x0, goal, guess)
        else:
            X, U, tf = s.ocp.cold_start(np.asarray(x0, float), s.ocp.goals[goal], guess, self.N)
        w0 = s.pack(X, U, tf)
        return np.clip(w0, self.lbx, self.ubx)

    def solve(self, x0, goal: int, w0, lam_x0=None, lam_g0=None, *, solver=None) -> SolveResult:
        """Solve from primal ``w0``; with multipliers, the warm-start solver is used."""
        warm = lam_x0 is not None and lam_g0 is not None
        solver = solver or (self._warm if warm else self._cold)
        args = dict(
            x0=np.asarray(w0, float), p=np.concatenate([np.asarray(x0, float),
                                                        self.goal_targets[goal]]),
            lbx=self.lbx, ubx=self.ubx, lbg=self.goal_lbg[goal], ubg=self.goal_ubg[goal],
        )
        if warm:
            args["lam_x0"] = np.asarray(lam_x0, float)
            args["lam_g0"] = np.asarray(lam_g0, float)
        t0 = time.perf_counter()
        try:
            sol = solver(**args)
            stats = solver.stats()
            status = str(stats.get("return_status", "unknown"))
        except RuntimeError as exc:  # an evaluation error inside IPOPT
            status = "exception: " + " ".join(str(exc).split())[:80]
            return SolveResult(status, False, float("inf"), 0, time.perf_counter() - t0,
                               np.full(self.nw, np.nan), np.zeros(self.nw), np.zeros(self.ng))
        elapsed = time.perf_counter() - t0
        z = np.asarray(sol["x"]).ravel()
        cost = float(sol["f"])
        ok = status in CONVERGED and bool(np.all(np.isfinite(z))) and np.isfinite(cost)
        return SolveResult(
            status=status, converged=ok, cost=cost if ok else float("inf"),
            iterations=int(stats.get("iter_count", 0)), time=elapsed, z=z,
            lam_x=np.asarray(sol["lam_x"]).ravel(), lam_g=np.asarray(sol["lam_g"]).ravel(),
        )

    def solve_cold(self, x0, goal: int, guess: str) -> SolveResult:
        return self.solve(x0, goal, self.guess(x0, goal, guess))

    def polish(self, x0, goal: int, w0, max_iter: int | None = None, lam_x=None,
               lam_g=None) -> SolveResult:
        """Solve from a primal guess near the optimum (a learned prediction), clipped to the
        bounds: IPOPT warm started from zero multipliers (``POLISH_OPTIONS``) or from
        ``lam_x``, ``lam_g`` (a nearby solution's: ``MULTIPLIER_POLISH_OPTIONS``), stopped
        after ``max_iter`` iterations (None: the polish's cap, 300)."""
        cap = POLISH_OPTIONS["ipopt.max_iter"] if max_iter is None else int(max_iter)
        if (lam_x is None) != (lam_g is None):
            raise ValueError("a polish takes both multipliers, lam_x and lam_g, or neither")
        lent = lam_x is not None
        if (cap, lent) not in self._polish:
            options = MULTIPLIER_POLISH_OPTIONS if lent else POLISH_OPTIONS
            self._polish[cap, lent] = self.nlpsol("polish", {**options, "ipopt.max_iter": cap})
        w0 = np.clip(np.asarray(w0, float), self.lbx, self.ubx)
        lam_x = np.zeros(self.nw) if lam_x is None else np.asarray(lam_x, float)
        lam_g = np.zeros(self.ng) if lam_g is None else np.asarray(lam_g, float)
        if lam_x.shape != (self.nw,) or lam_g.shape != (self.ng,):
            raise ValueError(f"multipliers of {self.system.name}'s NLP have shapes "
                             f"({self.nw},) and ({self.ng},), got {lam_x.shape} and "
                             f"{lam_g.shape}")
        return self.solve(x0, goal, w0, lam_x, lam_g, solver=self._polish[cap, lent])


def cache_dir() -> str:
    return os.environ.get("TRAJMOE_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "trajmoe", "codegen")


def compile_library(system: System, directory: str | None = None, flags=("-O1",),
                    on_compile=None, solver: str = "ipopt") -> str | None:
    """Generate C code for the NLP functions of ``system`` and compile it with gcc (once per
    machine: the shared library is cached under ``directory`` by the hash of its source).
    ``solver``: the layout of the NLP, ``"ipopt"`` (``Transcription``) or ``"fatrop"``
    (``optimal_control.fatrop.FatropTranscription``, stage by stage).

    Returns the library path, or None when no working compiler is available (callers then
    fall back to CasADi's interpreted functions, up to ~3x slower: docs/datasets.md).
    ``on_compile()`` is called before gcc runs (not when the library is cached).
    """
    import hashlib
    import shutil
    import subprocess

    import casadi as ca

    if shutil.which("gcc") is None:
        return None
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    directory = directory or cache_dir()
    os.makedirs(directory, exist_ok=True)
    if solver == "fatrop":
        from optimal_control.fatrop import FatropTranscription

        nlp = FatropTranscription(system)._cold
    else:  # the mapped graph as it is (the interpreted solver expands it)
        nlp = ca.nlpsol("cold", "ipopt", build_nlp(system), COLD_OPTIONS)
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        src = os.path.join(tmp, "nlp.c")
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            nlp.generate_dependencies("nlp.c")
        finally:
            os.chdir(cwd)
        code = open(src, "rb").read()
        key = hashlib.sha256(code + " ".join(flags).encode() + ca.__version__.encode())
        prefix = system.name if solver == "ipopt" else f"{system.name}-{solver}"
        lib = os.path.join(directory, f"{prefix}-{key.hexdigest()[:16]}.so")
        if os.path.exists(lib):
            return lib
        out = os.path.join(tmp, "nlp.so")
        if on_compile is not None:
            on_compile()
        if not _compile_in_parts(code.decode(), tmp, flags, out):
            try:
                subprocess.run(["gcc", "-fPIC", "-shared", *flags, src, "-o", out, "-lm"],
                               check=True, capture_output=True, timeout=1200)
            except (OSError, subprocess.SubprocessError):
                return None
        os.replace(out, lib)
    return lib


_UNIT = re.compile(r"^/\* \w+:\(.*\*/$", re.MULTILINE)
_DEFINES = re.compile(r"^static int (casadi_f\d+)\(", re.MULTILINE)
_CALLS = re.compile(r"\b(casadi_f\d+)\(")


def split_units(code: str, parts: int) -> list[str]:
    """CasADi's generated C as up to ``parts`` self-contained translation units of about equal
    size: the shared preamble (macros, sparsity patterns, helpers) and closing lines in each,
    the functions (one ``/* name:(...) */`` unit each: a static body and its exported wrappers)
    dealt out largest first. One unit when the layout is not that, or when a unit calls another
    unit's function."""
    starts = [m.start() for m in _UNIT.finditer(code)]
    end = code.rfind("#ifdef __cplusplus")
    if len(starts) < 2 or parts < 2 or end < starts[-1]:
        return [code]
    units = [code[a:b] for a, b in zip(starts, starts[1:] + [end], strict=True)]
    defined = [set(_DEFINES.findall(unit)) for unit in units]
    if any((set(_CALLS.findall(unit)) - own) & set().union(*defined)
           for unit, own in zip(units, defined, strict=True)):
        return [code]  # a unit calls another's function (a mapped NLP): not separable
    bins: list[list[str]] = [[] for _ in range(min(parts, len(units)))]
    for unit in sorted(units, key=len, reverse=True):
        min(bins, key=lambda b: sum(map(len, b))).append(unit)
    return [code[:starts[0]] + "".join(b) + code[end:] for b in bins]


def _compile_in_parts(code: str, tmp: str, flags, out: str) -> bool:
    """Compile the units of ``split_units`` with one gcc per core, then link them into ``out``;
    False when that is not possible (the caller compiles the file whole)."""
    import subprocess

    units = split_units(code, os.cpu_count() or 1)
    if len(units) < 2:
        return False
    objects, procs = [], []
    try:
        for k, unit in enumerate(units):
            c, o = os.path.join(tmp, f"part{k}.c"), os.path.join(tmp, f"part{k}.o")
            with open(c, "w", encoding="utf-8") as fh:
                fh.write(unit)
            procs.append(subprocess.Popen(["gcc", "-fPIC", "-c", *flags, c, "-o", o],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            objects.append(o)
        if any(p.wait(timeout=1200) != 0 for p in procs):
            return False
        # every unit holds the preamble's few exported helpers, the same code each time
        subprocess.run(["gcc", "-shared", "-Wl,--allow-multiple-definition", *objects, "-o",
                        out, "-lm"], check=True, capture_output=True, timeout=600)
    except (OSError, subprocess.SubprocessError):
        for p in procs:
            p.kill()
        return False
    return True


def cost_of(system: System, z) -> float:
    """The OCP cost of a trajectory vector (for checks)."""
    o = system.ocp
    _, U, tf = system.unpack(np.asarray(z))
    dt = tf / (o.n_knots - 1)
    return float(o.time_weight * tf + dt * np.sum(U**2 * np.asarray(o.control_weights)))
