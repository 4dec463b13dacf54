"""The System spec: everything the pipeline needs to know about one OCP family.

A System is a frozen dataclass that checks itself on creation. Plugins return one from a
zero-argument factory registered in the entry-point group ``trajmoe.systems``.

Trajectory vector layout (the paper's): all knot states, knot by knot (N * nx), then the N - 1
controls (N - 1) * nu, then the final time tf.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from optimal_control.errors import SystemDefinitionError

Array = np.ndarray


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Goal:
    """One terminal goal (one homotopy class of the OCP).

    ``target`` holds one entry per state: the required final value, or None when free.
    """

    name: str
    target: tuple[float | None, ...]


@dataclass(frozen=True)
class OCP:
    """The optimal control problem: min  time_weight * tf + integral of u' R u dt.

    ``initial_guess(x0, goal, guess, n_knots) -> (X (N, nx), U (N-1, nu), tf)`` builds the cold
    start named ``guess`` (one of ``guesses``) toward ``goal``. Every (goal, guess) pair is a start.
    """

    n_knots: int
    substeps: int
    tf_bounds: tuple[float, float]
    u_lower: tuple[float, ...]
    u_upper: tuple[float, ...]
    x_lower: tuple[float, ...]
    x_upper: tuple[float, ...]
    control_weights: tuple[float, ...]
    goals: tuple[Goal, ...]
    initial_guess: Callable[[Array, Goal, str, int], tuple[Array, Array, float]]
    guesses: tuple[str, ...] = ("default",)
    time_weight: float = 1.0

    @property
    def starts(self) -> list[tuple[int, str]]:
        """Every (goal index, guess name) the global search tries cold."""
        return [(g, s) for g in range(len(self.goals)) for s in self.guesses]

    def settings(self) -> dict[str, Any]:
        """The numbers that define the OCP (for manifests and hashes)."""
        return {
            "n_knots": self.n_knots,
            "substeps": self.substeps,
            "tf_bounds": list(self.tf_bounds),
            "u_lower": list(self.u_lower),
            "u_upper": list(self.u_upper),
            "x_lower": [_json_float(v) for v in self.x_lower],
            "x_upper": [_json_float(v) for v in self.x_upper],
            "control_weights": list(self.control_weights),
            "time_weight": self.time_weight,
            "goals": [{"name": g.name, "target": list(g.target)} for g in self.goals],
            "guesses": list(self.guesses),
        }


@dataclass(frozen=True)
class Sampling:
    """Where initial states (the OCP parameters) come from.

    The training set is the grid ``grid_steps`` over [lower, upper] (both ends included) when
    given, else ``train_n`` seeded uniform samples; the validation set is ``validation_n`` seeded
    uniform samples in the same box. Row i depends only on (seed, split, i).
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    train_n: int
    validation_n: int
    grid_steps: tuple[float, ...] | None = None

    def grid(self) -> Array:
        axes = [
            np.linspace(lo, hi, int(round((hi - lo) / st)) + 1)
            for lo, hi, st in zip(self.lower, self.upper, self.grid_steps, strict=True)
        ]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def uniform(self, n: int, seed: int, stream: int) -> Array:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(stream)]))
        u = rng.random((n, len(self.lower)))
        lo, hi = np.asarray(self.lower), np.asarray(self.upper)
        return lo + u * (hi - lo)


@dataclass(frozen=True)
class MujocoMap:
    """How OCP states and controls map onto a MuJoCo model. All functions take batched arrays
    (leading dimensions broadcast) and return arrays.

    - ``to_mujoco(x, u) -> (qpos, qvel)``: the MuJoCo state of OCP state x (u may set velocities
      that the OCP state does not hold, e.g. a yaw rate fixed by a steering command).
    - ``from_mujoco(qpos, qvel) -> x``
    - ``ctrl(x, u) -> ctrl`` of shape (..., model.nu)
    - ``state_rate(qpos, qvel, qacc) -> xdot``: the OCP state's time derivative.
    """

    to_mujoco: Callable[[Array, Array], tuple[Array, Array]]
    from_mujoco: Callable[[Array, Array], Array]
    ctrl: Callable[[Array, Array], Array]
    state_rate: Callable[[Array, Array, Array], Array]


def joint_state_map(nq: int) -> MujocoMap:
    """The map for systems whose state is (qpos, qvel) and whose controls are ``ctrl``."""

    def to_mujoco(x, u):
        x = np.asarray(x, dtype=float)
        return x[..., :nq], x[..., nq:]

    def from_mujoco(qpos, qvel):
        return np.concatenate([np.asarray(qpos), np.asarray(qvel)], axis=-1)

    def ctrl(x, u):
        return np.asarray(u, dtype=float)

    def state_rate(qpos, qvel, qacc):
        return np.concatenate([np.asarray(qvel), np.asarray(qacc)], axis=-1)

    return MujocoMap(to_mujoco, from_mujoco, ctrl, state_rate)


