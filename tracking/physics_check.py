"""Physics validation of a System: does MuJoCo move the way the planning model says?

Four checks (``trajmoe validate-system``):
  (a) the MJCF compiles and its sizes agree with the spec;
  (b) at seeded random (x, u) in the system's box, the CasADi xdot against MuJoCo's (from
      ``mj_forward``; the map's ``state_rate`` turns qacc into the OCP state's derivative);
  (c) open loop: one smooth control sequence, integrated by both over the system's horizon
      (a sequence stops before an OCP state bound or an MJCF joint limit, and says so);
  (d) oracle (``report.extra["oracle"]``): the OCP solved exactly (every cold start of
      ``system.ocp.starts``, the cheapest converged solve kept) at the first n seeded validation
      initial states, each solution tracked by the default ``Tracker`` in MuJoCo. Solves that
      converge from no start are reported but not counted against the oracle; ok when at least
      ``ORACLE_MIN_RATE`` of the converged ones succeed (all of them for n <= 1000).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np

from optimal_control.registry import check_system
from optimal_control.system import System, rk4, wrap_angle

#: the oracle check passes when at least this share of the converged exact solutions succeed
ORACLE_MIN_RATE = 0.999


@dataclass
class PhysicsReport:
    system: str
    compiles: bool
    nq: int
    nv: int
    nu: int
    derivative_samples: int
    derivative_max_rel_error: float
    derivative_rtol: float
    openloop_sequences: int
    openloop_horizon: float
    openloop_max_final_error: float
    openloop_tol: float
    openloop_per_sequence: list[float] = field(default_factory=list)
    openloop_limits: list[str] = field(default_factory=list)  # sequences stopped at a limit
    extra: dict = field(default_factory=dict)

    @property
    def derivative_ok(self) -> bool:
        return self.derivative_max_rel_error <= self.derivative_rtol

    @property
    def openloop_ok(self) -> bool:
        return self.openloop_max_final_error <= self.openloop_tol

    @property
    def passed(self) -> bool:
        return self.compiles and self.derivative_ok and self.openloop_ok and all(
            v.get("ok", True) for v in self.extra.values() if isinstance(v, dict)
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(derivative_ok=self.derivative_ok, openloop_ok=self.openloop_ok,
                 passed=self.passed)
        return d


def _box_samples(rng, lower, upper, n):
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    return lo + rng.random((n, len(lo))) * (hi - lo)


def derivative_error(system: System, n: int = 1000, seed: int = 0) -> float:
    """Max over n seeded (x, u) of the relative error
    ||xdot_mujoco - xdot_casadi||_2 / max(||xdot_casadi||_2, 1e-6)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
    X = _box_samples(rng, system.sampling.lower, system.sampling.upper, n)
    U = _box_samples(rng, system.ocp.u_lower, system.ocp.u_upper, n)
    f_cas = system.xdot(X, U)
    model = system.model()
    data = mujoco.MjData(model)
    qpos, qvel = system.mujoco.to_mujoco(X, U)
    ctrl = system.mujoco.ctrl(X, U)
    f_mj = np.empty_like(f_cas)
    for i in range(n):
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:], data.ctrl[:] = qpos[i], qvel[i], ctrl[i]
        mujoco.mj_forward(model, data)
        f_mj[i] = system.mujoco.state_rate(data.qpos.copy(), data.qvel.copy(), data.qacc.copy())
    err = np.linalg.norm(f_mj - f_cas, axis=1) / np.maximum(np.linalg.norm(f_cas, axis=1), 1e-6)
    return float(err.max())


def smooth_controls(system: System, times: np.ndarray, rng) -> np.ndarray:
    """A sum of two sines per control, within half of the control range about its middle."""
    lo, hi = np.asarray(system.ocp.u_lower), np.asarray(system.ocp.u_upper)
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    freq = rng.uniform(0.1, 0.4, size=(2, system.nu))
    phase = rng.uniform(0, 2 * np.pi, size=(2, system.nu))
    wave = sum(np.sin(2 * np.pi * freq[j] * times[:, None] + phase[j]) for j in range(2)) / 2
    return mid + 0.5 * half * wave


def _rk4_step(system: System, h: float):
    import casadi as ca

    x, u = ca.SX.sym("state", system.nx), ca.SX.sym("control", system.nu)
    return ca.Function("rk4", [x, u], [rk4(system.dynamics_function(), x, u, h)])


