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
import numbers
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from optimal_control.errors import SystemDefinitionError, TrajmoeError
from optimal_control.mjcf_dynamics import MjcfDynamics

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

    Required: ``tf_bounds``, the control bounds, ``control_weights`` (R) and ``goals`` (one
    terminal set per homotopy class). The rest has defaults: 25 knots, 2 RK4 substeps per
    interval, unbounded states (``x_lower`` / ``x_upper`` None), no extra IPOPT options.

    ``initial_guess(x0, goal, guess, n_knots) -> (X (N, nx), U (N-1, nu), tf)`` builds the cold
    start named ``guess`` (one of ``guesses``) toward ``goal``. Every (goal, guess) pair is a start.
    Default (None): ``straight_line_guess`` (one per goal); ``cold_start`` calls either.
    ``ipopt_options`` are merged into both solvers' options (cold and warm starts), e.g.
    ``{"ipopt.max_iter": 3000}``.
    ``path_constraints(x) -> h`` (CasADi, x a state): ``h >= 0`` holds at every knot and every
    RK4 substep state, e.g. clearances from obstacles; None: no path constraints.
    ``control_margin``: the share of each control's range that the plans leave to the feedback.
    ``u_lower`` / ``u_upper`` are the actuators' limits (where the tracker clamps); the NLP
    plans within ``plan_bounds()``, the range shrunk by the margin about its centre. 0: plans
    may use the whole range (a bang-bang plan then leaves TVLQR no authority where it
    saturates). ``initial_guess="rollout"``: ``optimal_control.guesses.rollout_guess``, a
    seeded search over smooth control sequences through the planning model, one start per name
    in ``guesses`` (for swing-ups and other tasks whose straight lines fail).
    """

    tf_bounds: tuple[float, float]
    u_lower: tuple[float, ...]
    u_upper: tuple[float, ...]
    control_weights: tuple[float, ...]
    goals: tuple[Goal, ...]
    n_knots: int = 25
    substeps: int = 2
    x_lower: tuple[float, ...] | None = None
    x_upper: tuple[float, ...] | None = None
    initial_guess: Callable[[Array, Goal, str, int], tuple[Array, Array, float]] | str | None = None
    guesses: tuple[str, ...] = ("default",)
    time_weight: float = 1.0
    ipopt_options: Mapping[str, Any] = field(default_factory=dict, hash=False)
    path_constraints: Callable[[Any], Any] | None = None
    control_margin: float = 0.0

    def plan_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The control bounds of the NLP: ``u_lower`` / ``u_upper`` shrunk by
        ``control_margin`` of their width about the centre."""
        lo, hi = np.asarray(self.u_lower, float), np.asarray(self.u_upper, float)
        if not self.control_margin:  # the bounds as written, to the last bit
            return lo, hi
        mid, half = (lo + hi) / 2, (hi - lo) / 2 * (1.0 - self.control_margin)
        return mid - half, mid + half

    def cold_start(self, x0, goal: Goal, guess: str, n_knots: int):
        """The initial guess ``guess`` toward ``goal``: ``initial_guess``, or by default
        ``straight_line_guess`` with tf the geometric mean of the tf bounds."""
        if isinstance(self.initial_guess, str):
            raise TypeError(f"initial_guess={self.initial_guess!r} needs the planning model: "
                            "Transcription.guess builds it")
        if self.initial_guess is not None:
            return self.initial_guess(x0, goal, guess, n_knots)
        return straight_line_guess(x0, goal, guess, n_knots, nu=len(self.u_lower),
                                   tf=math.sqrt(self.tf_bounds[0] * self.tf_bounds[1]))

    @property
    def starts(self) -> list[tuple[int, str]]:
        """Every (goal index, guess name) the global search tries cold."""
        return [(g, s) for g in range(len(self.goals)) for s in self.guesses]

    def settings(self) -> dict[str, Any]:
        """The numbers that define the OCP (for manifests and hashes)."""
        out = {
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
        if self.ipopt_options:  # absent when empty: hashes of older datasets stay valid
            out["ipopt_options"] = {k: self.ipopt_options[k] for k in sorted(self.ipopt_options)}
        if self.control_margin:  # likewise
            out["control_margin"] = self.control_margin
        if isinstance(self.initial_guess, str):  # likewise; a callable is named by its guesses
            out["initial_guess"] = self.initial_guess
        return out


def straight_line_guess(x0, goal: Goal, guess: str, n_knots: int, *, nu: int, tf: float):
    """The default cold start: every state on a straight line from x0 to the goal (free entries
    stay at x0), zero controls, the given tf (default: the geometric mean of the tf bounds)."""
    x0 = np.asarray(x0, dtype=float)
    target = np.array([x0[i] if t is None else float(t) for i, t in enumerate(goal.target)])
    s = np.linspace(0.0, 1.0, n_knots)[:, None]
    return x0 + s * (target - x0), np.zeros((n_knots - 1, nu)), tf


FILL_MODES = ("nearest", "waves")
INITIAL_GUESSES = ("rollout",)  # built-in cold-start strategies, by name


@dataclass(frozen=True)
class Sampling:
    """Where initial states (the OCP parameters) come from.

    The training set is the grid ``grid_steps`` over [lower, upper] (both ends included) when
    given, else ``train_n`` seeded uniform samples; the validation set is ``validation_n`` seeded
    uniform samples in the same box. Row i depends only on (seed, split, i).

    ``cold_samples``: the dataset generator solves sets up to this size from every cold start;
    of a larger set, a seeded subset of this size (the rest is filled warm from it, then swept).
    A system with many cold starts per sample may lower it (the audit checks the result).
    ``per_class``: in that fill and the sweeps, how many candidate neighbours of each expert
    class a sample is re-solved from (None: the generator's default, 2).
    ``fill``: ``"nearest"`` fills every other sample from its nearest cold-solved samples;
    ``"waves"`` fills outward from the cold subset, wave by wave (a sample joins the first wave
    in which one of its nearest neighbours is solved), so every warm start comes from near.
    ``max_sweeps``: the generator's cap on neighbour sweeps (they stop earlier when one
    improves nothing).
    ``recheck``: expert classes whose optima are rugged (a neighbour's solution misses some of
    their local minima). Once the sweeps stop, every sample of these classes gets the cold
    starts whose initial guess is in one of them (those it has not had), then the sweeps go on
    from what that improved.
    ``smooth``: expert classes with one local minimum per sample, so that a neighbour's solution
    of the same class finds nothing new: the sweeps re-solve their samples only from neighbours
    of other classes (the audit checks it).
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    train_n: int = 1000
    validation_n: int = 1000
    grid_steps: tuple[float, ...] | None = None
    cold_samples: int = 10_000
    per_class: int | None = None
    fill: str = "nearest"
    max_sweeps: int = 6
    recheck: tuple[int, ...] = ()
    smooth: tuple[int, ...] = ()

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

    derivative_rtol: float = 1e-6
    openloop_horizon: float = 3.0
    openloop_tol: float = 1e-6


@dataclass(frozen=True)
class TrackingSettings:
    """The TVLQR tracker's defaults for this system (``tracking.rollout.Tracker``): the one
    place they live. ``Q``, ``R``, ``Qf`` None: ``tracking.rollout.default_weights``;
    ``latency``, ``obs_noise``, ``wind``, ``push`` (none by default): simulation effects of a
    robustness study."""

    control_rate: float = 50.0
    settle_time: float = 2.0
    Q: Any = None
    R: Any = None
    Qf: Any = None
    interpolation: str = "hermite"
    substeps: int = 2
    divergence_limit: float = 1e3
    latency: int = 0
    obs_noise: Any = None
    noise_seed: int = 0
    wind: float = 0.0
    push: float = 0.0


@dataclass(frozen=True)
class RLTask:
    """The system's deep-RL task (gymnasium env, PPO baseline)."""

    state_weights: tuple[float, ...]  # Q on the wrapped state error (len nx)
    control_weights: tuple[float, ...]  # R on the action (len nu)
    # name -> (lower, upper) initial states; "full" (the sampling box) is always added
    regions: Mapping[str, tuple[tuple[float, ...], tuple[float, ...]]] = field(
        default_factory=dict, hash=False)
    env_id: str | None = None  # default f"trajmoe/{name.capitalize()}-v0"
    control_dt: float = 0.1
    max_steps: int = 100
    goal_radius: float = 0.1


@dataclass(frozen=True)
class ModelEdit:
    """A system's own model edit (``System.model_edits``): a parameter of its physics that
    ``System.variant`` and robustness studies can change, beside the generic edits.

    ``edit(root, value)`` changes the PyMJCF root (``dm_control.mjcf``) of the system's MJCF in
    place; ``nominal`` is the value at which it changes nothing. ``in_range`` and ``extreme``
    are its default ranges in a robustness study (``tracking.perturbations``)."""

    edit: Callable[[Any, float], None]
    description: str
    unit: str = "x nominal"
    nominal: float = 1.0
    in_range: tuple[float, float] | None = (0.75, 1.25)
    extreme: tuple[float, float] | None = (0.5, 1.5)


@dataclass(frozen=True)
class ReportFigures:
    """Declarative figures of the system's experiment report (drawn by eval)."""

    plane: tuple[int, int] = (0, 1)  # parameter indices for x / y axes
    final_state: int | None = None  # state whose predicted FINAL value is mapped over the plane
    final_scale: float = 1.0  # value shown = value / final_scale
    final_label: str = ""  # colour-bar label
    # two position states: the predicted paths seen from above, with the obstacle geoms
    paths: tuple[int, int] | None = None
    class_name: Callable[[int], str] | None = field(default=None, hash=False)  # expert class


@dataclass(frozen=True)
class System:
    """One OCP family on one MJCF model.

    Required:
        name: registry name (lowercase, no spaces).
        mjcf: a path to an MJCF file, or the MJCF XML itself. A path keeps its directory, so
            relative ``<include file=...>``, meshes and textures resolve beside the file; an XML
            string has no directory: it must be self-contained (no relative includes or asset
            files) and cannot be compiled into the model hash with its includes.
        state_names / control_names: one name per OCP state / control entry.
        angle_states: indices of states that are angles (wrapped when compared).
        ocp, sampling: see their classes (bounds, cost weights, goals; the sampling box).
        success_tolerance: success is ``success_error`` below it.

    Derived unless given:
        dynamics: the planning model. Default ``"mjcf"``: derived from the compiled MJCF
            (``optimal_control.mjcf_dynamics``; ``MjcfDynamics(contacts="ignore")`` to plan
            through collision geoms that never touch); the state must then be (qpos, qvel) and
            the controls ``ctrl``, the OCP's control bounds lie inside the ctrlranges, and joint
            limits become state bounds. Or ``dynamics(x, u) -> xdot`` on CasADi symbols.
        mujoco: ``joint_state_map(nx // 2)``: the state is (qpos, qvel) and the controls are
            ``ctrl``.
        validation: ``Validation()`` (derivative rtol 1e-6, 3 s open loop to 1e-6).
        success_error: ``success_error(final_states (n, nx)) -> (n,)``; default the distance to
            the nearest goal over the states the goal constrains, angles wrapped
            (``nearest_goal_error``).
        expert_labels: ``expert_labels(system, Z (n, m)) -> (n,) ints`` in [0, n_experts): the
            paper's "custom clustering"; default the goal the final knot is nearest to.
        n_experts: number of custom clusters; default the number of goals.

    Optional parts the system owns: ``labelings`` (extra named labelings, Z -> ints; see
    ``labels``), ``rl_task`` (``RLTask``), ``figures`` (``ReportFigures``), ``tracking``
    (``TrackingSettings``), ``description`` (one line for ``trajmoe systems``), and
    ``obstacle_geoms``: MJCF geoms the simulated system must never touch. MuJoCo's collision
    detection checks them at every physics step of a rollout; a contact ends it as a failure
    (reason ``collision``). Every geom pair that can collide must involve one of them.
    ``model_edits``: the system's own physics parameters (``ModelEdit``), by name, that
    ``variant`` takes beside its generic edits (a quadrotor's rotor thrust).
    """

    name: str
    mjcf: str
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    angle_states: tuple[int, ...]
    ocp: OCP
    sampling: Sampling
    success_tolerance: float
    dynamics: Callable[[Any, Any], Any] | str | MjcfDynamics = "mjcf"
    mujoco: MujocoMap | None = None
    validation: Validation = field(default_factory=Validation)
    success_error: Callable[[Array], Array] | None = None
    expert_labels: Callable[[System, Array], Array] | None = None
    n_experts: int | None = None
    labelings: Mapping[str, Callable[[System, Array], Array]] = field(
        default_factory=dict, hash=False)
    rl_task: RLTask | None = None
    figures: ReportFigures | None = None
    tracking: TrackingSettings = field(default_factory=TrackingSettings)
    description: str = ""
    obstacle_geoms: tuple[str, ...] = ()
    model_edits: Mapping[str, ModelEdit] = field(default_factory=dict, hash=False)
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

            x, u = ca.SX.sym("state", self.nx), ca.SX.sym("control", self.nu)
            if isinstance(self.dynamics, MjcfDynamics):
                from optimal_control.mjcf_dynamics import dynamics_from_mjcf

                derived = dynamics_from_mjcf(self.model(), contacts=self.dynamics.contacts)
                xdot = derived(x, u)
            else:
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

    def path_function(self):
        """The OCP's path constraints as a CasADi Function h(x) (>= 0), or None (cached)."""
        if self.ocp.path_constraints is None:
            return None
        if "h" not in self._cache:
            import casadi as ca

            x = ca.SX.sym("state", self.nx)
            self._cache["h"] = ca.Function("h", [x], [ca.vertcat(self.ocp.path_constraints(x))])
        return self._cache["h"]

    def xdot(self, x: Array, u: Array) -> Array:
        """Numeric planning-model derivative for a batch (n, nx), (n, nu) -> (n, nx)."""
        f = self.dynamics_function()
        x, u = np.atleast_2d(x), np.atleast_2d(u)
        fm = f.map(x.shape[0])
        return np.asarray(fm(x.T, u.T)).T

    # -- MuJoCo ------------------------------------------------------------------------------
    @property
    def mjcf_path(self) -> str | None:
        """The MJCF file's path, or None when ``mjcf`` is the XML itself."""
        return None if _looks_like_xml(self.mjcf) else self.mjcf

    def mjcf_xml(self) -> str:
        """The MJCF text (of the file only: compile from ``mjcf_path`` to resolve includes)."""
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

    def variant(self, *, mass_scale: float = 1.0, damping_scale: float = 1.0,
                armature_scale: float = 1.0, frictionloss: float | None = None,
                gear_scale: float = 1.0, force_range_scale: float = 1.0,
                friction_scale: float = 1.0, timestep: float | None = None,
                **own: float) -> System:
        """A copy whose MJCF is edited with PyMJCF (the planning model stays the same).

        For robustness studies: the controller plans with the nominal model, MuJoCo runs this
        one. The edits compose; each is checked on the compiled model:

        - ``mass_scale``: every mass and inertia times s;
        - ``damping_scale``, ``armature_scale``: every joint's damping / armature times s;
        - ``frictionloss``: this frictionloss (>= 0) on every hinge, slide and ball joint (a free
          joint takes none);
        - ``gear_scale``: every actuator's gear times s (for a servo or damper actuator the gear
          also scales the length or velocity it senses);
        - ``force_range_scale``: the strength limits times s, about 0: the forcerange of a
          force-limited actuator, and the ctrlrange of a ctrl-limited actuator whose force is
          proportional to ctrl (fixed gain, no bias, no activation dynamics: a motor). A servo's
          ctrlrange is a setpoint range and stays;
        - ``friction_scale``: every geom's three friction coefficients times s (explicit
          contact pairs keep theirs);
        - ``timestep``: replaces the physics step;
        - ``own``: the system's own edits (``model_edits``) by name, each a finite number.

        A value set by a default class is edited in the class. The name lists the edits that
        are not the identity: ``pendulum[damping_scale=2.0,gear_scale=0.5]``.
        """
        edits = {"mass_scale": mass_scale, "damping_scale": damping_scale,
                 "armature_scale": armature_scale, "frictionloss": frictionloss,
                 "gear_scale": gear_scale, "force_range_scale": force_range_scale,
                 "friction_scale": friction_scale, "timestep": timestep}
        edits = {k: v for k, v in edits.items() if v != _VARIANT_IDENTITY[k]}
        for key, value in own.items():
            if key not in self.model_edits:
                known = [*_VARIANT_IDENTITY, *self.model_edits]
                raise SystemDefinitionError(f"system {self.name!r}: unknown model edit {key!r} "
                                            f"(known: {', '.join(known)})")
            try:
                number = float(value)
            except (TypeError, ValueError):
                number = math.nan
            if not math.isfinite(number):
                raise SystemDefinitionError(f"system {self.name!r}: variant {key} must be a "
                                            f"finite number, got {value!r}")
        own = {k: float(v) for k, v in own.items() if float(v) != self.model_edits[k].nominal}
        for key, value in edits.items():
            try:
                number = float(value)
            except (TypeError, ValueError):
                number = math.nan
            if not (math.isfinite(number) and (number >= 0 if key == "frictionloss" else
                                               number > 0)):
                domain = "number >= 0" if key == "frictionloss" else "positive number"
                raise SystemDefinitionError(
                    f"system {self.name!r}: variant {key} must be a finite {domain}, "
                    f"got {value!r}")
        headless_gl()
        from dm_control import mjcf

        if _looks_like_xml(self.mjcf):
            root = mjcf.from_xml_string(self.mjcf)
        else:
            root = mjcf.from_path(os.fspath(self.mjcf))
        _bind_main_class(root)
        nominal = self.model()
        joints = [j for j in root.find_all("joint") if j.tag == "joint"]  # not <freejoint>
        if "mass_scale" in edits:
            _scale_masses(root, mass_scale)
        if "damping_scale" in edits:
            _scale_attribute(root, joints, ("joint",), "damping", damping_scale, builtin=0.0)
        if "armature_scale" in edits:
            _scale_attribute(root, joints, ("joint",), "armature", armature_scale, builtin=0.0)
        if "frictionloss" in edits:
            for joint in joints:  # an explicit value overrides any default class
                joint.frictionloss = frictionloss
        if "gear_scale" in edits:
            _scale_attribute(root, root.find_all("actuator"), _ACTUATOR_DEFAULTS, "gear",
                             gear_scale, builtin=(1.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        if "force_range_scale" in edits:
            _scale_force_ranges(self.name, root, nominal, force_range_scale)
        if "friction_scale" in edits:
            _scale_attribute(root, root.find_all("geom"), ("geom",), "friction",
                             friction_scale, builtin=(1.0, 0.005, 0.0001))
        if "timestep" in edits:
            root.option.timestep = timestep
        for key, value in own.items():
            self.model_edits[key].edit(root, value)
        tag = ",".join(f"{k}={v}" for k, v in {**edits, **own}.items())
        out = dataclasses.replace(
            self, name=f"{self.name}[{tag}]" if tag else self.name,
            mjcf=root.to_xml_string(), _cache={},
            # a derived planning model stays the nominal one (not re-derived from the variant)
            dynamics=self.dynamics_function() if isinstance(self.dynamics, MjcfDynamics)
            else self.dynamics,
        )
        _check_variant_model(self.name, nominal, out.model(), edits)
        if own and model_fingerprint(out.model()) == model_fingerprint(nominal):
            tag = ", ".join(f"{k}={v}" for k, v in own.items())
            raise SystemDefinitionError(f"system {self.name!r}: variant({tag}) did not change "
                                        "the compiled model")
        return out

    # -- labels and success ------------------------------------------------------------------
    def classes(self, Z: Array) -> Array:
        """The expert class of each trajectory (n,) in [0, n_experts): the dataset's ``label``."""
        Z = np.atleast_2d(Z)
        if self.expert_labels is not None:
            return np.asarray(self.expert_labels(self, Z), dtype=np.int64)
        return nearest_goal_labels(self, Z)

    @property
    def default_clustering(self) -> str:
        """How a MoE forms its experts unless told: ``"custom"`` where the system has expert
        classes (its own ``expert_labels``, or more than one goal), else ``"auto"`` (the groups
        found from the data)."""
        return "custom" if self.expert_labels is not None or self.n_experts > 1 else "auto"

    @property
    def labeling_names(self) -> tuple[str, ...]:
        return ("expert", *self.labelings)

    def labels(self, Z: Array, labeling: str = "expert") -> Array:
        """Training labels 0..k-1 of trajectories Z (n, m) by a named labeling.

        ``expert``: the expert classes (``classes``), renumbered in order. Another labeling
        (``labelings[name](system, Z)``) refines them: a part of fewer than 2 samples joins the
        part of the smallest label in its expert class; the result is renumbered in order.
        """
        if labeling not in self.labeling_names:
            raise TrajmoeError(f"system {self.name!r} has no labeling {labeling!r} "
                               f"(known: {', '.join(self.labeling_names)})")
        Z = np.atleast_2d(Z)
        classes = self.classes(Z)
        labels = classes
        if labeling != "expert":
            labels = np.asarray(self.labelings[labeling](self, Z), dtype=np.int64)
            _, part, counts = np.unique(labels, return_inverse=True, return_counts=True)
            for i in np.flatnonzero(counts[part] < 2):
                labels[i] = labels[classes == classes[i]].min()
        return np.unique(labels, return_inverse=True)[1].astype(np.int64).reshape(-1)

    def final_error(self, final_states: Array) -> Array:
        """The success error of final states (n, nx) -> (n,)."""
        x = np.atleast_2d(final_states)
        if self.success_error is not None:
            return np.asarray(self.success_error(x), dtype=float)
        return nearest_goal_error(self, x)

    def succeeded(self, final_states: Array) -> tuple[Array, Array]:
        """(errors, success flags) for final states (n, nx)."""
        err = self.final_error(final_states)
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

    def settings_parts(self) -> dict[str, str]:
        """Hashes of everything a dataset's solutions depend on, by part (cached):

        - ``ocp``: ``settings()`` (the OCP numbers and the sampling box; this alone was the
          settings hash of datasets written before the parts were recorded);
        - ``dynamics``: the planning model, CasADi's exact serialisation of f(x, u);
        - ``mjcf``: the compiled MuJoCo model (``model_fingerprint``);
        - ``path``: the OCP's path constraints, when it has them.
        """
        if "parts" not in self._cache:
            import casadi as ca

            x, u = ca.SX.sym("state", self.nx), ca.SX.sym("control", self.nu)
            f = ca.Function("f", [x, u], [self.dynamics_function()(x, u)])
            self._cache["parts"] = {
                "ocp": _digest(json.dumps(self.settings(), sort_keys=True).encode()),
                "dynamics": _digest(f.serialize().encode()),
                "mjcf": model_fingerprint(self.model()),
            }
            if self.path_function() is not None:  # absent without: older hashes stay valid
                self._cache["parts"]["path"] = _digest(self.path_function().serialize().encode())
        return dict(self._cache["parts"])

    def settings_hash(self) -> str:
        """One hash of ``settings_parts()``: equal hashes, equal problems and models."""
        return _digest(json.dumps(self.settings_parts(), sort_keys=True).encode())


def rk4(f, x, u, h, substeps: int = 1):
    """``substeps`` RK4 steps of size h of xdot = f(x, u), u held (CasADi or numeric)."""
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def goal_arrays(system: System) -> tuple[Array, Array]:
    """(targets (n_goals, nx) with 0 where free, mask (nx,) of the states a goal constrains)."""
    goals = system.ocp.goals
    targets = np.array([[0.0 if t is None else float(t) for t in g.target] for g in goals])
    return targets, np.array([t is not None for t in goals[0].target])


def nearest_goal_error(system: System, final_states: Array) -> Array:
    """The default success error: Euclidean distance to the nearest goal over the states the
    goals constrain, angle entries wrapped (so any upright 2k pi + pi counts)."""
    targets, _ = goal_arrays(system)
    x = np.atleast_2d(np.asarray(final_states, dtype=float))
    angles = list(system.angle_states)
    best = np.full(len(x), np.inf)
    for goal, target in zip(system.ocp.goals, targets, strict=True):
        d = x - target
        d[:, angles] = wrap_angle(d[:, angles])
        used = [i for i, t in enumerate(goal.target) if t is not None]
        best = np.minimum(best, np.sqrt(np.sum(d[:, used] ** 2, axis=1)))
    return best


def nearest_goal_labels(system: System, Z: Array) -> Array:
    """The default expert class: the goal the final knot is nearest to (raw angles: the goals
    of different homotopy classes differ by whole turns)."""
    X, _, _ = system.unpack(Z)
    targets, mask = goal_arrays(system)
    d = X[:, -1, None, :] - targets[None]
    return np.argmin(np.sum((d * mask) ** 2, axis=2), axis=1).astype(np.int64)


#: compiled-model arrays that shape the physics (prefixes); visual ones are left out
_PHYSICS_PREFIXES = ("body_", "jnt_", "dof_", "geom_", "site_", "actuator_", "tendon_", "wrap_",
                     "eq_", "pair_", "exclude_", "mesh_", "hfield_")
_VISUAL_SUFFIXES = ("rgba", "matid", "group", "bodyid_user")


def model_fingerprint(model) -> str:
    """Hash of a compiled ``mujoco.MjModel``'s physics: every numeric array of bodies, joints,
    dofs, geoms, sites, actuators, tendons, equalities, contact pairs and meshes, and every
    physics option. What the compiler resolved is covered (includes, defaults, inertias
    computed from geoms), while file layout, comments and colours are not."""
    h = hashlib.sha256()
    for name in sorted(dir(model)):
        if name.startswith(_PHYSICS_PREFIXES) and not name.endswith(_VISUAL_SUFFIXES):
            v = getattr(model, name)
            if isinstance(v, np.ndarray) and v.dtype.kind in "biuf":
                h.update(name.encode() + np.ascontiguousarray(v).tobytes())
    for name in sorted(dir(model.opt)):
        v = getattr(model.opt, name)
        if not name.startswith("_") and isinstance(v, (int, float, np.ndarray)):
            h.update(name.encode() + np.ascontiguousarray(v, dtype=float).tobytes())
    return h.hexdigest()[:16]


def _digest(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()[:16]


def headless_gl() -> None:
    """Without a display, tell MuJoCo/dm_control not to try GLFW (we never render)."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ.setdefault("MUJOCO_GL", "disable")


def _json_float(v: float):
    return v if math.isfinite(v) else ("inf" if v > 0 else "-inf")


def _looks_like_xml(s: str) -> bool:
    return isinstance(s, str) and s.lstrip().startswith("<")


#: The identity of each ``System.variant`` edit, in the order a variant's name lists them.
_VARIANT_IDENTITY = {"mass_scale": 1.0, "damping_scale": 1.0, "armature_scale": 1.0,
                     "frictionloss": None, "gear_scale": 1.0, "force_range_scale": 1.0,
                     "friction_scale": 1.0, "timestep": None}
# the actuator shortcuts through which a default class may set a gear
_ACTUATOR_DEFAULTS = ("general", "motor", "position", "velocity", "intvelocity", "damper",
                      "cylinder", "muscle", "adhesion")


def _bind_main_class(root) -> None:
    """PyMJCF writes the main default class as class "/" but keeps a reference to it by name
    ("main"), which would then name MuJoCo's empty built-in class: bind the references."""
    stack = [root]
    while stack:
        element = stack.pop()
        for attr in ("dclass", "childclass"):
            if getattr(element, attr, None) == "main":
                setattr(element, attr, root.default)
        stack.extend(element.all_children())


def _default_chain(cls) -> list:
    """A PyMJCF default class and the classes it inherits from, up to the main one."""
    chain = []
    while cls is not None and cls.tag == "default":
        chain.append(cls)
        cls = cls.parent
    return chain


def _class_chain(element) -> list:
    """The default classes a PyMJCF element inherits from, nearest first: its class, else the
    nearest enclosing childclass, else the main class."""
    cls, node = element.dclass, element.parent
    while cls is None and node is not None:
        cls, node = getattr(node, "childclass", None), node.parent
    if isinstance(cls, str):  # a reference PyMJCF keeps by name
        cls = None if cls == "main" else element.root.find("default", cls)
    return _default_chain(cls if cls is not None else element.root.default)


def _class_value(cls, tags, attr):
    for tag in tags:
        child = getattr(cls, tag, None)
        value = None if child is None else getattr(child, attr, None)
        if value is not None:
            return value
    return None


def _overlay(builtin, values):
    """The value MuJoCo compiles from ``values`` set farthest first over its built-in default
    (a short array sets the leading entries only)."""
    out = np.array(builtin, dtype=float)
    for v in values:
        if v is None:
            continue
        if out.ndim == 0:
            out = np.array(v, dtype=float)
        else:
            v = np.atleast_1d(np.asarray(v, dtype=float))
            out[: len(v)] = v
    return float(out) if out.ndim == 0 else out


def _scale_attribute(root, elements, tags, attr, scale, *, builtin) -> None:
    """Multiply ``attr`` of every element by ``scale``: in each default class that sets it, on
    each element that sets it, and on an element that inherits MuJoCo's non-zero built-in value
    (explicitly). A scaled array is written in full (a short one would keep inherited entries)."""

    def resolved(chain_far_first, own):
        return _overlay(builtin, [*(_class_value(d, tags, attr) for d in chain_far_first), own])

    updates = []  # computed from the unedited values, then written
    for cls in root.find_all("default"):  # the main class included
        parents = _default_chain(cls)[1:]
        for tag in tags:
            child = getattr(cls, tag, None)
            own = None if child is None else getattr(child, attr, None)
            if own is not None:
                updates.append((child, resolved(parents[::-1], own)))
    for element in elements:
        chain = _class_chain(element)
        own = getattr(element, attr)
        if own is None and any(_class_value(d, tags, attr) is not None for d in chain):
            continue  # scaled in its class
        value = resolved(chain[::-1], own)
        if own is not None or np.any(value != 0):
            updates.append((element, value))
    for target, value in updates:
        setattr(target, attr, value * scale)


def _scale_masses(root, scale) -> None:
    for body in root.find_all("body"):
        inertial = body.inertial
        if inertial is not None:
            inertial.mass = inertial.mass * scale
            if inertial.diaginertia is not None:
                inertial.diaginertia = np.asarray(inertial.diaginertia) * scale
            if inertial.fullinertia is not None:
                inertial.fullinertia = np.asarray(inertial.fullinertia) * scale
    # geom masses or densities set by default classes are scaled in the classes (each once:
    # find_all lists the main class too)
    classes_set_mass = False
    for d in root.find_all("default"):
        if d.geom is not None and d.geom.mass is not None:
            d.geom.mass = d.geom.mass * scale
            classes_set_mass = True
        if d.geom is not None and d.geom.density is not None:
            d.geom.density = d.geom.density * scale
            classes_set_mass = True
    for geom in root.find_all("geom"):
        if geom.mass is not None:
            geom.mass = geom.mass * scale
        elif geom.density is not None or not classes_set_mass:
            geom.density = (1000.0 if geom.density is None else geom.density) * scale


def _force_follows_ctrl(model, i: int) -> bool:
    """Actuator i's force is gain * ctrl: fixed gain, no bias, no activation dynamics."""
    import mujoco

    return (model.actuator_gaintype[i] == mujoco.mjtGain.mjGAIN_FIXED
            and model.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_NONE
            and model.actuator_dyntype[i] == mujoco.mjtDyn.mjDYN_NONE)


def _strength_limits(model) -> tuple[Array, Array]:
    """(ctrlrange scaled, forcerange scaled) masks over the actuators for force_range_scale."""
    ctrl = np.array([bool(model.actuator_ctrllimited[i]) and _force_follows_ctrl(model, i)
                     for i in range(model.nu)], dtype=bool)
    return ctrl, model.actuator_forcelimited.astype(bool)


def _scale_force_ranges(name: str, root, nominal, scale) -> None:
    """Explicit ranges from the compiled nominal model: a class may hold the ctrlrange of a
    motor and of a servo alike, and only the motor's is a strength limit."""
    actuators = root.find_all("actuator")
    if len(actuators) != nominal.nu or any(
            a.name is not None and not nominal.actuator(i).name.endswith(a.name)
            for i, a in enumerate(actuators)):
        raise SystemDefinitionError(
            f"system {name!r}: variant(force_range_scale) cannot match the MJCF's actuators to "
            "the compiled ones")
    ctrl, force = _strength_limits(nominal)
    if not (ctrl.any() or force.any()):
        raise SystemDefinitionError(
            f"system {name!r}: variant(force_range_scale) has no strength limit to scale: no "
            "actuator has a forcerange, nor a ctrlrange on a force proportional to ctrl")
    for i, actuator in enumerate(actuators):
        if ctrl[i]:
            actuator.ctrlrange = nominal.actuator_ctrlrange[i] * scale
        if force[i]:
            actuator.forcerange = nominal.actuator_forcerange[i] * scale


def _check_variant_model(name: str, nominal, model, edits: dict) -> None:
    """The compiled variant changed as each edit states; else SystemDefinitionError naming the
    element PyMJCF could not edit."""

    def label(kind, i: int) -> str:
        element = {"body": model.body, "joint": model.joint, "actuator": model.actuator,
                   "geom": model.geom}[kind](i)
        return f"{kind} {element.name!r}" if element.name else f"{kind} #{i}"

    def expect(key, what, got, want, kind, owner=None, hint=""):
        bad = ~np.isclose(got, want, rtol=1e-9, atol=0.0)
        if bad.ndim > 1:
            bad = bad.any(axis=tuple(range(1, bad.ndim)))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise SystemDefinitionError(
                f"system {name!r}: variant({key}={edits[key]}) could not set the {what} of "
                f"{label(kind, i if owner is None else int(owner[i]))} "
                f"({np.round(got[i], 12).tolist()} instead of {np.round(want[i], 12).tolist()})"
                f"{hint}")

    if "mass_scale" in edits:
        expect("mass_scale", "mass", model.body_mass, nominal.body_mass * edits["mass_scale"],
               "body", hint="; give its geoms or inertial explicit masses")
    for key, attr in (("damping_scale", "damping"), ("armature_scale", "armature")):
        if key in edits:
            expect(key, attr, getattr(model, f"dof_{attr}"),
                   getattr(nominal, f"dof_{attr}") * edits[key], "joint", nominal.dof_jntid)
    if "frictionloss" in edits:
        import mujoco

        free = nominal.jnt_type[nominal.dof_jntid] == mujoco.mjtJoint.mjJNT_FREE
        if edits["frictionloss"] > 0 and free.all():
            raise SystemDefinitionError(
                f"system {name!r}: variant(frictionloss) has no hinge, slide or ball joint to "
                "set it on (a free joint takes none)")
        want = np.where(free, nominal.dof_frictionloss, edits["frictionloss"])
        expect("frictionloss", "frictionloss", model.dof_frictionloss, want, "joint",
               nominal.dof_jntid)
    if "gear_scale" in edits:
        expect("gear_scale", "gear", model.actuator_gear,
               nominal.actuator_gear * edits["gear_scale"], "actuator")
    if "force_range_scale" in edits:
        ctrl, force = _strength_limits(nominal)
        s = edits["force_range_scale"]
        expect("force_range_scale", "ctrlrange", model.actuator_ctrlrange,
               np.where(ctrl[:, None], s, 1.0) * nominal.actuator_ctrlrange, "actuator")
        expect("force_range_scale", "forcerange", model.actuator_forcerange,
               np.where(force[:, None], s, 1.0) * nominal.actuator_forcerange, "actuator")
    if "friction_scale" in edits:
        expect("friction_scale", "friction", model.geom_friction,
               nominal.geom_friction * edits["friction_scale"], "geom",
               hint="; give it all three friction coefficients")
    if "timestep" in edits and model.opt.timestep != edits["timestep"]:
        raise SystemDefinitionError(
            f"system {name!r}: variant(timestep={edits['timestep']}) compiled a timestep of "
            f"{model.opt.timestep}")


def _check_derived_dynamics(s: System, fail) -> None:
    """A system planning on its MJCF: supported features, state (qpos, qvel), controls ctrl
    within the ctrlranges; the joint limits tighten the OCP's state bounds."""
    from optimal_control.mjcf_dynamics import UnsupportedModel, check_supported, joint_limit_bounds

    model = s.model()
    try:
        check_supported(model, contacts=s.dynamics.contacts)
    except UnsupportedModel as exc:
        fail("dynamics", f"'mjcf': {exc}")
    if s.nx != model.nq + model.nv or s.nu != model.nu:
        fail("dynamics", f"'mjcf' needs (qpos, qvel) states and ctrl controls: "
                         f"{model.nq + model.nv} states and {model.nu} controls, got {s.nx} and "
                         f"{s.nu}")
    lo, hi = model.actuator_ctrlrange.T
    limited = model.actuator_ctrllimited.astype(bool)
    if np.any(limited & ((np.asarray(s.ocp.u_lower) < lo) | (np.asarray(s.ocp.u_upper) > hi))):
        fail("ocp.u_lower", f"must lie inside the actuators' ctrlrange {lo.tolist()} / "
                            f"{hi.tolist()} (MuJoCo clamps ctrl; the planning model does not)")
    q_lo, q_hi = joint_limit_bounds(model)
    pad = np.full(model.nv, np.inf)
    x_lo = np.maximum(s.ocp.x_lower, np.concatenate([q_lo, -pad]))
    x_hi = np.minimum(s.ocp.x_upper, np.concatenate([q_hi, pad]))
    object.__setattr__(s, "ocp", dataclasses.replace(
        s.ocp, x_lower=tuple(x_lo.tolist()), x_upper=tuple(x_hi.tolist())))


def _check_obstacles(s: System, fail) -> None:
    """The obstacle geoms exist, and every geom pair MuJoCo's collision filter tests involves
    one (so that any contact MuJoCo reports is a contact with an obstacle)."""
    import mujoco

    from optimal_control.mjcf_dynamics import contact_pairs

    model = s.model()
    ids = {g: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in s.obstacle_geoms}
    missing = [g for g, i in ids.items() if i < 0]
    if missing:
        fail("obstacle_geoms", f"names geoms the MJCF does not have: {', '.join(missing)}")
    other = [(a, b) for a, b in contact_pairs(model)
             if a not in ids.values() and b not in ids.values()]
    if other:
        a, b = other[0]
        fail("obstacle_geoms", f"geoms {a} and {b} can collide but neither is an "
                               "obstacle: contacts would be ambiguous (set their contype/"
                               "conaffinity to 0)")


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
    if s.dynamics == "mjcf":
        object.__setattr__(s, "dynamics", MjcfDynamics())
    for fname in ("dynamics", "success_error", "expert_labels"):
        v = getattr(s, fname)
        if isinstance(v, MjcfDynamics) and fname == "dynamics":
            continue
        if not callable(v) and not (v is None and fname != "dynamics"):
            fail(fname, f"must be callable, 'mjcf' or MjcfDynamics, got {type(v).__name__}")
    if s.mujoco is None:
        if nx % 2:
            fail("mujoco", f"must be given: {nx} states are not (qpos, qvel) of equal sizes")
        object.__setattr__(s, "mujoco", joint_state_map(nq=nx // 2))
    for fname, typ in (("ocp", OCP), ("sampling", Sampling), ("mujoco", MujocoMap),
                       ("validation", Validation), ("tracking", TrackingSettings)):
        if not isinstance(getattr(s, fname), typ):
            fail(fname, f"must be a {typ.__name__}, got {type(getattr(s, fname)).__name__}")
    for fname, typ in (("rl_task", RLTask), ("figures", ReportFigures)):
        if getattr(s, fname) is not None and not isinstance(getattr(s, fname), typ):
            fail(fname, f"must be a {typ.__name__} or None, got "
                        f"{type(getattr(s, fname)).__name__}")
    if not isinstance(s.labelings, Mapping) or not all(
            isinstance(k, str) and k != "expert" and callable(v) for k, v in s.labelings.items()):
        fail("labelings", "must map names (not 'expert') to callables labeling(system, Z)")
    if s.n_experts is None:
        object.__setattr__(s, "n_experts", len(s.ocp.goals))
    if not isinstance(s.n_experts, int) or s.n_experts < 1:
        fail("n_experts", f"must be a positive int, got {s.n_experts!r}")
    if not isinstance(s.success_tolerance, (int, float)) or not s.success_tolerance > 0:
        fail("success_tolerance", f"must be a positive number, got {s.success_tolerance!r}")

    o = s.ocp
    for fname in ("x_lower", "x_upper"):  # unbounded states unless given
        if getattr(o, fname) is None:
            bound = -np.inf if fname == "x_lower" else np.inf
            o = dataclasses.replace(o, **{fname: (bound,) * nx})
            object.__setattr__(s, "ocp", o)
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
    m = o.control_margin
    if not isinstance(m, numbers.Real) or isinstance(m, bool) or not 0.0 <= m < 1.0:
        fail("ocp.control_margin", f"must be a number in [0, 1), got {m!r}")
    if not o.goals:
        fail("ocp.goals", "must list at least one terminal goal")
    for g in o.goals:
        if not isinstance(g, Goal) or len(g.target) != nx:
            fail("ocp.goals", f"entries must be Goal with {nx} targets, got {g!r}")
    if not (o.initial_guess is None or callable(o.initial_guess)
            or o.initial_guess in INITIAL_GUESSES):
        fail("ocp.initial_guess", f"must be a callable, None or one of "
                                  f"{', '.join(map(repr, INITIAL_GUESSES))}, got "
                                  f"{o.initial_guess!r}")
    if not o.guesses:
        fail("ocp.guesses", "must name at least one initial guess")

    if isinstance(s.dynamics, MjcfDynamics):
        _check_derived_dynamics(s, fail)
    if s.obstacle_geoms:
        object.__setattr__(s, "obstacle_geoms", tuple(s.obstacle_geoms))
        _check_obstacles(s, fail)
    if o.path_constraints is not None and not callable(o.path_constraints):
        fail("ocp.path_constraints", "must be callable h(x) or None")

    sm = s.sampling
    if len(sm.lower) != nx or len(sm.upper) != nx:
        fail("sampling.lower", f"sampling box must have {nx} entries per bound (the initial state)")
    if any(a > b for a, b in zip(sm.lower, sm.upper, strict=True)):
        fail("sampling.lower", "must not exceed sampling.upper")
    if not (isinstance(sm.cold_samples, int) and sm.cold_samples >= 1):
        fail("sampling.cold_samples", f"must be an int >= 1, got {sm.cold_samples!r}")
    if sm.per_class is not None and not (isinstance(sm.per_class, int) and sm.per_class >= 0):
        fail("sampling.per_class", f"must be None or an int >= 0, got {sm.per_class!r}")
    if not (isinstance(sm.max_sweeps, int) and sm.max_sweeps >= 0):
        fail("sampling.max_sweeps", f"must be an int >= 0, got {sm.max_sweeps!r}")
    if sm.fill not in FILL_MODES:
        fail("sampling.fill", f"must be one of {', '.join(FILL_MODES)}, got {sm.fill!r}")
    for fname in ("recheck", "smooth"):
        classes = getattr(sm, fname)
        if not isinstance(classes, tuple) or not all(
                isinstance(c, int) and 0 <= c < s.n_experts for c in classes):
            fail(f"sampling.{fname}", f"must be a tuple of expert classes 0..{s.n_experts - 1}, "
                 f"got {classes!r}")
    if set(sm.recheck) & set(sm.smooth):
        fail("sampling.smooth", f"shares classes {sorted(set(sm.recheck) & set(sm.smooth))} "
             "with sampling.recheck")
    if sm.grid_steps is not None and (
        len(sm.grid_steps) != nx or any(st <= 0 for st in sm.grid_steps)
    ):
        fail("sampling.grid_steps", f"must be {nx} positive steps")

    t = s.rl_task
    if t is not None:
        if len(t.state_weights) != nx or len(t.control_weights) != nu:
            fail("rl_task", f"needs {nx} state_weights and {nu} control_weights")
        for region, (lo_r, hi_r) in t.regions.items():
            if len(lo_r) != nx or len(hi_r) != nx:
                fail("rl_task.regions", f"{region!r} needs {nx} entries per bound")
        if t.env_id is None:
            object.__setattr__(s, "rl_task", dataclasses.replace(
                t, env_id=f"trajmoe/{s.name.capitalize()}-v0"))
