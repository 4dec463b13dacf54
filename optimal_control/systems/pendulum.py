"""Pendulum swing-up (paper §III): theta'' = u - sin(theta), |u| <= 1, J = tf + int u^2 dt.

theta = 0 hangs down; the goal is any upright (2k+1)pi. From the box theta0 in [0, 2pi] the
optimum ends at -pi, pi or 3pi: three homotopy classes, hence three experts.
"""

from __future__ import annotations

import numpy as np

import models_xml
from optimal_control.system import (
    OCP,
    Goal,
    Sampling,
    System,
    Validation,
    joint_state_map,
    wrap_angle,
)

GOAL_ANGLES = (-np.pi, np.pi, 3 * np.pi)
SUCCESS_TOLERANCE = 0.5  # ||(wrap(theta_f - pi), omega_f)||_2, rad and rad/s


def dynamics(x, u):
    import casadi as ca

    return ca.vertcat(x[1], u[0] - ca.sin(x[0]))


def initial_guess(x0, goal: Goal, guess: str, n_knots: int):
    """Straight line in theta from x0 to the goal angle, zero torque, tf = 3 s."""
    tf = 3.0
    theta = np.linspace(x0[0], goal.target[0], n_knots)
    omega = np.full(n_knots, (goal.target[0] - x0[0]) / tf)
    omega[-1] = 0.0
    return np.stack([theta, omega], axis=1), np.zeros((n_knots - 1, 1)), tf


def success_error(final_states):
    x = np.atleast_2d(final_states)
    return np.hypot(wrap_angle(x[:, 0] - np.pi), x[:, 1])


def expert_labels(system: System, Z):
    """The goal (final angle) each trajectory reaches: 0 for -pi, 1 for pi, 2 for 3pi."""
    X, _, _ = system.unpack(Z)
    theta_f = X[:, -1, 0]
    return np.argmin(np.abs(theta_f[:, None] - np.asarray(GOAL_ANGLES)[None, :]), axis=1)


def make_system() -> System:
    return System(
        name="pendulum",
        mjcf=models_xml.path("pendulum"),
        state_names=("theta", "omega"),
        control_names=("torque",),
        angle_states=(0,),
        dynamics=dynamics,
        ocp=OCP(
            n_knots=25,
            substeps=2,
            tf_bounds=(0.1, 15.0),
            u_lower=(-1.0,),
            u_upper=(1.0,),
            x_lower=(-np.inf, -np.inf),
            x_upper=(np.inf, np.inf),
            control_weights=(1.0,),
            time_weight=1.0,
            goals=tuple(Goal(f"theta_f={a / np.pi:+.0f}pi", (float(a), 0.0)) for a in GOAL_ANGLES),
            initial_guess=initial_guess,
        ),
        sampling=Sampling(
            lower=(0.0, -2.0),
            upper=(2 * np.pi, 2.0),
            grid_steps=(np.pi / 30, 0.2),
            train_n=1281,
            validation_n=1000,
        ),
        mujoco=joint_state_map(nq=1),
        validation=Validation(derivative_rtol=1e-6, openloop_horizon=5.0, openloop_tol=1e-6),
        success_error=success_error,
        success_tolerance=SUCCESS_TOLERANCE,
        expert_labels=expert_labels,
        n_experts=3,
        description="hinge pendulum swing-up to any upright; 3 homotopy classes",
    )
