"""Physics validation of a System: does MuJoCo move the way the planning model says?

Three checks (``trajmoe validate-system``):
  (a) the MJCF compiles and its sizes agree with the spec;
  (b) at seeded random (x, u) in the system's box, the CasADi xdot against MuJoCo's (from
      ``mj_forward``; the map's ``state_rate`` turns qacc into the OCP state's derivative);
  (c) open loop: one smooth control sequence, integrated by both over the system's horizon.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np

from optimal_control.registry import check_system
from optimal_control.system import System, wrap_angle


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
    """Max over n seeded (x, u) of ||xdot_mujoco - xdot_casadi||_2 / max(||xdot_casadi||_2, 1e-6)."""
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

    f = system.dynamics_function()
    x, u = ca.SX.sym("x", system.nx), ca.SX.sym("u", system.nu)
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return ca.Function("rk4", [x, u], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])


def state_difference(system: System, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a - b with angle entries wrapped."""
    d = np.asarray(a, float) - np.asarray(b, float)
    idx = list(system.angle_states)
    d[..., idx] = wrap_angle(d[..., idx])
    return d


def openloop_errors(system: System, n_sequences: int = 5, seed: int = 0) -> list[float]:
    """Final-state discrepancy (inf-norm, angles wrapped) of MuJoCo vs the planning model under
    the same smooth control sequence, one per sequence; controls held per physics step."""
    model = system.model()
    data = mujoco.MjData(model)
    h = float(model.opt.timestep)
    steps = int(round(system.validation.openloop_horizon / h))
    times = np.arange(steps) * h
    step = _rk4_step(system, h).mapaccum(steps)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 12]))
    x0s = system.parameters("validation", n=n_sequences, seed=seed)
    errors = []
    for x0 in x0s:
        U = smooth_controls(system, times, rng)
        x_cas = np.asarray(step(x0, U.T))[:, -1]
        mujoco.mj_resetData(model, data)
        qpos, qvel = system.mujoco.to_mujoco(x0, U[0])
        data.qpos[:], data.qvel[:] = qpos, qvel
        mujoco.mj_forward(model, data)
        for k in range(steps):
            x = system.mujoco.from_mujoco(data.qpos, data.qvel)
            data.ctrl[:] = system.mujoco.ctrl(x, U[k])
            mujoco.mj_step(model, data)
        x_mj = system.mujoco.from_mujoco(data.qpos.copy(), data.qvel.copy())
        if not np.all(np.isfinite(x_mj)):
            errors.append(float("inf"))
            continue
        errors.append(float(np.abs(state_difference(system, x_mj, x_cas)).max()))
    return errors


def validate_system(system: System, *, n: int = 1000, n_sequences: int = 5,
                    seed: int = 0) -> PhysicsReport:
    """Run checks (a)–(c); raises SystemDefinitionError if the MJCF does not compile or its sizes
    disagree with the spec (check (a))."""
    check_system(system)
    model = system.model()
    ol = openloop_errors(system, n_sequences=n_sequences, seed=seed)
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
    )
