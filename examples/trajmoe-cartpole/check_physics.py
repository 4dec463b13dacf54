"""Physics checks of a trajmoe system, the ones ``trajmoe validate-system`` runs.

    python examples/trajmoe-cartpole/check_physics.py [NAME] [--n 2000] [--seed 0]

1. Derivative: at n seeded random (x, u) in the sampling box x the control box, set MuJoCo's
   state through the system's map, ``mj_forward``, and compare ``state_rate(qpos, qvel, qacc)``
   with the CasADi planning model f(x, u). Prints the max relative error
   ||a - b||_inf / max(||b||_inf, 1) and the max absolute one.
2. Open loop: from seeded starts in the sampling box, one smooth control sequence held over each
   MuJoCo step for ``validation.openloop_horizon`` seconds, integrated by RK4 of the CasADi
   model at the MuJoCo timestep and by ``mj_step``; the final-state discrepancy (inf-norm,
   angles wrapped).

Exits 0 when both are within the system's declared ``Validation`` tolerances, else 1.
"""

from __future__ import annotations

import argparse
import sys

import casadi as ca
import mujoco
import numpy as np

from optimal_control.registry import get_system
from optimal_control.system import System, wrap_angle


def derivative_check(system: System, n: int = 2000, seed: int = 0) -> dict:
    """Max relative / absolute error of the CasADi xdot against MuJoCo's at n random (x, u)."""
    model = system.model()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(system.sampling.lower), np.asarray(system.sampling.upper)
    ulo, uhi = np.asarray(system.ocp.u_lower), np.asarray(system.ocp.u_upper)
    X = lo + rng.random((n, system.nx)) * (hi - lo)
    U = ulo + rng.random((n, system.nu)) * (uhi - ulo)
    ref = system.xdot(X, U)
    rel = absolute = 0.0
    for x, u, want in zip(X, U, ref, strict=True):
        qpos, qvel = system.mujoco.to_mujoco(x, u)
        data.qpos[:], data.qvel[:] = qpos, qvel
        data.ctrl[:] = system.mujoco.ctrl(x, u)
        mujoco.mj_forward(model, data)
        got = system.mujoco.state_rate(data.qpos.copy(), data.qvel.copy(), data.qacc.copy())
        diff = float(np.max(np.abs(got - want)))
        absolute = max(absolute, diff)
        rel = max(rel, diff / max(float(np.max(np.abs(want))), 1.0))
    return {"n": n, "max_rel_error": rel, "max_abs_error": absolute}


def smooth_controls(system: System, steps: int, dt: float, phase: float) -> np.ndarray:
    """A smooth sequence (steps, nu) inside the control box: two incommensurate sines."""
    t = np.arange(steps) * dt
    ulo, uhi = np.asarray(system.ocp.u_lower), np.asarray(system.ocp.u_upper)
    mid, half = (ulo + uhi) / 2, (uhi - ulo) / 2
    j = np.arange(system.nu)
    wave = 0.5 * np.sin(2.1 * t[:, None] + phase + j) + 0.3 * np.sin(5.3 * t[:, None] + 2 * j)
    return mid + half * wave


def openloop_check(system: System, starts: int = 5, seed: int = 0) -> dict:
    """Final-state discrepancy of CasADi RK4 vs mj_step over the system's open-loop horizon."""
    model = system.model()
    data = mujoco.MjData(model)
    h = float(model.opt.timestep)
    steps = int(round(system.validation.openloop_horizon / h))
    f = system.dynamics_function()
    x, u = ca.SX.sym("x", system.nx), ca.SX.sym("u", system.nu)
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    step = ca.Function("rk4", [x, u], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    roll = step.mapaccum(steps)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(system.sampling.lower), np.asarray(system.sampling.upper)
    worst, angles = 0.0, list(system.angle_states)
    for i in range(starts):
        x0 = lo + rng.random(system.nx) * (hi - lo)
        U = smooth_controls(system, steps, h, phase=float(i))
        x_ref = np.asarray(roll(x0, U.T))[:, -1]
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:] = system.mujoco.to_mujoco(x0, U[0])
        for k in range(steps):
            data.ctrl[:] = system.mujoco.ctrl(system.mujoco.from_mujoco(data.qpos, data.qvel), U[k])
            mujoco.mj_step(model, data)
        x_mj = np.asarray(system.mujoco.from_mujoco(data.qpos.copy(), data.qvel.copy()))
        d = x_mj - x_ref
        d[angles] = wrap_angle(d[angles])
        worst = max(worst, float(np.max(np.abs(d))))
    return {"starts": starts, "horizon": steps * h, "timestep": h, "final_state_error": worst}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("system", nargs="?", default="cartpole")
    p.add_argument("--n", type=int, default=2000, help="random (x, u) for the derivative check")
    p.add_argument("--starts", type=int, default=5, help="open-loop starts")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    system = get_system(a.system)
    v = system.validation
    der = derivative_check(system, a.n, a.seed)
    ol = openloop_check(system, a.starts, a.seed)
    ok_d = der["max_rel_error"] <= v.derivative_rtol
    ok_o = ol["final_state_error"] <= v.openloop_tol
    print(
        f"{system.name}: derivative max rel error {der['max_rel_error']:.2e} "
        f"(abs {der['max_abs_error']:.2e}, n={der['n']}) tol {v.derivative_rtol:.0e} "
        f"{'ok' if ok_d else 'FAIL'}"
    )
    print(
        f"{system.name}: open loop {ol['horizon']:.1f} s at {ol['timestep'] * 1e3:g} ms, "
        f"{ol['starts']} starts: final-state error {ol['final_state_error']:.2e} "
        f"tol {v.openloop_tol:.0e} {'ok' if ok_o else 'FAIL'}"
    )
    return 0 if ok_d and ok_o else 1


if __name__ == "__main__":
    sys.exit(main())