def state_difference(system: System, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a - b with angle entries wrapped."""
    d = np.asarray(a, float) - np.asarray(b, float)
    idx = list(system.angle_states)
    d[..., idx] = wrap_angle(d[..., idx])
    return d


@dataclass
class OpenLoopRun:
    """One open-loop sequence: the final-state discrepancy, and where it stopped early when
    the state reached an OCP state bound or an MJCF joint limit (None: the whole horizon)."""

    error: float
    stopped_at: float | None = None
    limit: str | None = None


_SCALAR_JOINTS = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


def _limit_reached(system: System, model, qpos, qvel) -> str | None:
    """Which OCP state bound or MJCF joint limit the state has reached, if any."""
    x = np.asarray(system.mujoco.from_mujoco(qpos, qvel), float)
    o = system.ocp
    for i, name in enumerate(system.state_names):
        if x[i] <= o.x_lower[i] or x[i] >= o.x_upper[i]:
            bound = o.x_lower[i] if x[i] <= o.x_lower[i] else o.x_upper[i]
            return f"state {name!r} reached its OCP bound {bound:g}"
    for j in np.flatnonzero(model.jnt_limited):
        if int(model.jnt_type[j]) not in _SCALAR_JOINTS:
            continue
        q = qpos[model.jnt_qposadr[j]]
        lo, hi = model.jnt_range[j]
        margin = model.jnt_margin[j]
        if q <= lo + margin or q >= hi - margin:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"
            return f"joint {name!r} reached its MJCF limit {lo if q <= lo + margin else hi:g}"
    return None


def openloop_runs(system: System, n_sequences: int = 5, seed: int = 0) -> list[OpenLoopRun]:
    """MuJoCo vs the planning model under the same smooth control sequence (controls held per
    physics step), one run per sequence. A sequence stops before the first state that reaches
    an OCP state bound or a joint limit (where a limit force would act that the planning model
    does not have) and is compared there; the run names the limit."""
    model = system.model()
    data = mujoco.MjData(model)
    h = float(model.opt.timestep)
    steps = int(round(system.validation.openloop_horizon / h))
    times = np.arange(steps) * h
    step = _rk4_step(system, h).mapaccum(steps)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 12]))
    x0s = system.parameters("validation", n=n_sequences, seed=seed)
    runs = []
    for x0 in x0s:
        U = smooth_controls(system, times, rng)
        x_cas = np.concatenate([np.asarray(x0, float)[:, None], np.asarray(step(x0, U.T))], 1)
        mujoco.mj_resetData(model, data)
        qpos, qvel = system.mujoco.to_mujoco(x0, U[0])
        data.qpos[:], data.qvel[:] = qpos, qvel
        mujoco.mj_forward(model, data)
        done, limit = steps, None
        last = data.qpos.copy(), data.qvel.copy()
        for k in range(steps):
            x = system.mujoco.from_mujoco(data.qpos, data.qvel)
            data.ctrl[:] = system.mujoco.ctrl(x, U[k])
            mujoco.mj_step(model, data)
            limit = _limit_reached(system, model, data.qpos, data.qvel)
            if limit is not None:
                done = k  # compare at the last state before the limit
                break
            last = data.qpos.copy(), data.qvel.copy()
        x_mj = np.asarray(system.mujoco.from_mujoco(*last), float)
        if not np.all(np.isfinite(x_mj)):
            runs.append(OpenLoopRun(float("inf")))
            continue
        err = float(np.abs(state_difference(system, x_mj, x_cas[:, done])).max())
        runs.append(OpenLoopRun(err, None if limit is None else done * h, limit))
    return runs


def openloop_errors(system: System, n_sequences: int = 5, seed: int = 0) -> list[float]:
    """Final-state discrepancy (inf-norm, angles wrapped) per sequence (``openloop_runs``)."""
    return [r.error for r in openloop_runs(system, n_sequences, seed)]


def exact_solutions(system: System, P: np.ndarray, transcription=None):
    """Globally best exact solutions at initial states P (n, nx): every cold start of
    ``system.ocp.starts`` with the OCP's transcription, the cheapest converged kept (as the
    dataset generator's phase 0 does). Returns (Z (n, m) with NaN rows where no start
    converged, converged (n,) bool, statuses (n, n_starts) str, cost (n,), goal (n,))."""
    from optimal_control.ocp import Transcription
    from optimal_control.solve import improves

    tr = transcription if transcription is not None else Transcription(system)
    starts = system.ocp.starts
    n = len(P)
    Z = np.full((n, system.trajectory_dim), np.nan)
    cost = np.full(n, np.inf)
    goal = np.full(n, -1, dtype=np.int64)
    statuses = np.empty((n, len(starts)), dtype=object)
    for i, x0 in enumerate(np.asarray(P, float)):
        for s, (g, guess) in enumerate(starts):
            r = tr.solve_cold(x0, g, guess)
            statuses[i, s] = r.status
            if r.converged and improves(r.cost, cost[i]):
                Z[i], cost[i], goal[i] = r.z, r.cost, g
    return Z, np.isfinite(cost), statuses, cost, goal


def oracle_check(system: System, n: int = 20, seed: int = 0, workers: int = 2,
                 tracker=None) -> dict:
    """Check (d): exact OCP solutions at the first n seeded validation initial states, tracked
    in MuJoCo with ``tracker`` (default ``Tracker(system)``). Returns the ``extra["oracle"]``
    entry: ok, summary and the figures (n, converged, not_converged, success, success_rate,
    min_rate, reasons, failures, not_converged_samples, seconds)."""
    import time

    from tracking.rollout import Tracker

    t0 = time.perf_counter()
    P = system.parameters("validation", n=n, seed=seed)
    Z, conv, statuses, cost, goal = exact_solutions(system, P)
    t_solve = time.perf_counter() - t0
    tracker = Tracker(system) if tracker is None else tracker
    idx = np.flatnonzero(conv)
    res = tracker.rollout_batch(P[idx], Z[idx], workers=workers) if len(idx) else None
    m = int(len(idx))
    k = res.n_success if res is not None else 0
    ok = m > 0 and k >= ORACLE_MIN_RATE * m - 1e-9
    failures = []
    if res is not None:
        for j in np.flatnonzero(~res.success):
            i = int(idx[j])
            failures.append({
                "sample": i, "x0": P[i].tolist(), "goal": int(goal[i]),
                "tf": float(Z[i, -1]), "reason": str(res.reason[j]),
                "error": _json_num(res.error[j]),
                "final_state": [_json_num(v) for v in res.final_state[j]],
            })
    not_conv = [{"sample": int(i), "x0": P[i].tolist(),
                 "statuses": [str(v) for v in statuses[i]]} for i in np.flatnonzero(~conv)]
    summary = f"oracle_success {k}/{m}"
    if m < n:
        summary += f" ({n - m} of {n} solves converged from no start, not counted)"
    if res is not None and k < m:
        summary += " — failures: " + ", ".join(
            f"{r} {c}" for r, c in sorted(res.counts().items()) if r != "ok")
    if m == 0:
        summary += " — no exact solution to track"
    return {
        "ok": bool(ok), "summary": summary, "n": int(n), "seed": int(seed),
        "converged": m, "not_converged": int(n - m), "success": int(k),
        "success_rate": float(k / m) if m else 0.0, "min_rate": ORACLE_MIN_RATE,
        "reasons": res.counts() if res is not None else {},
        "max_error": _json_num(float(np.max(res.error))) if m else None,
        "success_tolerance": float(system.success_tolerance),
        "failures": failures, "not_converged_samples": not_conv,
        "solve_seconds": round(t_solve, 3),
        "seconds": round(time.perf_counter() - t0, 3),
    }


def _json_num(v) -> float | None:
    """A float for JSON: None for inf/NaN (json.dumps would write the non-standard Infinity)."""
    v = float(v)
    return v if np.isfinite(v) else None


def validate_system(system: System, *, n: int = 1000, n_sequences: int = 5,
                    seed: int = 0, oracle: int = 20, workers: int = 2) -> PhysicsReport:
    """Run checks (a)–(d) (the oracle check (d) on ``oracle`` seeded validation states; 0 skips
    it); raises SystemDefinitionError if the MJCF does not compile or its sizes disagree with
    the spec (check (a))."""
    check_system(system)
    model = system.model()
    runs = openloop_runs(system, n_sequences=n_sequences, seed=seed)
    ol = [r.error for r in runs]
    extra = {}
    if oracle > 0:
        extra["oracle"] = oracle_check(system, n=oracle, seed=seed, workers=workers)
    return PhysicsReport(
        system=system.name,
        compiles=True,
        nq=model.nq,
        nv=model.nv,
        nu=model.nu,
        derivative_samples=n,
        derivative_max_rel_error=derivative_error(system, n=n, seed=seed),
        derivative_rtol=system.validation.derivative_rtol,
        openloop_sequences=n_sequences,
        openloop_horizon=system.validation.openloop_horizon,
        openloop_max_final_error=max(ol),
        openloop_tol=system.validation.openloop_tol,
        openloop_per_sequence=ol,
        openloop_limits=[f"sequence {i + 1} stopped at {r.stopped_at:.3g} s: {r.limit} "
                         "(compared there)" for i, r in enumerate(runs) if r.limit is not None],
        extra=extra,
    )
