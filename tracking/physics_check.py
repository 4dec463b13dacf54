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

import math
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
    in MuJoCo with ``tracker`` (default ``Tracker(system)``); when TVLQR misses, tracked again
    re-solving from the MuJoCo state (as the preflight does), and ok when either reaches
    ``ORACLE_MIN_RATE``. Returns the ``extra["oracle"]`` entry: ok, summary and the figures
    (n, converged, not_converged, success, success_rate, min_rate, reasons, failures,
    not_converged_samples, resolved_success, diagnosis, seconds)."""
    import time

    from optimal_control.solve import counted_eval_warnings
    from tracking.rollout import Tracker

    t0 = time.perf_counter()
    P = system.parameters("validation", n=n, seed=seed)
    with counted_eval_warnings():  # a failing cold start's NaN lines, not printed
        Z, conv, statuses, cost, goal = exact_solutions(system, P)
    t_solve = time.perf_counter() - t0
    tracker = Tracker(system) if tracker is None else tracker
    idx = np.flatnonzero(conv)
    res = (tracker.rollout_batch(P[idx], Z[idx], workers=workers, record=True)
           if len(idx) else None)
    m = int(len(idx))
    diagnosis = []  # why the oracle missed, when it did
    if (res is not None and res.n_success < m) or m < n:
        diagnosis = diagnosis_lines(system, diagnose(system, P[idx], Z[idx], res)
                                    if res is not None else [], statuses[~conv])
    k = res.n_success if res is not None else 0
    ok = m > 0 and k >= ORACLE_MIN_RATE * m - 1e-9
    resolved = None  # TVLQR missed: do the plans track when re-solved from MuJoCo's state?
    if m > 0 and not ok:
        resolved, every = resolved_success(system, tracker, P[idx], Z[idx])
        ok = resolved >= ORACLE_MIN_RATE * m - 1e-9
        diagnosis.append(f"re-solving every {every:.3g} s from the MuJoCo state: {resolved} of "
                         f"{m} tracked" + (" (judge this system with replanning rows)" if ok
                                           else ""))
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
    if resolved is not None:
        summary += f" with TVLQR, {resolved}/{m} re-solving"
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
        "failures": failures, "not_converged_samples": not_conv, "diagnosis": diagnosis,
        "resolved_success": resolved,
        "solve_seconds": round(t_solve, 3),
        "seconds": round(time.perf_counter() - t0, 3),
    }


def resolved_success(system: System, tracker, P, Z) -> tuple[int, float]:
    """How many of the plans ``Z`` from ``P`` ``tracker`` follows when it re-solves them every
    quarter of their median tf from the MuJoCo state (``Planner(system, None)``: from the rest
    of the plan alone), and that period."""
    from optimal_control.planner import Planner

    every = max(float(np.median(Z[:, -1])) / 4, tracker.control_period)
    replanning = tracker.replace(replanner=Planner(system, None), replan_every=every)
    return replanning.rollout_batch(P, Z, workers=1).n_success, every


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


# -- why a plan cannot be tracked ------------------------------------------------------------
#: a control knot this close to a bound (share of the range) counts as riding it
AT_BOUND = 0.01
#: share of the plan's control knots at the bounds above which TVLQR has little authority left
SATURATED = 0.3


def openloop_departure(system: System, x0, z) -> float | None:
    """The plan ``z``'s controls replayed open loop in MuJoCo from ``x0``, each interval's
    control held for a whole number of physics steps (the step shortened to divide the
    interval, so that MuJoCo reaches each knot's time): the first knot time at which the state
    is more than the success tolerance from the plan's knot (angles wrapped), or None when it
    stays within it to tf."""
    X, U, tf = system.unpack(np.asarray(z, float))
    model = system.model()
    N = len(X)
    dt = tf / (N - 1)
    steps = max(1, math.ceil(dt / float(model.opt.timestep) - 1e-9))
    model.opt.timestep = dt / steps
    data = mujoco.MjData(model)
    qpos, qvel = system.mujoco.to_mujoco(np.asarray(x0, float), U[0])
    data.qpos[:], data.qvel[:] = qpos, qvel
    mujoco.mj_forward(model, data)
    for k in range(1, N):
        for _ in range(steps):
            x = system.mujoco.from_mujoco(data.qpos, data.qvel)
            data.ctrl[:] = system.mujoco.ctrl(x, U[k - 1])
            mujoco.mj_step(model, data)
        x = np.asarray(system.mujoco.from_mujoco(data.qpos, data.qvel), float)
        gap = np.linalg.norm(state_difference(system, x, X[k]))
        if not np.isfinite(gap) or gap > system.success_tolerance:
            return float(k * dt)
    return None


def diagnose(system: System, X0, Z, res=None) -> list[dict]:
    """Why each plan ``Z[i]`` from ``X0[i]`` may not be tracked: the share of its control knots
    at the plan's bounds and at the actuators' range, when its open-loop replay in MuJoCo leaves
    the tolerance (``openloop_departure``), and, from ``res`` (RolloutResults recorded with
    ``record=True``), when the tracking error first exceeded the tolerance. One dict each."""
    lo, hi = system.ocp.plan_bounds()
    a_lo, a_hi = np.asarray(system.ocp.u_lower, float), np.asarray(system.ocp.u_upper, float)
    tol = AT_BOUND * (a_hi - a_lo)
    out = []
    for i, (x0, z) in enumerate(zip(np.asarray(X0, float), np.asarray(Z, float), strict=True)):
        X, U, tf = system.unpack(z)
        d = {"tf": float(tf),
             "at_plan_bounds": float(np.mean((U <= lo + tol) | (U >= hi - tol))),
             "at_actuator_limits": float(np.mean((U <= a_lo + tol) | (U >= a_hi - tol))),
             "openloop_leaves_at": openloop_departure(system, x0, z)}
        if res is not None and res.tracking_error is not None:
            over = np.flatnonzero(res.tracking_error[i] > system.success_tolerance)
            d["tracking_leaves_at"] = float(res.time[over[0]]) if len(over) else None
            d["reason"] = str(res.reason[i])
        out.append(d)
    return out


def diagnosis_lines(system: System, diags: list[dict], statuses=None) -> list[str]:
    """What ``diagnose``'s dicts say, and what to try, in a few lines (``statuses``: the cold
    starts' IPOPT statuses per state, for the states that converged from none)."""
    lines = []
    if diags:
        sat = np.array([d["at_plan_bounds"] for d in diags])
        lines.append(f"plans at the control bounds: median {np.median(sat):.0%} of the knots "
                     f"(max {sat.max():.0%}); at the actuators' range "
                     f"{np.median([d['at_actuator_limits'] for d in diags]):.0%}")
        if np.median(sat) >= SATURATED and system.ocp.control_margin == 0:
            lines.append("  -> the feedback has no authority where a plan saturates: set "
                         "OCP.control_margin (e.g. 0.2) so that plans leave it some")
        tf = np.array([d["tf"] for d in diags])
        leave = np.array([np.inf if d["openloop_leaves_at"] is None else d["openloop_leaves_at"]
                          for d in diags])
        left = np.isfinite(leave)
        lines.append(f"open loop in MuJoCo: {int(left.sum())} of {len(diags)} plans leave the "
                     f"tolerance {system.success_tolerance:g} before tf" + (
                         f", after a median {np.median(leave[left]):.2f} s of "
                         f"{np.median(tf[left]):.2f} s" if left.any() else ""))
        if left.any() and np.median(leave[left] / tf[left]) < 0.5:
            lines.append("  -> the motion is sensitive to small errors: re-solve from the "
                         "MuJoCo state as it goes (a [[planners]] row with replan_every)")
        grew = [d.get("tracking_leaves_at") for d in diags if "tracking_leaves_at" in d]
        missed = [d for d in diags if d.get("reason") not in (None, "ok")]
        if grew:
            times = [t for t, d in zip(grew, diags, strict=False) if t is not None
                     and d.get("reason") != "ok"]
            lines.append(f"TVLQR tracking: {len(missed)} of {len(grew)} missed" + (
                f"; their error first exceeded the tolerance at a median {np.median(times):.2f} s"
                if times else ""))
    if statuses is not None and len(statuses):
        flat = sorted({str(s) for row in statuses for s in row})
        lines.append(f"{len(statuses)} states converged from no cold start (IPOPT: "
                     f"{', '.join(flat[:3])})")
        if system.ocp.initial_guess is None:
            lines.append("  -> straight lines to the goal are no start for this task: try "
                         "OCP(initial_guess=\"rollout\") (guesses rolled out through the model)")
    return lines


#: states the preflight solves and tracks before a long ``generate``
PREFLIGHT_STATES = 5


def preflight(system: System, P, *, workers: int = 2, transcription=None) -> dict:
    """Before a long run: the exact solutions at the states ``P`` (every cold start), tracked
    by TVLQR and, when that misses, by a tracker re-solving every quarter of the median tf
    from the MuJoCo state (``Planner(system, None)``). ``ok`` when either tracks at least
    ``ORACLE_MIN_RATE`` of the converged ones. Returns ok, summary, lines (the diagnosis),
    the counts and ``replan_every`` (None when TVLQR alone does)."""
    import time

    from tracking.rollout import Tracker

    t0 = time.perf_counter()
    P = np.atleast_2d(np.asarray(P, float))
    Z, conv, statuses, _, _ = exact_solutions(system, P, transcription)
    idx = np.flatnonzero(conv)
    out = {"n": len(P), "converged": int(len(idx)), "tvlqr": 0, "replanning": None,
           "replan_every": None}
    lines = []
    if len(idx):
        tracker = Tracker(system)
        res = tracker.rollout_batch(P[idx], Z[idx], workers=workers, record=True)
        out["tvlqr"] = res.n_success
        diags = diagnose(system, P[idx], Z[idx], res)
        if res.n_success < ORACLE_MIN_RATE * len(idx):
            out["replanning"], every = resolved_success(system, tracker, P[idx], Z[idx])
            out["replan_every"] = round(every, 3)
        lines = diagnosis_lines(system, diags, statuses[~conv])
        if out["replanning"] is not None and out["replanning"] < ORACLE_MIN_RATE * len(idx):
            lines.append("  -> re-solving from the MuJoCo state did not track them either: does "
                         "MuJoCo move as the planning model says? (trajmoe validate-system)")
    else:
        lines = diagnosis_lines(system, [], statuses)
    m = len(idx)
    tvlqr_ok = m > 0 and out["tvlqr"] >= ORACLE_MIN_RATE * m - 1e-9
    replan_ok = m > 0 and (out["replanning"] or 0) >= ORACLE_MIN_RATE * m - 1e-9
    out["ok"] = bool(tvlqr_ok or replan_ok)
    summary = f"preflight: {m} of {len(P)} seeded states solved; the oracle tracks {out['tvlqr']}"
    summary += f"/{m} with TVLQR"
    if out["replanning"] is not None:
        summary += (f", {out['replanning']}/{m} re-solving every {out['replan_every']:g} s"
                    + (" (track this system with a replanning row)" if replan_ok else ""))
    out["summary"] = summary
    out["lines"] = lines
    out["seconds"] = round(time.perf_counter() - t0, 3)
    return out
