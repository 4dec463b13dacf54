"""Pendulum swing-up (paper §III): theta'' = u - sin(theta), |u| <= 1, J = tf + int u^2 dt.

The planning model is derived from ``pendulum.xml`` (a unit point mass at unit length on a hinge,
gravity 1: exactly the ODE above; tests/hand_models.py keeps the hand-written one as reference).

theta = 0 hangs down; the goal is any upright (2k+1)pi. From the box theta0 in [0, 2pi] the
optimum ends at -pi, pi or 3pi: three homotopy classes, hence three experts.
"""

from __future__ import annotations

import math

import numpy as np

import models_xml
from optimal_control.system import OCP, Goal, ReportFigures, RLTask, Sampling, System, Validation

GOAL_ANGLES = (-np.pi, np.pi, 3 * np.pi)
SUCCESS_TOLERANCE = 0.5  # ||(wrap(theta_f - pi), omega_f)||_2, rad and rad/s (the default error)


def initial_guess(x0, goal: Goal, guess: str, n_knots: int):
    """Straight line in theta from x0 to the goal angle, zero torque, tf = 3 s."""
    tf = 3.0
    theta = np.linspace(x0[0], goal.target[0], n_knots)
    omega = np.full(n_knots, (goal.target[0] - x0[0]) / tf)
    omega[-1] = 0.0
    return np.stack([theta, omega], axis=1), np.zeros((n_knots - 1, 1)), tf


def make_system() -> System:
    return System(
        name="pendulum",
        mjcf=models_xml.path("pendulum"),
        state_names=("theta", "omega"),
        control_names=("torque",),
        angle_states=(0,),
        ocp=OCP(
            tf_bounds=(0.1, 15.0),
            u_lower=(-1.0,),
            u_upper=(1.0,),
            control_weights=(1.0,),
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
        validation=Validation(openloop_horizon=5.0),
        success_tolerance=SUCCESS_TOLERANCE,
        # reward weights of the same scale as the vehicle's (the authors')
        rl_task=RLTask(state_weights=(0.1, 0.1), control_weights=(0.1,)),
        figures=ReportFigures(final_state=0, final_scale=math.pi, final_label="θf / π"),
        description="hinge pendulum swing-up to any upright; 3 homotopy classes",
    )