@dataclass(frozen=True)
class Validation:
    """Tolerances for ``trajmoe validate-system``.

    - ``derivative_rtol``: max relative error of the CasADi xdot against MuJoCo's.
    - ``openloop_horizon``: seconds of open-loop simulation with a smooth control sequence.
    - ``openloop_tol``: max final-state discrepancy (inf-norm, angles wrapped) after it.
    """

    derivative_rtol: float
    openloop_horizon: float
    openloop_tol: float


@dataclass(frozen=True)
class System:
    """One OCP family on one MJCF model.

    Attributes:
        name: registry name (lowercase, no spaces).
        mjcf: a path to an MJCF file, or the MJCF XML itself.
        state_names / control_names: one name per OCP state / control entry.
        angle_states: indices of states that are angles (wrapped when compared).
        dynamics: ``dynamics(x, u) -> xdot`` on CasADi symbols (the planning model).
        ocp, sampling, mujoco, validation: see their classes.
        success_error: ``success_error(final_states (n, nx)) -> (n,)``; success is error below
            ``success_tolerance``.
        expert_labels: ``expert_labels(system, Z (n, m)) -> (n,) ints`` in [0, n_experts): the
            paper's "custom clustering".
        n_experts: number of custom clusters.
        description: one line for ``trajmoe systems``.
    """

    name: str
    mjcf: str
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    angle_states: tuple[int, ...]
    dynamics: Callable[[Any, Any], Any]
    ocp: OCP
    sampling: Sampling
    mujoco: MujocoMap
    validation: Validation
    success_error: Callable[[Array], Array]
    success_tolerance: float
    expert_labels: Callable[[System, Array], Array]
    n_experts: int
    description: str = ""
    _cache: dict = field(default_factory=dict, repr=False, compare=False, hash=False)

    def __post_init__(self):
        _check_system(self)

    # -- sizes and the trajectory layout ---------------------------------------------------
    @property
    def nx(self) -> int:
        return len(self.state_names)

    @property
    def nu(self) -> int:
        return len(self.control_names)

    @property
    def n_knots(self) -> int:
        return self.ocp.n_knots

    @property
    def trajectory_dim(self) -> int:
        n = self.ocp.n_knots
        return n * self.nx + (n - 1) * self.nu + 1

    def unpack(self, Z: Array) -> tuple[Array, Array, Array]:
        """Trajectory vectors (..., m) -> knot states (..., N, nx), controls (..., N-1, nu), tf."""
        Z = np.asarray(Z, dtype=float)
        n, nx, nu = self.ocp.n_knots, self.nx, self.nu
        if Z.shape[-1] != self.trajectory_dim:
            raise ValueError(
                f"trajectory vectors of {self.name} have {self.trajectory_dim} entries, "
                f"got {Z.shape[-1]}"
            )
        lead = Z.shape[:-1]
        X = Z[..., : n * nx].reshape(*lead, n, nx)
        U = Z[..., n * nx : n * nx + (n - 1) * nu].reshape(*lead, n - 1, nu)
        return X, U, Z[..., -1]

    def pack(self, X: Array, U: Array, tf) -> Array:
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        lead = X.shape[:-2]
        tf = np.broadcast_to(np.asarray(tf, dtype=float), lead)[..., None]
        return np.concatenate([X.reshape(*lead, -1), U.reshape(*lead, -1), tf], axis=-1)

    # -- parameters ------------------------------------------------------------------------
    def parameters(self, split: str, n: int | None = None, seed: int = 0) -> Array:
        """Initial states of a split: ``train`` (grid or uniform) or ``validation`` (uniform).

        With ``n``, the first n rows (a grid is shuffled by ``seed`` first when n is smaller).
        """
        s = self.sampling
        if split == "train":
            if s.grid_steps is not None:
                grid = s.grid()
                if n is not None and n < len(grid):
                    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
                    grid = grid[np.sort(rng.permutation(len(grid))[:n])]
                return grid
            return s.uniform(s.train_n if n is None else n, seed, 0)
        if split == "validation":
            return s.uniform(s.validation_n if n is None else n, seed, 1)
        raise ValueError(f"split must be 'train' or 'validation', got {split!r}")

    # -- CasADi ------------------------------------------------------------------------------
    def dynamics_function(self):
        """The planning model as a CasADi Function f(x, u) -> xdot (cached)."""
        if "f" not in self._cache:
            import casadi as ca

            x, u = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu)
            xdot = ca.vertcat(self.dynamics(x, u))
            if xdot.shape != (self.nx, 1):
                raise SystemDefinitionError(
                    f"system {self.name!r}: dynamics(x, u) must return {self.nx} entries, "
                    f"got shape {xdot.shape}"
                )
            # CasADi names must be identifiers; variants are named like "pendulum[mass_scale=2]"
            fname = re.sub(r"_+", "_", re.sub(r"\W", "_", self.name)).strip("_")
            self._cache["f"] = ca.Function(f"{fname}_f", [x, u], [xdot])
        return self._cache["f"]

    def xdot(self, x: Array, u: Array) -> Array:
        """Numeric planning-model derivative for a batch (n, nx), (n, nu) -> (n, nx)."""
        f = self.dynamics_function()
        x, u = np.atleast_2d(x), np.atleast_2d(u)
        fm = f.map(x.shape[0])
        return np.asarray(fm(x.T, u.T)).T

    # -- MuJoCo ------------------------------------------------------------------------------
    def mjcf_xml(self) -> str:
        if _looks_like_xml(self.mjcf):
            return self.mjcf
        with open(self.mjcf, encoding="utf-8") as fh:
            return fh.read()

    def model(self):
        """Compile the MJCF into a fresh ``mujoco.MjModel``."""
        import mujoco

        try:
            if _looks_like_xml(self.mjcf):
                return mujoco.MjModel.from_xml_string(self.mjcf)
            return mujoco.MjModel.from_xml_path(os.fspath(self.mjcf))
        except (ValueError, OSError) as exc:
            reason = str(exc).strip().splitlines()
            raise SystemDefinitionError(
                f"system {self.name!r}: MJCF does not compile: {' '.join(reason)}"
            ) from None

    def variant(self, *, mass_scale: float = 1.0, timestep: float | None = None) -> System:
        """A copy whose MJCF is edited with PyMJCF (the planning model stays the same).

        ``mass_scale`` multiplies every mass and inertia; ``timestep`` replaces the physics step.
        For robustness studies: the controller plans with the nominal model, MuJoCo runs this one.
        """
        headless_gl()
        from dm_control import mjcf

        if _looks_like_xml(self.mjcf):
            root = mjcf.from_xml_string(self.mjcf)
        else:
            root = mjcf.from_path(os.fspath(self.mjcf))
        if mass_scale != 1.0:
            for body in root.find_all("body"):
                inertial = body.inertial
                if inertial is not None:
                    inertial.mass = inertial.mass * mass_scale
                    if inertial.diaginertia is not None:
                        inertial.diaginertia = np.asarray(inertial.diaginertia) * mass_scale
                    if inertial.fullinertia is not None:
                        inertial.fullinertia = np.asarray(inertial.fullinertia) * mass_scale
            for geom in root.find_all("geom"):
                if geom.mass is not None:
                    geom.mass = geom.mass * mass_scale
                else:
                    geom.density = (1000.0 if geom.density is None else geom.density) * mass_scale
        if timestep is not None:
            root.option.timestep = timestep
        tag = ",".join(
            f"{k}={v}" for k, v in (("mass_scale", mass_scale), ("timestep", timestep))
            if v is not None and not (k == "mass_scale" and v == 1.0)
        )
        return dataclasses.replace(
            self, name=f"{self.name}[{tag}]" if tag else self.name,
            mjcf=root.to_xml_string(), _cache={},
        )

    # -- labels and success ------------------------------------------------------------------
    def labels(self, Z: Array) -> Array:
        labels = np.asarray(self.expert_labels(self, np.atleast_2d(Z)), dtype=np.int64)
        return labels

    def succeeded(self, final_states: Array) -> tuple[Array, Array]:
        """(errors, success flags) for final states (n, nx)."""
        err = np.asarray(self.success_error(np.atleast_2d(final_states)), dtype=float)
        return err, err < self.success_tolerance

    def settings(self) -> dict[str, Any]:
        """The numbers that define this system's problems (for manifests)."""
        return {
            "name": self.name,
            "state_names": list(self.state_names),
            "control_names": list(self.control_names),
            "angle_states": list(self.angle_states),
            "ocp": self.ocp.settings(),
            "sampling": {
                "lower": list(self.sampling.lower),
                "upper": list(self.sampling.upper),
                "train_n": self.sampling.train_n,
                "validation_n": self.sampling.validation_n,
                "grid_steps": None if self.sampling.grid_steps is None
                else list(self.sampling.grid_steps),
            },
        }

    def settings_hash(self) -> str:
        blob = json.dumps(self.settings(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def rk4(f, x, u, h, substeps: int = 1):
    """``substeps`` RK4 steps of size h of xdot = f(x, u), u held (CasADi or numeric)."""
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def headless_gl() -> None:
    """Without a display, tell MuJoCo/dm_control not to try GLFW (we never render)."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ.setdefault("MUJOCO_GL", "disable")


def _json_float(v: float):
    return v if math.isfinite(v) else ("inf" if v > 0 else "-inf")


def _looks_like_xml(s: str) -> bool:
    return isinstance(s, str) and s.lstrip().startswith("<")


def _check_system(s: System) -> None:
    """Validate the fields of a System; raise SystemDefinitionError naming the field."""

    def fail(fieldname: str, msg: str):
        name = getattr(s, "name", "?")
        raise SystemDefinitionError(f"system {name!r}: field {fieldname!r} {msg}")

    if not isinstance(s.name, str) or not s.name or any(c.isspace() for c in s.name):
        fail("name", f"must be a non-empty string without spaces, got {s.name!r}")
    if not isinstance(s.mjcf, (str, os.PathLike)):
        fail("mjcf", f"must be a path or an XML string, got {type(s.mjcf).__name__}")
    if not isinstance(s.mjcf, str):
        object.__setattr__(s, "mjcf", os.fspath(s.mjcf))
    for fname in ("state_names", "control_names"):
        v = getattr(s, fname)
        if not isinstance(v, Sequence) or isinstance(v, str) or not v or not all(
            isinstance(x, str) for x in v
        ):
            fail(fname, f"must be a non-empty tuple of strings, got {v!r}")
        object.__setattr__(s, fname, tuple(v))
    nx, nu = len(s.state_names), len(s.control_names)
    if not all(isinstance(i, int) and 0 <= i < nx for i in s.angle_states):
        fail("angle_states", f"must be state indices in [0, {nx}), got {s.angle_states!r}")
    for fname in ("dynamics", "success_error", "expert_labels"):
        if not callable(getattr(s, fname)):
            fail(fname, f"must be callable, got {type(getattr(s, fname)).__name__}")
    for fname, typ in (("ocp", OCP), ("sampling", Sampling), ("mujoco", MujocoMap),
                       ("validation", Validation)):
        if not isinstance(getattr(s, fname), typ):
            fail(fname, f"must be a {typ.__name__}, got {type(getattr(s, fname)).__name__}")
    if not isinstance(s.n_experts, int) or s.n_experts < 1:
        fail("n_experts", f"must be a positive int, got {s.n_experts!r}")
    if not isinstance(s.success_tolerance, (int, float)) or not s.success_tolerance > 0:
        fail("success_tolerance", f"must be a positive number, got {s.success_tolerance!r}")

    o = s.ocp
    if not isinstance(o.n_knots, int) or o.n_knots < 2:
        fail("ocp.n_knots", f"must be an int >= 2, got {o.n_knots!r}")
    if not isinstance(o.substeps, int) or o.substeps < 1:
        fail("ocp.substeps", f"must be an int >= 1, got {o.substeps!r}")
    lo, hi = o.tf_bounds
    if not 0 < lo < hi:
        fail("ocp.tf_bounds", f"must satisfy 0 < lower < upper, got {o.tf_bounds!r}")
    for fname, n, what in (("u_lower", nu, "control"), ("u_upper", nu, "control"),
                           ("control_weights", nu, "control"), ("x_lower", nx, "state"),
                           ("x_upper", nx, "state")):
        v = getattr(o, fname)
        if len(v) != n:
            fail(f"ocp.{fname}", f"must have {n} entries (one per {what}), got {len(v)}")
    if any(a >= b for a, b in zip(o.u_lower, o.u_upper, strict=True)):
        fail("ocp.u_lower", f"must be below ocp.u_upper, got {o.u_lower!r} / {o.u_upper!r}")
    if not o.goals:
        fail("ocp.goals", "must list at least one terminal goal")
    for g in o.goals:
        if not isinstance(g, Goal) or len(g.target) != nx:
            fail("ocp.goals", f"entries must be Goal with {nx} targets, got {g!r}")
    if not callable(o.initial_guess):
        fail("ocp.initial_guess", "must be callable")
    if not o.guesses:
        fail("ocp.guesses", "must name at least one initial guess")

    sm = s.sampling
    if len(sm.lower) != nx or len(sm.upper) != nx:
        fail("sampling.lower", f"sampling box must have {nx} entries per bound (the initial state)")
    if any(a > b for a, b in zip(sm.lower, sm.upper, strict=True)):
        fail("sampling.lower", "must not exceed sampling.upper")
    if sm.grid_steps is not None and (
        len(sm.grid_steps) != nx or any(st <= 0 for st in sm.grid_steps)
    ):
        fail("sampling.grid_steps", f"must be {nx} positive steps")
