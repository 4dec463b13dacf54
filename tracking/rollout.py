"""TVLQR tracking of trajectory vectors inside MuJoCo, batched over many rollouts.

One rollout: the System's MJCF, started at x0; every control period (default 50 Hz, a whole
number of physics steps) the controller reads the MuJoCo state, maps it to the OCP state and
applies

    u_j = clip(u_ref_j - K_j (x_j - x_ref_j), u_lower, u_upper)

held for the period (zero-order hold of MuJoCo's ``ctrl = system.mujoco.ctrl(x_j, u_j)``; for the
vehicle the steering command u_theta * v is thus held at the control rate). K comes from a
finite-horizon discrete Riccati pass along the reference linearised with the planning model
(``tracking.lqr``); the horizon is tf plus ``settle_time``, during which the reference is the
equilibrium nearest to the final knot. Success is ``system.succeeded`` at the end (angles
wrapped there; the feedback error itself uses raw angles, consistent with the continuous
reference).

Rollouts run in a ``mujoco.batch.Batch`` (a thread pool stepping every live simulation one
control period per call), in chunks to bound memory, through ``closed_loop``: the one batched
loop, which also runs policies (``Tracker.rollout_policy``, the deep-RL baseline). Results
depend only on (x0, Z) and the Tracker's settings: not on the chunking, the thread count or the
other rollouts of the batch.

Reasons: ``ok`` (success), ``missed`` (finished, final state outside the tolerance),
``diverged`` (a MuJoCo warning, or the tracking error beyond ``divergence_limit``), ``nan``
(non-finite state), ``collision`` (a system with ``obstacle_geoms`` touched one: stopped at
that physics step), ``invalid-reference`` (NaN/inf, tf <= 0 or absurd entries in Z: not run),
``invalid-initial-state`` (non-finite x0, or entries beyond 1e6: not run).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from optimal_control.system import System, model_fingerprint
from tracking.lqr import PlanningModel, riccati
from tracking.reference import (
    ABSURD,
    align_angles,
    check_references,
    nearest_equilibrium,
    sample_reference,
    shift_reference,
)

REASONS = ("ok", "missed", "diverged", "nan", "collision", "invalid-reference",
           "invalid-initial-state")


def default_weights(system: System):
    """Per-control-period LQR weights (Q, R, Qf) from the system's spec.

    Q = diag(10 for angle states, 1 for the others); R = 0.1 diag(control_weights / u_max^2),
    each control normalised by its bound; Qf = 10 Q.
    """
    q = np.ones(system.nx)
    q[list(system.angle_states)] = 10.0
    umax = np.maximum(np.abs(system.ocp.u_lower), np.abs(system.ocp.u_upper))
    r = 0.1 * np.asarray(system.ocp.control_weights, dtype=float) / umax**2
    Q = np.diag(q)
    return Q, np.diag(r), 10.0 * Q


@dataclass
class RolloutResults:
    """Outcome of n rollouts. Arrays are indexed by rollout.

    final_state (n, nx), error (n,) = the system's success error of the final state (inf when
    not run or diverged), success (n,) bool, reason (n,) str, steps (n,) control periods
    executed, horizon (n,) control periods planned (tf + settle), x0 (n, nx) and Z (n, m) the
    inputs. With ``record``: ``time`` (J+1,) at the control rate and per rollout ``states``
    (n, J+1, nx), ``controls`` (n, J, nu) (the OCP controls applied), ``ref_states``,
    ``ref_controls``, ``tracking_error`` (n, J+1) = ||x - x_ref||_2 (raw angles); NaN past a
    rollout's end.
    """

    system_name: str
    final_state: np.ndarray
    error: np.ndarray
    success: np.ndarray
    reason: np.ndarray
    steps: np.ndarray
    horizon: np.ndarray
    x0: np.ndarray
    Z: np.ndarray
    control_period: float
    tf: np.ndarray
    time: np.ndarray | None = None
    states: np.ndarray | None = None
    controls: np.ndarray | None = None
    ref_states: np.ndarray | None = None
    ref_controls: np.ndarray | None = None
    tracking_error: np.ndarray | None = None
    settings: dict = field(default_factory=dict)
    returns: np.ndarray | None = None   # a policy's episode return (n,)
    reached: np.ndarray | None = None   # a policy's episode ended in the goal radius (n,)
    replans: np.ndarray | None = None   # replanning: re-solves taken (n,); -1: did not replan
    plan_seconds: np.ndarray | None = None  # replanning: wall seconds of the re-solves (n,)

    def __len__(self) -> int:
        return len(self.success)

    @property
    def n_success(self) -> int:
        return int(self.success.sum())

    @property
    def recorded(self) -> bool:
        return self.states is not None

    def counts(self) -> dict[str, int]:
        """How many rollouts ended for each reason (reasons that occurred)."""
        keys, cnt = np.unique(self.reason, return_counts=True)
        return {str(k): int(c) for k, c in zip(keys, cnt, strict=True)}

    def select(self, idx) -> RolloutResults:
        """The rollouts ``idx`` (indices or a boolean mask) as their own results."""
        idx = np.arange(len(self))[np.asarray(idx)] if np.asarray(idx).dtype == bool \
            else np.asarray(idx, dtype=np.int64)
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("system_name", "control_period", "time", "settings") or v is None:
                out[f.name] = v
            else:
                out[f.name] = v[idx]
        return RolloutResults(**out)

    @staticmethod
    def concatenate(parts: list[RolloutResults]) -> RolloutResults:
        first = parts[0]
        out = {}
        J = max((len(p.time) for p in parts if p.time is not None), default=0)
        for f in dataclasses.fields(first):
            v = getattr(first, f.name)
            if f.name in ("system_name", "control_period", "settings"):
                out[f.name] = v
            elif f.name == "time":
                out[f.name] = None if v is None else np.arange(J) * first.control_period
            elif f.name in _REPLANNING and any(getattr(p, f.name) is not None for p in parts):
                # a part that did not replan: -1 re-solves, NaN seconds
                out[f.name] = np.concatenate([
                    getattr(p, f.name) if getattr(p, f.name) is not None
                    else np.full(len(p), _REPLANNING[f.name]) for p in parts])
            elif v is None:
                out[f.name] = None
            elif f.name in ("states", "controls", "ref_states", "ref_controls",
                            "tracking_error"):
                length = J if f.name in ("states", "ref_states", "tracking_error") else J - 1
                out[f.name] = np.concatenate(
                    [_pad(getattr(p, f.name), length) for p in parts], axis=0)
            else:
                out[f.name] = np.concatenate([getattr(p, f.name) for p in parts], axis=0)
        return RolloutResults(**out)

    def summary(self) -> str:
        c = ", ".join(f"{k} {v}" for k, v in sorted(self.counts().items()))
        return f"{self.system_name}: {self.n_success}/{len(self)} succeeded ({c})"


def _draw_ids(draw_ids, n: int) -> np.ndarray:
    """The ids whose noise and forces n rollouts draw: ``draw_ids``, checked, or 0 … n-1."""
    ids = np.arange(n) if draw_ids is None else np.asarray(draw_ids, dtype=np.int64)
    if ids.shape != (n,):
        raise ValueError(f"draw_ids needs one id per rollout ({n}), got {ids.shape}")
    return ids


#: the replanning fields of RolloutResults, with their value for rollouts that did not replan
_REPLANNING = {"replans": -1, "plan_seconds": np.nan}


def _pad(a: np.ndarray, length: int) -> np.ndarray:
    if a.shape[1] >= length:
        return a[:, :length]
    pad = np.full((a.shape[0], length - a.shape[1]) + a.shape[2:], np.nan)
    return np.concatenate([a, pad], axis=1)


class Tracker:
    """TVLQR tracking of a System's trajectory vectors in MuJoCo.

    Args (None: the system's ``TrackingSettings``, ``system.tracking``):
        system: the System (its MJCF is the simulator, its CasADi dynamics the planning model).
        control_rate: controller frequency in Hz; the period is rounded to a whole number of
            physics steps (the model's timestep).
        settle_time: seconds after tf during which the controller stabilises the equilibrium
            nearest to the reference's final state; success is judged at tf + settle_time.
        Q, R, Qf: per-control-period LQR weights (default ``default_weights(system)``).
        interpolation: ``"hermite"`` (cubic, knot slopes from the planning model) or
            ``"linear"`` states between knots.
        substeps: RK4 steps per control period in the discretised planning model.
        divergence_limit: a tracking error (inf-norm, raw units) beyond this is ``diverged``.
        max_tf: longest tf accepted (default 2 x the OCP's upper tf bound); longer references
            are ``invalid-reference``.
        model: an MjModel to simulate instead of the system's own (e.g. a perturbed variant);
            the controller still plans with the nominal CasADi model. The Tracker simulates a
            copy (with collision detection off when no geom pair can collide).
        latency: control latency in physics steps: each control reaches the actuators that
            many steps after the state it was computed from was read (0: none).
        obs_noise: standard deviation of Gaussian noise on the state the feedback sees, one
            per state (or one for all); the physics and the success judge the true state.
        noise_seed: seed of that noise and of the external forces; rollout i's draws depend
            only on (noise_seed, i).
        wind: a constant external acceleration (model units, e.g. m/s^2) of every body (the
            force mass x wind at its centre of mass), in a direction drawn per rollout
            perpendicular to gravity (in the x-y plane without gravity).
        push: one push per rollout: every body's velocity changed by this much (model units)
            over one control period, at a time drawn in [0, tf), in a drawn direction as wind's.
        replanner: replanning (with ``replan_every``): every ``replan_every`` seconds of a plan
            (rounded to whole control periods) the rollout's state as the feedback sees it is
            re-solved from, ``replanner.replan(states, warm)`` (e.g. an
            ``optimal_control.planner.Planner``) given the rest of the plan as a warm start
            (``shift_reference``) and returning plans (``z``, ``converged``, ``seconds``); a
            converged one ending by ``max_tf`` replaces the plan from that period on (its own
            references and gains), else the plan goes on. No re-solve once less than one
            replanning period of the plan is left. ``replanner.settings()`` names what its plans
            depend on (the rollout cache's key).
        replan_every: seconds between re-solves of a plan.
    """

    def __init__(self, system: System, control_rate: float | None = None,
                 settle_time: float | None = None, Q=None, R=None, Qf=None,
                 interpolation: str | None = None, substeps: int | None = None,
                 divergence_limit: float | None = None, max_tf: float | None = None, model=None,
                 latency: int | None = None, obs_noise=None, noise_seed: int | None = None,
                 wind: float | None = None, push: float | None = None, replanner=None,
                 replan_every: float | None = None):
        # arguments left None take the system's defaults (``system.tracking``)
        d = system.tracking
        control_rate = d.control_rate if control_rate is None else control_rate
        settle_time = d.settle_time if settle_time is None else settle_time
        Q = d.Q if Q is None else Q
        R = d.R if R is None else R
        Qf = d.Qf if Qf is None else Qf
        interpolation = d.interpolation if interpolation is None else interpolation
        substeps = d.substeps if substeps is None else substeps
        divergence_limit = d.divergence_limit if divergence_limit is None else divergence_limit
        latency = d.latency if latency is None else latency
        obs_noise = d.obs_noise if obs_noise is None else obs_noise
        noise_seed = d.noise_seed if noise_seed is None else noise_seed
        wind = d.wind if wind is None else wind
        push = d.push if push is None else push
        if not control_rate > 0:
            raise ValueError(f"control_rate must be positive, got {control_rate!r}")
        if not settle_time >= 0:
            raise ValueError(f"settle_time must be >= 0, got {settle_time!r}")
        if interpolation not in ("hermite", "linear"):
            raise ValueError(f"interpolation must be 'hermite' or 'linear', got {interpolation!r}")
        self.system = system
        self.model = _fast_model(system.model() if model is None else copy.copy(model))
        self.model_fingerprint = model_fingerprint(self.model)  # the model is never replaced
        self.timestep = float(self.model.opt.timestep)
        self.physics_per_control = max(1, int(round(1.0 / (control_rate * self.timestep))))
        self.control_period = self.physics_per_control * self.timestep
        self.settle_time = float(settle_time)
        dQ, dR, dQf = default_weights(system)
        self.Q = dQ if Q is None else _matrix(Q, system.nx, "Q")
        self.R = dR if R is None else _matrix(R, system.nu, "R")
        self.Qf = dQf if Qf is None else _matrix(Qf, system.nx, "Qf")
        self.interpolation = interpolation
        self.substeps = int(substeps)
        self.divergence_limit = float(divergence_limit)
        self.max_tf = 2.0 * system.ocp.tf_bounds[1] if max_tf is None else float(max_tf)
        if not (isinstance(latency, int | np.integer) and latency >= 0):
            raise ValueError(f"latency must be a whole number of physics steps >= 0, got "
                             f"{latency!r}")
        self.latency = int(latency)
        noise = np.zeros(system.nx) if obs_noise is None else np.asarray(obs_noise, dtype=float)
        if noise.size not in (1, system.nx):
            raise ValueError(f"obs_noise needs one value or one per state ({system.nx} for "
                             f"{system.name}), got {noise.size}")
        noise = np.broadcast_to(noise.ravel(), (system.nx,)).copy()
        if not (np.isfinite(noise).all() and (noise >= 0).all()):
            raise ValueError(f"obs_noise must be >= 0 per state, got {obs_noise!r}")
        self.obs_noise, self.noise_seed = noise, int(noise_seed)
        for name, value in (("wind", wind), ("push", push)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        self.wind, self.push = float(wind), float(push)
        if (replanner is None) != (replan_every is None):
            raise ValueError("replanning needs both a replanner and replan_every")
        if replanner is not None:
            if not (np.isfinite(replan_every) and replan_every > 0):
                raise ValueError(f"replan_every must be a positive number of seconds, got "
                                 f"{replan_every!r}")
            if not (hasattr(replanner, "replan") and hasattr(replanner, "settings")):
                raise ValueError("a replanner needs replan(states, warm) and settings()")
        self.replanner = replanner
        self.replan_periods = (None if replanner is None else
                               max(1, int(round(replan_every / self.control_period))))
        # the period re-solves come at: whole control periods
        self.replan_every = (None if replanner is None
                             else self.replan_periods * self.control_period)
        self.u_lower = np.asarray(system.ocp.u_lower, dtype=float)
        self.u_upper = np.asarray(system.ocp.u_upper, dtype=float)
        self._planning: dict[int, PlanningModel] = {}

    def settings(self) -> dict:
        """What the rollouts depend on besides the states and the references: the controller's
        settings and (``model``) the fingerprint of the MuJoCo model simulated, so that results
        cached for one model variant are never handed to another."""
        return {
            "model": self.model_fingerprint,
            "control_period": self.control_period, "physics_timestep": self.timestep,
            "settle_time": self.settle_time, "interpolation": self.interpolation,
            "substeps": self.substeps, "divergence_limit": self.divergence_limit,
            "max_tf": self.max_tf, "Q": self.Q.tolist(), "R": self.R.tolist(),
            "Qf": self.Qf.tolist(), **self.effects(), **self._replanning(),
        }

    def _replanning(self) -> dict:
        if self.replanner is None:
            return {}
        return {"replan_every": self.replan_every, "replanner": self.replanner.settings()}

    def replace(self, **changes) -> Tracker:
        """A Tracker with these arguments changed and the others as this one's (``model``
        None: this one's), sharing its planning models while the control period stays."""
        args = dict(control_rate=1.0 / self.control_period, settle_time=self.settle_time,
                    Q=self.Q, R=self.R, Qf=self.Qf, interpolation=self.interpolation,
                    substeps=self.substeps, divergence_limit=self.divergence_limit,
                    max_tf=self.max_tf, model=self.model, latency=self.latency,
                    obs_noise=self.obs_noise, noise_seed=self.noise_seed, wind=self.wind,
                    push=self.push, replanner=self.replanner, replan_every=self.replan_every)
        args.update({k: v for k, v in changes.items() if not (k == "model" and v is None)})
        if "replanner" in changes and changes["replanner"] is None:
            args["replan_every"] = None
        new = Tracker(self.system, **args)
        if (new.control_period, new.substeps) == (self.control_period, self.substeps):
            new._planning = self._planning
        return new

    def effects(self) -> dict:
        """The simulation effects set (latency, observation noise, wind, push), none when
        nominal."""
        out = {}
        if self.latency:
            out["latency"] = self.latency
        if self.obs_noise.any():
            out["obs_noise"] = self.obs_noise.tolist()
        if self.wind:
            out["wind"] = self.wind
        if self.push:
            out["push"] = self.push
        if self.obs_noise.any() or self.wind or self.push:
            out["noise_seed"] = self.noise_seed
        return out

    def planning_model(self, threads: int = 1) -> PlanningModel:
        if threads not in self._planning:
            self._planning[threads] = PlanningModel(
                self.system, self.control_period, self.substeps, threads)
        return self._planning[threads]

    # ------------------------------------------------------------------------------------------
    def rollout(self, x0, Z, record: bool = True) -> RolloutResults:
        """One rollout from x0 (nx,) tracking Z (m,): results of length 1."""
        return self.rollout_batch(np.atleast_2d(x0), np.atleast_2d(Z), workers=1, record=record)

    def rollout_batch(self, X0, Z, workers: int = 2, record: bool = False,
                      chunk_size: int = 512, progress=None, draw_ids=None) -> RolloutResults:
        """Rollouts from X0 (n, nx) tracking Z (n, m) (or one Z (m,) for all).

        ``workers`` threads step the simulations; ``record`` keeps the time series (memory:
        ~ n x (tf + settle) x rate x (2 nx + 2 nu + 1) x 8 bytes). ``progress(k)`` is called after
        every chunk with k = the number of rollouts finished so far (cumulative, up to n).
        ``draw_ids`` (n,): the ids whose noise and external forces each rollout draws (default
        its index): rollouts with the same id meet the same noise and pushes.
        """
        s = self.system
        X0 = np.atleast_2d(np.asarray(X0, dtype=float))
        Z = np.asarray(Z, dtype=float)
        if Z.ndim == 1:
            Z = np.broadcast_to(Z, (X0.shape[0], Z.shape[0]))
        if X0.shape[1] != s.nx:
            raise ValueError(f"initial states of {s.name} have {s.nx} entries, got {X0.shape[1]}")
        if Z.shape[1] != s.trajectory_dim:
            raise ValueError(f"trajectory vectors of {s.name} have {s.trajectory_dim} entries, "
                             f"got {Z.shape[1]}")
        if Z.shape[0] != X0.shape[0]:
            raise ValueError(f"{X0.shape[0]} initial states but {Z.shape[0]} trajectory vectors")
        n = X0.shape[0]
        draw_ids = _draw_ids(draw_ids, n)
        workers = max(1, int(workers))
        if n == 0:
            return self._run_chunk(X0, Z, workers, record, np.arange(0))
        # chunks of similar length (sorted by tf): less padding, bounded memory; the results
        # do not depend on the chunking
        with np.errstate(invalid="ignore"):
            tf = np.where(np.isfinite(Z[:, -1]) & (Z[:, -1] > 0), Z[:, -1], 0.0)
            tf = np.minimum(tf, self.max_tf)
        order = np.argsort(tf, kind="stable")
        steps = np.ceil((tf + self.settle_time) / self.control_period) + 1
        parts, start = [], 0
        while start < n:
            stop = start + 1
            while (stop < n and stop - start < chunk_size
                   and (stop + 1 - start) * steps[order[stop]] <= self.MAX_CHUNK_STEPS):
                stop += 1
            idx = order[start:stop]
            parts.append(self._run_chunk(X0[idx], Z[idx], workers, record, draw_ids[idx]))
            if progress is not None:
                progress(stop)
            start = stop
        res = parts[0] if len(parts) == 1 else RolloutResults.concatenate(parts)
        return res.select(np.argsort(order, kind="stable"))

    # rollouts x control periods per chunk (~300 bytes each for a 4-state system)
    MAX_CHUNK_STEPS = 400_000

    def rollout_policy(self, policy, X0, task, workers: int = 1, progress=None,
                       draw_ids=None, tf=None) -> RolloutResults:
        """Episodes of ``policy(obs (n, d), u_lower, u_upper) -> controls (n, nu)`` from each
        x0 in X0 (n, nx), on ``task`` (``tracking.gym_env.TaskSpec``: observation, reward,
        clipping, control period, step limit), through the same loop as the tracking.

        Step for step what ``tracking.gym_env.SystemEnv`` computes from the same model: at
        each period the task's clipped control is held for ``task.n_sub`` physics steps; an
        episode ends in the goal radius (``reached``), at a non-finite state, at a collision with
        an obstacle (``task.failure_reward``) or after ``task.max_steps`` periods. Success is
        ``system.succeeded`` on the final state; ``returns`` sums the task's rewards.
        ``progress(k)`` is called once at the end.

        The tracker's simulation effects act as on a tracked rollout: the latency delays each
        control, the policy observes the state with the observation noise, wind and a push act
        on the bodies. ``draw_ids`` (n,): the ids whose noise and forces each episode draws
        (default its index); ``tf`` (n,): the time within which the push comes (default the
        episode's step limit; a study passes the oracle's tf of each state, so that the
        policy is pushed when the tracked plans are).
        """
        s = self.system
        X0 = np.atleast_2d(np.asarray(X0, dtype=float))
        n = len(X0)
        if round(task.control_dt / self.timestep) != task.n_sub:
            raise ValueError(f"task control_dt {task.control_dt} does not match the model")
        returns = np.zeros(n)
        reached = np.zeros(n, dtype=bool)
        bad = np.zeros(n, dtype=bool)
        u_prev = np.zeros((n, s.nu))
        draw_ids = _draw_ids(draw_ids, n)
        budget = task.max_steps * task.control_dt
        tf = np.full(n, budget) if tf is None else np.where(
            np.isfinite(tf), np.asarray(tf, dtype=float), budget)
        noise = self._observation_noise(draw_ids, task.max_steps + 1)

        def control(j, ids, x, warned):
            go = np.ones(len(ids), dtype=bool)
            if j > 0:  # the reward of the step that led to x
                nan = ~np.isfinite(x).all(axis=1)
                r, hit = task.reward(np.where(nan[:, None], 0.0, x), u_prev[ids])
                returns[ids] += np.where(nan, task.failure_reward, r)
                reached[ids] = hit & ~nan
                bad[ids] = nan
                go = ~(hit | nan)
            seen = x[go] if noise is None else x[go] + noise[ids[go], j]
            u = task.clip(policy(task.observe(seen), self.u_lower, self.u_upper))
            u_prev[ids[go]] = u
            return u, go

        loop = closed_loop(self.model, s, X0, np.zeros((n, s.nu)), control,
                           max_periods=task.max_steps, nstep=task.n_sub, workers=workers,
                           delay=self.latency,
                           forces=self._external_forces(draw_ids, tf, task.control_dt))
        final = loop.final
        finite = np.isfinite(final).all(axis=1)
        err, ok = s.succeeded(np.where(finite[:, None], final, 0.0)) if n else (
            np.zeros(0), np.zeros(0, bool))
        returns[loop.collision] += task.failure_reward
        ok = ok & finite & ~loop.collision
        reason = np.where(ok, "ok", np.where(finite, "missed", "nan")).astype(object)
        reason[loop.engine_error] = "diverged"
        reason[loop.collision] = "collision"
        reason = reason.astype(str)
        if progress is not None:
            progress(n)
        return RolloutResults(
            system_name=s.name, final_state=final, error=np.where(finite, err, np.inf),
            success=ok, reason=reason, steps=loop.steps,
            horizon=np.full(n, task.max_steps, dtype=np.int64), x0=X0, Z=np.zeros((n, 0)),
            control_period=task.control_dt, tf=np.full(n, np.nan),
            settings={"policy": True, "control_dt": task.control_dt,
                      "max_steps": task.max_steps, "model": self.model_fingerprint,
                      **self.effects()}, returns=returns, reached=reached)

    # ------------------------------------------------------------------------------------------
    def _observation_noise(self, rows: np.ndarray, periods: int) -> np.ndarray | None:
        """(len(rows), periods, nx) noise of rollouts ``rows`` (their indices in the batch)."""
        if not self.obs_noise.any():
            return None
        if len(rows) == 0:
            return np.zeros((0, periods, self.system.nx))
        return np.stack([np.random.default_rng(np.random.SeedSequence([self.noise_seed, int(i)]))
                         .normal(size=(periods, self.system.nx)) for i in rows]) * self.obs_noise

    def _external_forces(self, rows: np.ndarray, tf: np.ndarray, period: float | None = None):
        """``forces(j, ids) -> (len(ids), nbody, 6)`` of rollouts ``rows`` (their indices in the
        batch; ``ids`` index ``rows``) at control period j (of ``period`` seconds, default the
        tracker's): the wind, plus the push in its period; None without either."""
        if not (self.wind or self.push):
            return None
        m = self.model
        g = np.asarray(m.opt.gravity, dtype=float)
        # an orthonormal basis of the plane perpendicular to gravity (x-y without gravity)
        axis = g / np.linalg.norm(g) if np.linalg.norm(g) > 0 else np.array([0.0, 0.0, 1.0])
        e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        draws = np.array([np.random.default_rng(np.random.SeedSequence(
            [self.noise_seed, int(i), 1])).random(3) for i in rows]).reshape(-1, 3)
        wind_dir = (np.cos(2 * np.pi * draws[:, :1]) * e1
                    + np.sin(2 * np.pi * draws[:, :1]) * e2)
        push_dir = (np.cos(2 * np.pi * draws[:, 1:2]) * e1
                    + np.sin(2 * np.pi * draws[:, 1:2]) * e2)
        period = self.control_period if period is None else period
        push_period = np.floor(draws[:, 2] * np.nan_to_num(tf) / period)
        mass = np.asarray(m.body_mass, dtype=float)

        def forces(j, ids):
            acc = self.wind * wind_dir[ids]
            if self.push:
                acc = acc + (push_period[ids] == j)[:, None] * (
                    self.push / period) * push_dir[ids]
            out = np.zeros((len(ids), m.nbody, 6))
            out[:, :, :3] = mass[None, :, None] * acc[:, None, :]
            return out

        return forces

    def _references(self, Z: np.ndarray, n_steps: np.ndarray, workers: int):
        """``(xr (n, J+1, nx), ur (n, J, nu), K (n, J, nu, nx))``: the references of the
        trajectory vectors ``Z`` on the control grid over ``n_steps`` periods (tf, then the
        settle equilibrium nearest to the final knot) and the TVLQR gains along them."""
        s, dt = self.system, self.control_period
        n, nx, nu = len(Z), s.nx, s.nu
        plan = self.planning_model(workers)
        Xk, U, tf = s.unpack(Z)
        xe, ue = nearest_equilibrium(plan, Xk[:, -1], U[:, -1], self.u_lower, self.u_upper)
        xe = np.where(np.isfinite(xe), xe, Xk[:, -1])
        ue = np.where(np.isfinite(ue), ue, U[:, -1])
        xr, ur = sample_reference(s, plan, Z, dt, np.maximum(n_steps, 1), xe, ue,
                                  self.interpolation)
        Jr = ur.shape[1]
        # linearise along the reference; in the settle phase (the period starts after tf)
        # every point of a rollout is its equilibrium: one evaluation each
        moving = (np.arange(Jr)[None, :] * dt) <= tf[:, None] + 1e-12
        A = np.empty((n, Jr, nx, nx))
        B = np.empty((n, Jr, nx, nu))
        _, A[moving], B[moving] = plan.discrete(xr[:, :Jr][moving], ur[moving])
        _, Ae, Be = plan.discrete(xe, ue)
        rows_s, cols_s = np.nonzero(~moving)
        A[rows_s, cols_s] = Ae[rows_s]
        B[rows_s, cols_s] = Be[rows_s]
        return xr, ur, riccati(A, B, self.Q, self.R, self.Qf, n_steps)

    def _run_chunk(self, X0, Z, workers, record, rows) -> RolloutResults:
        s = self.system
        n, nx, nu = X0.shape[0], s.nx, s.nu
        dt = self.control_period
        reason = np.full(n, "", dtype=object)
        valid_ref = check_references(s, Z, self.max_tf) if n else np.zeros(0, bool)
        with np.errstate(invalid="ignore"):
            valid_x0 = np.isfinite(X0).all(axis=1) & (np.abs(X0) < ABSURD).all(axis=1)
        reason[~valid_ref] = "invalid-reference"
        reason[valid_ref & ~valid_x0] = "invalid-initial-state"
        live = valid_ref & valid_x0
        Zs = np.where(live[:, None], Z, 0.0)
        Zs[~live, -1] = 1.0                       # a harmless placeholder for skipped rollouts
        tf = s.unpack(Zs)[2]
        n_steps = np.where(live, np.ceil((tf + self.settle_time) / dt - 1e-9).astype(np.int64), 0)
        J = int(n_steps.max()) if n else 0
        xr, ur, K = self._references(Zs, n_steps, workers)

        x0 = align_angles(s, np.where(live[:, None], X0, 0.0), xr[:, 0])
        final = np.full((n, nx), np.nan)
        steps = np.zeros(n, dtype=np.int64)
        if record:
            states = np.full((n, J + 1, nx), np.nan)
            controls = np.full((n, J, nu), np.nan)
            terr = np.full((n, J + 1), np.nan)

        ids_all = np.flatnonzero(live)
        last = np.full((n, nx), np.nan)
        noise = self._observation_noise(rows, J + 1)
        replanning = self.replanner is not None
        if replanning:  # the plan each rollout follows, since which period, and its re-solves
            current, since = Zs.copy(), np.zeros(n, dtype=np.int64)
            replans, plan_seconds = np.zeros(n, dtype=np.int64), np.zeros(n)
            most = int(np.ceil((self.max_tf + self.settle_time) / dt))

        def grow(length: int) -> None:
            """Room for periods up to ``length`` (a new plan ends later than the first)."""
            nonlocal xr, ur, K, noise, J
            if length <= J:
                return
            more = max(length, J + J // 2) - J
            xr, ur, K = (np.concatenate([a, np.zeros((n, more) + a.shape[2:])], axis=1)
                         for a in (xr, ur, K))
            J += more
            noise = self._observation_noise(rows, J + 1)  # the same draws, more of them
            if record:
                nonlocal states, controls, terr
                states, controls, terr = (_pad(a, a.shape[1] + more)
                                          for a in (states, controls, terr))

        def replan(j, ids, seen):
            """Re-solve the rollouts ``ids`` due at period j from the states they see; take
            the converged plans that end by ``max_tf``."""
            due = (j - since[ids] == self.replan_periods) & (
                current[ids, -1] - (j - since[ids]) * dt >= self.replan_periods * dt)
            if not due.any():
                return
            ids, seen = ids[due], seen[due]
            warm = shift_reference(s, current[ids], (j - since[ids]) * dt, seen)
            plans = self.replanner.replan(seen, warm)
            plan_seconds[ids] += [p.seconds for p in plans]
            Znew = np.array([p.z for p in plans])
            ok = (np.array([p.converged for p in plans], dtype=bool)
                  & check_references(s, Znew, self.max_tf)
                  & (j * dt + Znew[:, -1] <= self.max_tf))
            since[ids] = j      # a failed re-solve is tried again one replanning period later
            if not ok.any():
                return
            ids, Znew = ids[ok], Znew[ok]
            horizon = np.ceil((Znew[:, -1] + self.settle_time) / dt - 1e-9).astype(np.int64)
            grow(j + int(horizon.max()))
            xr_new, ur_new, K_new = self._references(Znew, horizon, workers)
            for r, i in enumerate(ids):
                h = horizon[r]
                xr[i, j:j + h + 1] = xr_new[r, :h + 1]
                ur[i, j:j + h], K[i, j:j + h] = ur_new[r, :h], K_new[r, :h]
            current[ids], n_steps[ids] = Znew, j + horizon
            replans[ids] += 1

        def control(j, rows, x, warned):
            """TVLQR at period j: stop failed and finished rollouts, feedback for the rest."""
            ids = ids_all[rows]
            if replanning and j > 0:
                fine = ~warned & np.isfinite(x).all(axis=1) & (j < n_steps[ids])
                seen = x if noise is None else x + noise[ids, j]
                replan(j, ids[fine], seen[fine])
            e = x - xr[ids, j]
            bad_nan = ~np.isfinite(x).all(axis=1)
            bad_div = ~bad_nan & (np.abs(e).max(axis=1) > self.divergence_limit)
            if record:
                states[ids, j] = x
                terr[ids, j] = np.linalg.norm(e, axis=1)
            fail = warned | bad_nan | bad_div
            reason[ids[fail & bad_nan & ~warned]] = "nan"
            reason[ids[fail & ~(bad_nan & ~warned)]] = "diverged"
            # after a warning MuJoCo has reset the state: report the last one read
            last[ids] = np.where(warned[:, None], last[ids], x)
            go = ~fail & (j < n_steps[ids])
            if not go.any():
                return np.zeros((0, nu)), go
            seen = e if noise is None else e + noise[ids, j]  # what the feedback sees
            u = ur[ids[go], j] - np.einsum("nij,nj->ni", K[ids[go], j], seen[go])
            u = np.clip(u, self.u_lower, self.u_upper)
            if record:
                controls[ids[go], j] = u
            return u, go

        loop = closed_loop(self.model, s, x0[ids_all], ur[ids_all, 0], control,
                           max_periods=most if replanning else J,
                           nstep=self.physics_per_control, workers=workers,
                           delay=self.latency,
                           forces=self._external_forces(rows[ids_all], tf[ids_all]))
        final[ids_all], steps[ids_all] = last[ids_all], loop.steps
        hit = ids_all[loop.collision]
        final[hit] = loop.final[loop.collision]
        if record:  # the recorded path ends where the contact is
            states[hit, steps[hit]] = final[hit]
        final[ids_all[loop.engine_error]] = np.nan
        reason[ids_all[loop.engine_error]] = "diverged"
        reason[ids_all[loop.collision]] = "collision"

        err, ok = s.succeeded(np.where(np.isfinite(final), final, 0.0)) if n else (
            np.zeros(0), np.zeros(0, bool))
        err = np.where(np.isfinite(final).all(axis=1), err, np.inf)
        ok = ok & np.isfinite(final).all(axis=1) & (reason == "")
        reason[(reason == "") & ok] = "ok"
        reason[reason == ""] = "missed"
        err = np.where(np.isin(reason, ("ok", "missed")), err, np.inf)
        res = RolloutResults(
            system_name=s.name, final_state=final, error=err, success=ok,
            reason=reason.astype(str), steps=steps, horizon=n_steps, x0=np.array(X0),
            Z=np.array(Z), control_period=dt, tf=np.where(live, tf, np.nan),
            settings=self.settings(),
        )
        if replanning:
            res.replans, res.plan_seconds = replans, plan_seconds
        if record:
            J = int(n_steps.max()) if n else 0
            res.time = np.arange(J + 1) * dt
            res.states, res.controls = states[:, :J + 1], controls[:, :J]
            past = np.arange(J + 1)[None, :] > n_steps[:, None]
            rs = np.where(past[..., None] | ~live[:, None, None], np.nan, xr[:, :J + 1])
            rc = np.where(past[:, 1:, None] | ~live[:, None, None], np.nan, ur[:, :J])
            res.ref_states, res.ref_controls, res.tracking_error = rs, rc, terr[:, :J + 1]
        return res


@dataclass
class LoopOutcome:
    """Per simulation of ``closed_loop``: ``final`` (n, nx) the OCP state read at the period
    it stopped (NaN after an engine error), ``steps`` (n,) control periods stepped,
    ``engine_error`` (n,) bool, ``collision`` (n,) bool: touched an obstacle."""

    final: np.ndarray
    steps: np.ndarray
    engine_error: np.ndarray
    collision: np.ndarray


def closed_loop(model, system: System, x0: np.ndarray, u0: np.ndarray, control, *,
                max_periods: int, nstep: int, workers: int = 1, delay: int = 0,
                forces=None) -> LoopOutcome:
    """n closed-loop simulations of ``model`` in one ``mujoco.batch.Batch``, one control period
    (``nstep`` physics steps, zero-order hold of ``ctrl = system.mujoco.ctrl(x, u)``) at a time.

    The ONE batched loop of trajmoe: TVLQR tracking and policies both run through it. Starts
    at the OCP states x0 (n, nx) (with u0 (n, nu) for the state map). At period j = 0 ..
    max_periods the live simulations' OCP states x are read, and ``control(j, ids, x, warned)``
    (``ids`` the simulations' indices, ``warned`` those with a new MuJoCo warning) returns
    ``(u, go)``: the mask of ``ids`` that step on and their controls u (go.sum(), nu); the
    others stop at period j. Every simulation stops after period ``max_periods``.

    ``delay``: control latency in physics steps: the control decided at a period reaches the
    actuators ``delay`` physics steps later (until then the one before holds; zero before the
    first). ``forces(j, ids)``: the external forces (len(ids), nbody, 6) (MuJoCo's
    ``xfrc_applied``: force and torque at each body's centre of mass) held over period j.

    A system with ``obstacle_geoms`` is stepped by ``Batch.rollout``, which reports the contact
    count after every physics step: a simulation that touches an obstacle stops there
    (``collision``, ``final`` the state at that step; every possible contact involves an
    obstacle, as the System checks). The initial states are not checked: a start in contact
    shows at the first step that stays in contact.
    """
    import mujoco
    import mujoco.batch

    mp = system.mujoco
    n = len(x0)
    final = np.full((n, system.nx), np.nan)
    steps = np.zeros(n, dtype=np.int64)
    engine = np.zeros(n, dtype=bool)
    collision = np.zeros(n, dtype=bool)
    if n == 0:
        return LoopOutcome(final, steps, engine, collision)
    batch = mujoco.batch.Batch(model, n, nthread=workers)
    qpos_b, qvel_b, ctrl_b = batch.bind("qpos"), batch.bind("qvel"), batch.bind("ctrl")
    qp0, qv0 = mp.to_mujoco(x0, u0)
    qpos_b[:] = qp0
    qvel_b[:] = qv0
    ctrl_b[:] = 0.0
    xfrc_b = batch.bind("xfrc_applied") if forces is not None else None
    running = np.ones(n, dtype=bool)
    warn0 = batch.warning[:, :, 1].sum(axis=1).copy()
    # the controls of the last periods, for the latency: period j applies those of j - lag
    lag, split = divmod(int(delay), nstep)
    history = np.zeros((n, lag + 2, model.nu))
    with np.errstate(invalid="ignore", over="ignore"):
        for j in range(max_periods + 1):
            ids = np.flatnonzero(running)
            if len(ids) == 0:
                break
            x = np.asarray(mp.from_mujoco(qpos_b[ids], qvel_b[ids]), dtype=float)
            warned = batch.warning[ids, :, 1].sum(axis=1) > warn0[ids]
            u, go = control(j, ids, x, warned)
            if j == max_periods:
                go = np.zeros(len(ids), dtype=bool)
            stop = ~go
            final[ids[stop]] = x[stop]
            steps[ids[stop]] = j
            running[ids[stop]] = False
            if not go.any():
                break
            ids = ids[go]
            history[ids, j % (lag + 2)] = mp.ctrl(x[go], u)
            if forces is not None:
                xfrc_b[ids] = forces(j, ids)

            # (physics steps, period whose controls act) of this period: those decided at
            # period j - lag, after `split` steps of the ones before (zero before the first)
            parts = [(split, j - lag - 1)] if split else []
            parts.append((nstep - split, j - lag))
            bad = np.zeros(len(ids), dtype=bool)
            rec = None
            if system.obstacle_geoms:  # buffers of ours survive an engine error in the call
                rec = {"ncon": np.zeros((len(ids), nstep), np.int32),
                       "qpos": np.zeros((len(ids), nstep, model.nq)),
                       "qvel": np.zeros((len(ids), nstep, model.nv))}
            start = 0
            for count, period in parts:
                now = ~bad
                ctrl_b[ids[now]] = history[ids[now], period % (lag + 2)] if period >= 0 else 0.0
                try:
                    if rec is not None and count == nstep:  # the whole period at once
                        batch.rollout(count, ids=ids, record=tuple(rec), out=rec)
                    elif rec is not None:
                        out = {k: np.ascontiguousarray(v[now, start:start + count])
                               for k, v in rec.items()}
                        try:
                            batch.rollout(count, ids=ids[now], record=tuple(rec), out=out)
                        finally:
                            for k in rec:
                                rec[k][now, start:start + count] = out[k]
                    else:
                        batch.step(ids[now], nstep=count)
                except mujoco.batch.SimulationError as exc:  # an engine error: those stop
                    hit = np.isin(ids, exc.ids)
                    bad |= hit
                    engine[ids[hit]] = True
                    steps[ids[hit]] = j
                    running[ids[hit]] = False
                start += count
            if rec is not None:
                touched = (rec["ncon"] > 0) & ~bad[:, None]
                rows = np.flatnonzero(touched.any(axis=1))
                if len(rows):  # stop at the first physics step in contact
                    k = touched[rows].argmax(axis=1)
                    hit = ids[rows]
                    collision[hit] = True
                    final[hit] = mp.from_mujoco(rec["qpos"][rows, k], rec["qvel"][rows, k])
                    steps[hit] = j + 1
                    running[hit] = False
    return LoopOutcome(final, steps, engine, collision)


def _fast_model(model):
    """Skip collision detection when no geom pair can ever collide (no contype/conaffinity
    match, no explicit pairs): the same physics, bit for bit, ~1.5x faster for the built-ins."""
    import mujoco

    ct = model.geom_contype.astype(np.int64)
    ca = model.geom_conaffinity.astype(np.int64)
    can = (ct[:, None] & ca[None, :]) | (ca[:, None] & ct[None, :])
    if model.npair == 0 and not can.any() and model.nflex == 0:
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    return model


def _matrix(M, n, name):
    M = np.asarray(M, dtype=float)
    if M.ndim == 1:
        M = np.diag(M)
    if M.shape != (n, n):
        raise ValueError(f"{name} must be ({n}, {n}) or a diagonal of {n}, got shape {M.shape}")
    return M


def rollout_batch(system: System, X0, Z, workers: int = 2, record: bool = False,
                  chunk_size: int = 512, progress=None, **tracker_options) -> RolloutResults:
    """Track Z (n, m) from X0 (n, nx) with ``Tracker(system, **tracker_options)``."""
    return Tracker(system, **tracker_options).rollout_batch(
        X0, Z, workers=workers, record=record, chunk_size=chunk_size, progress=progress)

