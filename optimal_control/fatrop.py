"""The OCP of a System for FATROP, CasADi's structure-exploiting (Riccati) interior point solver.

The same problem as ``optimal_control.ocp.Transcription`` (multiple shooting, RK4 substeps,
free final time, path constraints h >= 0 at each substep's start), laid out as FATROP needs
it: the decision vector stage by stage (x_0, u_0, x_1, u_1, ..., x_N), tf carried as a state
(tf_{k+1} = tf_k, its bounds on stage 0), each stage's gap constraint x_{k+1} - F(x_k, u_k)
first and then that stage's other constraints (the initial state on stage 0, the path
constraints of its substeps, which depend on x_k, tf and u_k alone; the target last).
Solutions are mapped back to the paper's trajectory vector, so ``FatropTranscription``
answers ``solve`` and ``polish`` with the same ``SolveResult`` as the IPOPT one (cold initial
guesses: ``Transcription.guess``). FATROP takes no multipliers: a polish starts from the
primal guess alone, with a small barrier parameter and small pushes off the bounds.

FATROP 1.1.8 can fail to return: a vehicle cold start (a validation state, the "backward"
guess) did not return in 3 minutes, inside the solver after 73 iterations (its cap is 1,000).
So the Planner polishes with it (from guesses near the optimum) and keeps IPOPT's cold starts.
"""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from optimal_control.ocp import SolveResult, goal_terminal, interval_function
from optimal_control.system import System

#: FATROP's settings for cold starts (IPOPT's tolerance and iteration cap).
COLD = {"print_level": 0, "tol": 1e-8, "max_iter": 1000}
#: ... and for a polish from a guess near the optimum, to a tolerance of 1e-5: with the
#: quadrotor's obstacle constraints FATROP's dual infeasibility stalls near 1e-5 at the optimum
#: (its cost already the reference's to 1e-9), so at 1e-8 it converged from 1 of 20 exact
#: solutions; at 1e-5 the pendulum's and the vehicle's polishes reach the optimum as often.
POLISH = {**COLD, "tol": 1e-5, "max_iter": 300, "mu_init": 1e-6, "bound_push": 1e-8,
          "bound_frac": 1e-8}


