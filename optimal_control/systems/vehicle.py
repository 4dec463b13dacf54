"""Planar vehicle (paper §IV): x' = v sin(theta), y' = v cos(theta), theta' = u_theta v, v' = u_v.

theta is measured from +y. J = tf + int (u_theta^2 + u_v^2) dt, |u_theta| <= 1, |u_v| <= 5,
|v| <= 5, final state x = y = v = 0 with heading -2pi, 0 or 2pi. Each heading is reached driving
forward or backward: six homotopy classes, six experts. Forward or backward is the direction of
the final approach (the sign of v on the last interval), not the sign of the integral of v: a
trajectory that first runs one way and then reverses (a cusp) belongs with those arriving the
way it arrives, and the integral's sign splits such families where no solution jumps.

MuJoCo (models_xml/vehicle.xml): drive force along the body, a yaw-rate servo for curvature
steering, and a stiff implicit lateral damper for no side slip. The damper's implicit step
projects the velocity onto the new heading, which loses speed at O(h v theta'^2): at the 2 ms
step the open loop drifts by up to ~0.05 over 6 s (measured; tolerance 0.1), and halving the
step halves it; the derivative check is exact. Feedback tracking absorbs the drift.
"""

from __future__ import annotations

import numpy as np

import models_xml
from optimal_control.system import (
    OCP,
    Goal,
    ModelEdit,
    MujocoMap,
    RLTask,
    Sampling,
    System,
    Validation,
)

GOAL_HEADINGS = (-2 * np.pi, 0.0, 2 * np.pi)
DIRECTIONS = ("forward", "backward")
SUCCESS_TOLERANCE = 0.5  # ||(x, y, wrap(theta), v)_f||_2 (the default error), the paper's criterion


def dynamics(x, u):
    import casadi as ca

    theta, v = x[2], x[3]
    return ca.vertcat(v * ca.sin(theta), v * ca.cos(theta), u[0] * v, u[1])


def initial_guess(x0, goal: Goal, guess: str, n_knots: int):
    """Straight-line positions and heading toward the goal, a trapezoid-free constant speed of
    the sign of ``guess`` (forward: v > 0), tf from the distance at 2.5 m/s."""
    x0 = np.asarray(x0, dtype=float)
    dist = float(np.hypot(x0[0], x0[1]))
    tf = max(2.0, dist / 2.5 + abs(goal.target[2] - x0[2]) / 2.0)
    s = np.linspace(0.0, 1.0, n_knots)
    X = np.empty((n_knots, 4))
    X[:, 0] = x0[0] * (1 - s)
    X[:, 1] = x0[1] * (1 - s)
    X[:, 2] = x0[2] + (goal.target[2] - x0[2]) * s
    sign = 1.0 if guess == "forward" else -1.0
    X[:, 3] = sign * min(4.0, 1.5 * dist / tf + 0.5) * np.sin(np.pi * s)
    X[0, 3] = x0[3]
    U = np.zeros((n_knots - 1, 2))
    return X, U, tf


def _to_mujoco(x, u):
    x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
    theta, v = x[..., 2], x[..., 3]
    qpos = x[..., :3]
    qvel = np.stack([v * np.sin(theta), v * np.cos(theta), u[..., 0] * v], axis=-1)
    return qpos, qvel


def _from_mujoco(qpos, qvel):
    qpos, qvel = np.asarray(qpos), np.asarray(qvel)
    theta = qpos[..., 2]
    v = qvel[..., 0] * np.sin(theta) + qvel[..., 1] * np.cos(theta)
    return np.concatenate([qpos[..., :3], v[..., None]], axis=-1)


def _ctrl(x, u):
    x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
    return np.stack([u[..., 1], u[..., 0] * x[..., 3], np.zeros_like(u[..., 0])], axis=-1)


def _state_rate(qpos, qvel, qacc):
    theta, w = qpos[..., 2], qvel[..., 2]
    s, c = np.sin(theta), np.cos(theta)
    vdot = qacc[..., 0] * s + qacc[..., 1] * c + w * (qvel[..., 0] * c - qvel[..., 1] * s)
    return np.stack([qvel[..., 0], qvel[..., 1], w, vdot], axis=-1)


