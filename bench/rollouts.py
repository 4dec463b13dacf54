"""Closed-loop tracked rollouts against open-loop ``mujoco.rollout``: physics steps per second.

Both sides simulate the same model from the same initial states for the same number of physics
steps on the same threads, in the same run. The closed loop is the whole of
``Tracker.rollout_batch`` (reference sampling, linearisation, Riccati pass, the control loop);
the open loop replays the controls the closed loop applied (as MuJoCo ``ctrl``, zero-order held
over each control period) through ``mujoco.rollout.rollout``. Target: ratio >= 0.5.

References come from the planning model (smooth random controls from random initial states,
integrated with RK4; ``tracking.random_reference``), all with the same tf so every rollout has
the same length.

    python bench/rollouts.py [--n 1000] [--workers 2] [--tf 5] [--systems pendulum vehicle]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "disable")
# run as a script from anywhere: the repository's packages first (an editable install made
# before a package had its __init__.py resolves it as a namespace package from other dirs)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import rollout as mj_rollout  # noqa: E402

import tracking  # noqa: E402
from optimal_control.registry import get_system  # noqa: E402


def open_loop_inputs(system, tracker, res):
    """Initial full-physics states and the physics-rate ctrl sequences the closed loop used."""
    model = tracker.model
    n = len(res)
    k = tracker.physics_per_control
    J = res.controls.shape[1]
    x = res.states[:, :J]
    u = res.controls
    ctrl = np.asarray(system.mujoco.ctrl(x.reshape(-1, system.nx), u.reshape(-1, system.nu)))
    ctrl = np.repeat(ctrl.reshape(n, J, model.nu), k, axis=1)
    data = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    x0 = np.empty((n, mujoco.mj_stateSize(model, spec)))
    qpos, qvel = system.mujoco.to_mujoco(res.states[:, 0], res.ref_controls[:, 0])
    for i in range(n):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = qpos[i]
        data.qvel[:] = qvel[i]
        mujoco.mj_getState(model, data, x0[i], spec)
    return x0, np.ascontiguousarray(ctrl)


def bench(name: str, n: int, workers: int, tf: float, repeats: int = 2) -> dict:
    system = get_system(name)
    X0, Z = tracking.random_reference(system, n, seed=0, tf=(tf, tf))
    tracker = tracking.Tracker(system)
    tracker.rollout_batch(X0[:8], Z[:8], workers=workers)        # warm up (CasADi maps)

    closed = []
    for _ in range(repeats):
        t = time.perf_counter()
        res = tracker.rollout_batch(X0, Z, workers=workers)
        closed.append(time.perf_counter() - t)
    steps = int(res.steps.sum()) * tracker.physics_per_control

    rec = tracker.rollout_batch(X0, Z, workers=workers, record=True)
    x0, ctrl = open_loop_inputs(system, tracker, rec)
    datas = [mujoco.MjData(tracker.model) for _ in range(workers)]
    opened = []
    for _ in range(repeats):
        t = time.perf_counter()
        mj_rollout.rollout(tracker.model, datas, x0, ctrl)
        opened.append(time.perf_counter() - t)
    open_steps = ctrl.shape[0] * ctrl.shape[1]

    closed_rate = steps / min(closed)
    open_rate = open_steps / min(opened)
    return {
        "system": name, "n": n, "physics_steps": steps, "open_loop_steps": open_steps,
        "closed_s": min(closed), "open_s": min(opened), "closed_steps_per_s": closed_rate,
        "open_steps_per_s": open_rate, "ratio": closed_rate / open_rate,
        "rollouts_per_s": n / min(closed), "success": res.n_success,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="rollouts per system")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tf", type=float, default=5.0, help="reference duration (s)")
    ap.add_argument("--systems", nargs="+", default=["pendulum", "vehicle"])
    args = ap.parse_args(argv)
    print(f"{'system':10} {'rollouts':>8} {'closed-loop steps/s':>20} "
          f"{'open-loop steps/s':>18} {'ratio':>6} {'rollouts/s':>10}")
    for name in args.systems:
        r = bench(name, args.n, args.workers, args.tf)
        print(f"{name:10} {r['n']:8d} {r['closed_steps_per_s']:20,.0f} "
              f"{r['open_steps_per_s']:18,.0f} {r['ratio']:6.2f} {r['rollouts_per_s']:10.1f}"
              f"   (target ratio >= 0.5)")


if __name__ == "__main__":
    main()
