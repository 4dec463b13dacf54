"""Quadrotor among obstacles: fly from a box behind three vertical cylinders to a hover.

MuJoCo (models_xml/quadrotor.xml): a 0.5 kg body on a free joint, four rotor thrusts at sites
(0 .. 3.5 N each, a drag moment of +-0.016 m x thrust about the rotor axis), three cylinders of
radius 0.3 m. The planning model is written here (12 states, not MuJoCo's 13: a free joint's
qpos holds a unit quaternion):

    state   (x, y, height, vx, vy, vz, roll, pitch, yaw, wx, wy, wz)  position and velocity in
            the world frame, Z-Y-X Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll)), body angular
            rates
    control (T1, T2, T3, T4)  rotor thrusts, N

Euler angles rather than a quaternion: 12 independent states, so the learned trajectories need
no unit-norm projection and the OCP no norm constraint; their singularity at pitch = +-pi/2
lies outside the OCP's attitude bounds (|roll|, |pitch| <= 0.8 rad).

OCP: J = tf + 0.1 int sum T_i^2 dt, free tf, hover at (0, 0, 1.5) (zero velocity, level, no
rotation, any yaw), 1.0 <= height <= 2.6 (the cylinders are 3 m tall: the way is around them), and
every knot and RK4 substep keeps its centre 0.62 m from each cylinder's axis (radius 0.3 + the
vehicle's 0.22 m reach + a 0.1 m safety margin). The obstacles are read from the MJCF.

Homotopy classes: the side of each cylinder the path passes (its winding). One cold start per
side combination (2^3 guesses through waypoints beside the cylinders), then neighbour sweeps.
Success in MuJoCo: the tracked rollout ends within 0.2 of the hover state (Euclidean over
position m, velocity m/s, roll and pitch rad, rates rad/s) and its geoms never touch a cylinder.
"""

from __future__ import annotations

import itertools
from functools import lru_cache

import numpy as np

import models_xml
from optimal_control.system import (
    OCP,
    Goal,
    ModelEdit,
    MujocoMap,
    ReportFigures,
    RLTask,
    Sampling,
    System,
    Validation,
)

MASS = 0.5
INERTIA = (2.5e-3, 2.5e-3, 4.5e-3)
ARM = 0.17
DRAG = 0.016  # yaw moment per newton of thrust, m
GRAVITY = 9.81
THRUST_MAX = 3.5
HOVER_THRUST = MASS * GRAVITY / 4
GOAL = (0.0, 0.0, 1.5)
REACH = 0.22  # the vehicle's horizontal reach from its centre: arm + rotor radius
MARGIN = 0.1  # safety margin of the OCP's obstacle constraints
Z_BOUNDS = (1.0, 2.6)
TILT_MAX = 0.8
SUCCESS_TOLERANCE = 0.2
CRUISE_SPEED = 2.0  # m/s, the cold starts' time scale


@lru_cache(maxsize=1)
def obstacles() -> tuple[tuple[str, float, float, float], ...]:
    """(name, x, y, radius) of every ``obstacle_*`` cylinder in the MJCF, in file order."""
    import mujoco

    model = mujoco.MjModel.from_xml_path(models_xml.path("quadrotor"))
    out = []
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name.startswith("obstacle_"):
            x, y, _ = model.geom_pos[g]
            out.append((name, float(x), float(y), float(model.geom_size[g, 0])))
    return tuple(out)


def clearance(radius: float) -> float:
    """Distance the vehicle's centre keeps from a cylinder's axis in the OCP."""
    return radius + REACH + MARGIN


# -- planning model -------------------------------------------------------------------------
def dynamics(x, u):
    import casadi as ca

    v = x[3:6]
    roll, pitch, yaw = x[6], x[7], x[8]
    w = x[9:12]
    cr, sr, cp, sp, cy, sy = (ca.cos(roll), ca.sin(roll), ca.cos(pitch), ca.sin(pitch),
                              ca.cos(yaw), ca.sin(yaw))
    thrust = (u[0] + u[1] + u[2] + u[3]) / MASS
    acc = ca.vertcat((cy * sp * cr + sy * sr) * thrust,
                     (sy * sp * cr - cy * sr) * thrust,
                     cp * cr * thrust - GRAVITY)
    euler_rate = ca.vertcat(w[0] + (sr * w[1] + cr * w[2]) * sp / cp,
                            cr * w[1] - sr * w[2],
                            (sr * w[1] + cr * w[2]) / cp)
    J = INERTIA
    tau = (ARM * (u[1] - u[3]), ARM * (u[2] - u[0]), DRAG * (u[0] - u[1] + u[2] - u[3]))
    w_dot = ca.vertcat((tau[0] - (J[2] - J[1]) * w[1] * w[2]) / J[0],
                       (tau[1] - (J[0] - J[2]) * w[2] * w[0]) / J[1],
                       (tau[2] - (J[1] - J[0]) * w[0] * w[1]) / J[2])
    return ca.vertcat(v, acc, euler_rate, w_dot)