class FatropTranscription:
    """The NLP of ``system``'s OCP for FATROP, built once (see the module docstring).

    Args:
        system: the System.
        library: the NLP compiled by ``compile_library(system, solver="fatrop")``; None:
            CasADi's interpreted functions.
    """

    def __init__(self, system: System, *, library: str | None = None):
        import casadi as ca

        self.system = system
        o = system.ocp
        nx, nu, N = system.nx, system.nu, o.n_knots
        self.nx, self.nu, self.N = nx, nu, N
        self.nw = system.trajectory_dim
        interval, path_fn = interval_function(system), system.path_function()
        p = ca.SX.sym("p", 2 * nx)  # x0, target (free entries are ignored through the bounds)
        xs = [ca.SX.sym(f"x{k}", nx + 1) for k in range(N)]  # the state, then tf
        us = [ca.SX.sym(f"u{k}", nu) for k in range(N - 1)]
        R = ca.diag(ca.DM(o.control_weights))
        u_lo, u_hi = o.plan_bounds()
        w, lbx, ubx, g, equality, path_rows = [], [], [], [], [], []

        def add_path(h):  # h >= 0: rows whose upper bound is lifted per goal below
            g.append(h)
            path_rows.extend(range(len(equality), len(equality) + h.shape[0]))
            equality.extend([False] * h.shape[0])

        J = o.time_weight * xs[0][nx]
        for k in range(N - 1):
            tf_lo, tf_hi = o.tf_bounds if k == 0 else (-np.inf, np.inf)
            w += [xs[k], us[k]]
            lbx += [*o.x_lower, tf_lo, *u_lo]
            ubx += [*o.x_upper, tf_hi, *u_hi]
            x, tf, u = xs[k][:nx], xs[k][nx], us[k]
            dt = tf / (N - 1)
            x_end, path = interval(x, u, dt / o.substeps)
            g.append(xs[k + 1] - ca.vertcat(x_end, tf))
            equality += [True] * (nx + 1)
            if k == 0:  # stage 0's other constraint: the initial state
                g.append(x - p[:nx])
                equality += [False] * nx
            if path.numel():  # at each substep's start
                add_path(path)
            J = J + dt * ca.mtimes([u.T, R, u])
        w.append(xs[N - 1])
        lbx += [*o.x_lower, -np.inf]
        ubx += [*o.x_upper, np.inf]
        if path_fn is not None:
            add_path(path_fn(xs[N - 1][:nx]))
        g.append(xs[N - 1][:nx] - p[nx:])  # the last stage's: the target (the last nx rows)
        equality += [False] * nx
        self.lbx, self.ubx = np.array(lbx, float), np.array(ubx, float)
        self.ng = len(equality)
        self.goal_targets, self.goal_lbg, self.goal_ubg = [], [], []
        for goal in o.goals:
            target, lower, upper = goal_terminal(goal)
            lo, hi = np.zeros(self.ng), np.zeros(self.ng)
            hi[path_rows] = np.inf
            lo[-nx:], hi[-nx:] = lower, upper
            self.goal_targets.append(target)
            self.goal_lbg.append(lo)
            self.goal_ubg.append(hi)

        stage = nx + 1 + nu
        self.x_idx = np.concatenate([k * stage + np.arange(nx) for k in range(N)])
        self.u_idx = np.concatenate([k * stage + nx + 1 + np.arange(nu) for k in range(N - 1)])
        self.tf_idx = np.arange(N) * stage + nx
        self.n_stagewise = N * (nx + 1) + (N - 1) * nu

        self.nlp = {"x": ca.vertcat(*w), "p": p, "f": J, "g": ca.vertcat(*g)}
        self.equality = equality
        self.library = library
        self._cold = self.nlpsol("fatrop_cold", COLD)
        self._polish = {POLISH["max_iter"]: self.nlpsol("fatrop_polish", POLISH)}

    def nlpsol(self, name: str, options: dict):
        """A FATROP solver of this NLP with FATROP ``options`` (on the compiled library when
        there is one)."""
        import casadi as ca

        opts = {"structure_detection": "auto", "equality": self.equality, "print_time": False,
                "record_time": False, "fatrop": options}
        cwd = os.getcwd()
        with tempfile.TemporaryDirectory() as tmp:  # the interface writes a file in the cwd
            os.chdir(tmp)
            try:
                if self.library is not None:
                    return ca.nlpsol(name, "fatrop", self.library, opts)
                return ca.nlpsol(name, "fatrop", self.nlp, {**opts, "expand": True})
            finally:
                os.chdir(cwd)

    # -----------------------------------------------------------------------------------------
    def stagewise(self, z) -> np.ndarray:
        """A trajectory vector (paper layout) in this NLP's stage-wise layout."""
        X, U, tf = self.system.unpack(np.asarray(z, float))
        w = np.empty(self.n_stagewise)
        w[self.x_idx], w[self.u_idx], w[self.tf_idx] = X.ravel(), U.ravel(), tf
        return w

    def paper(self, w) -> np.ndarray:
        """A stage-wise solution as the paper's trajectory vector."""
        w = np.asarray(w, float)
        return self.system.pack(w[self.x_idx].reshape(self.N, self.nx),
                                w[self.u_idx].reshape(self.N - 1, self.nu), w[self.tf_idx[0]])

    def solve(self, x0, goal: int, z0, *, solver=None) -> SolveResult:
        """Solve from the trajectory vector ``z0`` (paper layout), clipped to the bounds; from a
        cold guess it may not return (see the module docstring)."""
        solver = solver or self._cold
        args = {"x0": np.clip(self.stagewise(z0), self.lbx, self.ubx), "lbx": self.lbx,
                "ubx": self.ubx, "lbg": self.goal_lbg[goal], "ubg": self.goal_ubg[goal],
                "p": np.concatenate([np.asarray(x0, float), self.goal_targets[goal]])}
        t0 = time.perf_counter()
        try:
            sol = solver(**args)
        except RuntimeError as exc:  # an evaluation error inside FATROP
            status = "exception: " + " ".join(str(exc).split())[:80]
            return SolveResult(status, False, float("inf"), 0, time.perf_counter() - t0,
                               np.full(self.nw, np.nan), np.zeros(self.nw), np.zeros(self.ng))
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        z = self.paper(np.asarray(sol["x"]).ravel())
        cost = float(sol["f"])
        ok = bool(stats.get("success")) and bool(np.all(np.isfinite(z))) and np.isfinite(cost)
        return SolveResult(
            status=str(stats.get("return_status", "success" if ok else "failed")),
            converged=ok, cost=cost if ok else float("inf"),
            iterations=int(stats.get("iter_count", 0)), time=elapsed, z=z,
            lam_x=np.zeros(self.nw), lam_g=np.asarray(sol["lam_g"]).ravel())

    def polish(self, x0, goal: int, z0, max_iter: int | None = None) -> SolveResult:
        """Solve from a primal guess near the optimum (``POLISH``: no multipliers), stopped
        after ``max_iter`` iterations (None: ``POLISH``'s cap)."""
        cap = POLISH["max_iter"] if max_iter is None else int(max_iter)
        if cap not in self._polish:
            self._polish[cap] = self.nlpsol("fatrop_polish", {**POLISH, "max_iter": cap})
        return self.solve(x0, goal, z0, solver=self._polish[cap])