def expert_labels(system: System, Z):
    """2 * goal + direction: goal = final heading (-2pi, 0, 2pi); direction = 1 when v < 0 at
    the last knot before the goal (arriving backward). |v| there is >= 0.047 on all 120,009
    training solutions, so the sign is never a rounding question."""
    X, _, _ = system.unpack(Z)
    heading = np.argmin(np.abs(X[:, -1, 2][:, None] - np.asarray(GOAL_HEADINGS)[None]), axis=1)
    backward = (X[:, -2, 3] < 0).astype(np.int64)
    return 2 * heading + backward


def has_cusp(system: System, Z) -> np.ndarray:
    """Whether v changes sign along each trajectory (|v| <= 1e-3 counts as no sign)."""
    X, _, _ = system.unpack(np.nan_to_num(np.atleast_2d(Z)))
    v = X[:, :, 3]
    signs = np.where(np.abs(v) > 1e-3, np.sign(v), 0.0)
    cusp = np.zeros(len(v), dtype=bool)
    for i, row in enumerate(signs):
        nz = row[row != 0]
        cusp[i] = bool(len(nz) > 1 and np.any(nz[1:] != nz[:-1]))
    return cusp


def expert_cusp_labels(system: System, Z) -> np.ndarray:
    """The labeling "expert+cusp": each expert class split by whether v changes sign along the
    trajectory (a second discontinuity inside the vehicle's classes)."""
    return 2 * expert_labels(system, Z) + has_cusp(system, Z)


def scale_tyre_damping(root, scale: float) -> None:
    """The lateral damper at the axle (the tyres' grip) times ``scale``."""
    tyres = root.find("actuator", "tyres")
    bias = np.array(tyres.biasprm, dtype=float)
    bias[2] *= scale
    tyres.biasprm = bias


def make_system() -> System:
    return System(
        name="vehicle",
        mjcf=models_xml.path("vehicle"),
        state_names=("x", "y", "theta", "v"),
        control_names=("u_theta", "u_v"),
        angle_states=(2,),
        dynamics=dynamics,
        ocp=OCP(
            tf_bounds=(0.1, 40.0),
            u_lower=(-1.0, -5.0),
            u_upper=(1.0, 5.0),
            x_lower=(-np.inf, -np.inf, -np.inf, -5.0),
            x_upper=(np.inf, np.inf, np.inf, 5.0),
            control_weights=(1.0, 1.0),
            goals=tuple(
                Goal(f"theta_f={h / np.pi:+.0f}pi", (0.0, 0.0, float(h), 0.0))
                for h in GOAL_HEADINGS
            ),
            guesses=DIRECTIONS,
            initial_guess=initial_guess,
        ),
        sampling=Sampling(
            lower=(-10.0, -10.0, -np.pi, -3.1),
            upper=(10.0, 10.0, np.pi, 3.1),
            train_n=120_009,
            validation_n=10_000,
        ),
        mujoco=MujocoMap(_to_mujoco, _from_mujoco, _ctrl, _state_rate),
        validation=Validation(derivative_rtol=1e-2, openloop_horizon=6.0, openloop_tol=0.1),
        success_tolerance=SUCCESS_TOLERANCE,
        expert_labels=expert_labels,
        n_experts=6,
        labelings={"expert+cusp": expert_cusp_labels},
        rl_task=RLTask(
            state_weights=(0.1, 0.1, 0.05, 0.1),  # the authors'
            control_weights=(0.1, 0.1),
            regions={  # paper §IV
                "small": ((5.0, 5.0, 0.0, 0.0), (10.0, 10.0, 0.0, 0.0)),
                "medium": ((0.0, 5.0, 0.0, 0.0), (10.0, 10.0, 0.0, 0.0)),
                "medhard": ((-10.0, 5.0, 0.0, 0.0), (10.0, 10.0, 0.0, 0.0)),
            },
        ),
        description="planar car to the origin, forward or backward; 6 homotopy classes",
        # the damper that enforces no side slip matters at orders of magnitude, not by 25 %
        model_edits={"tyre_damping_scale": ModelEdit(
            scale_tyre_damping, "the tyres' lateral damping (side slip when low)",
            in_range=(0.1, 1.0), extreme=(0.01, 1.0))},
    )