def path_constraints(x):
    """Squared horizontal distance to each cylinder's axis minus the clearance squared (>= 0)."""
    import casadi as ca

    return ca.vertcat(*[(x[0] - cx) ** 2 + (x[1] - cy) ** 2 - clearance(r) ** 2
                        for _, cx, cy, r in obstacles()])


# -- MuJoCo map -----------------------------------------------------------------------------
def euler_to_quat(rpy):
    """Z-Y-X Euler angles (..., 3) -> MuJoCo quaternions (w, x, y, z) (..., 4)."""
    h = 0.5 * np.asarray(rpy, dtype=float)
    cr, sr = np.cos(h[..., 0]), np.sin(h[..., 0])
    cp, sp = np.cos(h[..., 1]), np.sin(h[..., 1])
    cy, sy = np.cos(h[..., 2]), np.sin(h[..., 2])
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)


def quat_to_euler(quat):
    """MuJoCo quaternions (..., 4) -> Z-Y-X Euler angles (roll, pitch, yaw) (..., 3)."""
    q = np.asarray(quat, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def _euler_rates(rpy, w):
    roll, pitch = rpy[..., 0], rpy[..., 1]
    sr, cr, tp, cp = np.sin(roll), np.cos(roll), np.tan(pitch), np.cos(pitch)
    a = sr * w[..., 1] + cr * w[..., 2]
    return np.stack([w[..., 0] + a * tp, cr * w[..., 1] - sr * w[..., 2], a / cp], axis=-1)


def _to_mujoco(x, u):
    x = np.asarray(x, dtype=float)
    qpos = np.concatenate([x[..., 0:3], euler_to_quat(x[..., 6:9])], axis=-1)
    qvel = np.concatenate([x[..., 3:6], x[..., 9:12]], axis=-1)  # free joint: world v, body w
    return qpos, qvel


def _from_mujoco(qpos, qvel):
    qpos, qvel = np.asarray(qpos, dtype=float), np.asarray(qvel, dtype=float)
    return np.concatenate([qpos[..., 0:3], qvel[..., 0:3], quat_to_euler(qpos[..., 3:7]),
                           qvel[..., 3:6]], axis=-1)


def _ctrl(x, u):
    return np.asarray(u, dtype=float)


def _state_rate(qpos, qvel, qacc):
    qpos, qvel, qacc = (np.asarray(a, dtype=float) for a in (qpos, qvel, qacc))
    rpy = quat_to_euler(qpos[..., 3:7])
    return np.concatenate([qvel[..., 0:3], qacc[..., 0:3], _euler_rates(rpy, qvel[..., 3:6]),
                           qacc[..., 3:6]], axis=-1)


# -- cold starts and labels -----------------------------------------------------------------
# a side per cylinder (left, right, back); passing left of the left one and right of the right
# one at once needs a loop: never optimal, not tried
GUESSES = tuple("".join(s) for s in itertools.product("LR", repeat=3) if s[:2] != ("L", "R"))


def initial_guess(x0, goal: Goal, guess: str, n_knots: int):
    """A path through one waypoint per row of cylinders (equal y), on the sides ``guess`` names
    per cylinder (L: -x, R: +x, in the MJCF's order), at the cruise speed, level, hover thrust.
    In a row the path passes right of the ``R`` cylinders and left of the ``L`` ones: through
    the gap between them, or beyond the outermost."""
    x0 = np.asarray(x0, dtype=float)
    target = np.array([0.0 if t is None else float(t) for t in goal.target])
    rows: dict[float, list] = {}
    for side, (_, cx, cy, r) in zip(guess, obstacles(), strict=True):
        rows.setdefault(cy, []).append((cx, r, side))
    points = [x0[:3]]
    for cy in sorted(rows):
        right_of = [cx + clearance(r) for cx, r, side in rows[cy] if side == "R"]
        left_of = [cx - clearance(r) for cx, r, side in rows[cy] if side == "L"]
        if right_of and left_of:
            x = 0.5 * (max(right_of) + min(left_of))
        else:
            x = max(right_of) + 0.15 if right_of else min(left_of) - 0.15
        frac = (cy - x0[1]) / (target[1] - x0[1]) if target[1] != x0[1] else 0.5
        points.append(np.array([x, cy, x0[2] + frac * (target[2] - x0[2])]))
    points.append(target[:3])
    points = np.array(points)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(s[-1])
    tf = max(1.0, length / CRUISE_SPEED)
    t = np.linspace(0.0, 1.0, n_knots)
    # a smooth speed profile: arc length 3t^2 - 2t^3 of the way, zero speed at the ends
    arc = length * (3 * t**2 - 2 * t**3)
    pos = np.stack([np.interp(arc, s, points[:, i]) for i in range(3)], axis=1)
    X = np.zeros((n_knots, 12))
    X[:, 0:3] = pos
    X[:, 3:6] = np.gradient(pos, tf * t, axis=0)
    X[:, 8] = x0[8]  # the goal leaves the yaw free: hold it
    X[0] = x0
    X[-1, 3:] = 0.0
    X[-1, 8] = x0[8]
    U = np.full((n_knots - 1, 4), HOVER_THRUST)
    return X, U, tf


def sides(system: System, Z) -> np.ndarray:
    """(n, n_obstacles) 1 where a trajectory passes a cylinder on its +x side: the sign of its
    winding about the cylinder's axis (the start lies behind every cylinder, the goal beyond)."""
    X, _, _ = system.unpack(np.atleast_2d(Z))
    out = np.zeros((len(X), len(obstacles())), dtype=np.int64)
    for j, (_, cx, cy, _) in enumerate(obstacles()):
        angle = np.unwrap(np.arctan2(X[:, :, 1] - cy, X[:, :, 0] - cx), axis=1)
        out[:, j] = (angle[:, -1] - angle[:, 0]) > 0  # counterclockwise from behind: +x side
    return out


def expert_labels(system: System, Z) -> np.ndarray:
    """The side of each cylinder, as bits (cylinder k: bit k, 1 on the +x side)."""
    s = sides(system, Z)
    return s @ (1 << np.arange(s.shape[1]))


def class_name(label: int) -> str:
    """A label as the sides it passes, e.g. 5 -> 'RLR' (left, right, back cylinder)."""
    return "".join("R" if (int(label) >> k) & 1 else "L" for k in range(len(obstacles())))


def scale_thrust(root, scale: float) -> None:
    """Every rotor's thrust per newton of command times ``scale`` (its drag torque stays)."""
    for rotor in root.find_all("actuator"):
        gear = np.array(rotor.gear, dtype=float)
        gear[:3] *= scale
        rotor.gear = gear


def make_system() -> System:
    inf = np.inf
    tilt = TILT_MAX
    return System(
        name="quadrotor",
        mjcf=models_xml.path("quadrotor"),
        state_names=("x", "y", "height", "vx", "vy", "vz", "roll", "pitch", "yaw", "wx", "wy",
                     "wz"),
        control_names=("T1", "T2", "T3", "T4"),
        angle_states=(6, 7, 8),
        dynamics=dynamics,
        ocp=OCP(
            tf_bounds=(0.5, 10.0),
            u_lower=(0.0,) * 4,
            u_upper=(THRUST_MAX,) * 4,
            x_lower=(-inf, -inf, Z_BOUNDS[0], -5.0, -5.0, -5.0, -tilt, -tilt, -inf, -8.0, -8.0,
                     -8.0),
            x_upper=(inf, inf, Z_BOUNDS[1], 5.0, 5.0, 5.0, tilt, tilt, inf, 8.0, 8.0, 8.0),
            control_weights=(0.1,) * 4,
            goals=(Goal("hover", (*GOAL, 0.0, 0.0, 0.0, 0.0, 0.0, None, 0.0, 0.0, 0.0)),),
            guesses=GUESSES,
            initial_guess=initial_guess,
            path_constraints=path_constraints,
        ),
        # behind the cylinders, level and not rotating, with a small velocity
        sampling=Sampling(
            lower=(-4.0, -6.5, 1.2, -0.5, -0.5, -0.3, 0, 0, 0, 0, 0, 0),
            upper=(4.0, -5.0, 2.2, 0.5, 0.5, 0.3, 0, 0, 0, 0, 0, 0),
            train_n=20_000,
            validation_n=2_000,
            # six cold starts each on 1,000 samples, the rest filled warm in waves outward from
            # them (from the nearest solved neighbour of each class), then swept (the audit
            # checks it)
            cold_samples=1_000,
            per_class=1,
            fill="waves",
            max_sweeps=30,
            # through the gap (RLL, RLR) the nearly free yaw leaves many local minima that
            # neighbours' solutions miss: those samples get both gap guesses cold; around the
            # outside (LLL, RRR) one minimum per sample: no same-class re-solves
            recheck=(1, 5),
            smooth=(0, 7),
        ),
        mujoco=MujocoMap(_to_mujoco, _from_mujoco, _ctrl, _state_rate),
        validation=Validation(openloop_horizon=2.0),
        success_tolerance=SUCCESS_TOLERANCE,
        expert_labels=expert_labels,
        n_experts=2 ** 3,
        obstacle_geoms=tuple(name for name, *_ in obstacles()),
        rl_task=RLTask(
            state_weights=(0.1,) * 3 + (0.05,) * 3 + (0.05,) * 3 + (0.01,) * 3,
            control_weights=(0.01,) * 4,
            # past the cylinders, 1-2 m before the goal
            regions={"near": ((-0.5, -0.8, 1.2, 0, 0, 0, 0, 0, 0, 0, 0, 0),
                              (0.5, 0.4, 1.8, 0, 0, 0, 0, 0, 0, 0, 0, 0))},
            goal_radius=0.2,
        ),
        figures=ReportFigures(plane=(0, 1), paths=(0, 1), class_name=class_name),
        description="quadrotor around three cylinders to a hover; up to 8 homotopy classes",
        model_edits={"thrust_scale": ModelEdit(
            scale_thrust, "every rotor's thrust per unit of command (the drag torque stays)")},
    )
