"""Acrobot swing-up: an underactuated trajmoe plugin whose straight-line guesses fail.

State (shoulder, elbow, shoulder_dot, elbow_dot) = MuJoCo's (qpos, qvel); the control is the
elbow motor's ctrl in [-1, 1] (6 N m at 1); the shoulder is passive. shoulder = elbow = 0 hangs
straight down; upright is shoulder = +-pi, elbow = 0.

Planning model: derived from ``acrobot.xml`` (``System`` default ``dynamics="mjcf"``), used as
written: two uniform 1 kg, 1 m links, joint damping 0.05, no contacts.

OCP: min tf + R int u^2 dt, tf in [1, 8] s, terminal state upright at rest with shoulder = -pi
or +pi (rising through negative or positive angles: two goals, two experts). The plans keep
``CONTROL_MARGIN`` of the motor's range for the feedback (``OCP.control_margin``: |u| <= 0.8).
The optima pump: the elbow swings the arm back and forth before it rises, so a straight line
from x0 to the goal is no start (IPOPT reports it infeasible); the cold starts are the
framework's rollout guesses (``initial_guess="rollout"``: a seeded search over smooth control
sequences through the planning model), ``ROLLOUT_GUESSES`` of them per goal.

Measured (2-core AMD EPYC): at 12 seeded validation states straight-line guesses converged at
4 (17 % of the starts), the rollout guesses at all 12 (64 %), and cheaper where both did. On
200 validation states the exact plans tracked by TVLQR succeeded 126 times with no margin and
185 with the margin of 0.2; re-solving every 0.5 s from the MuJoCo state (the oracle's
replanning row) 199 and 200. The margin alone does not make the swing-up trackable; re-solving
does, and the margin helps both. The motor is 6 N m rather than dm_control's 2 N m
(``suite/acrobot.xml``, gear 2): there the best rollouts ended 2.4 or more (the norm of the
state's gap) from upright and no start converged within tf <= 15 s at |u| <= 0.8 (6 states).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from optimal_control.system import OCP, Goal, Sampling, System

EFFORT_WEIGHT = 0.1  # R in J = tf + R int u^2 dt, u in ctrl units
CONTROL_MARGIN = 0.2  # plans within |u| <= 0.8: TVLQR and the re-solves keep 0.2 of authority
ROLLOUT_GUESSES = ("rollout-0", "rollout-1", "rollout-2", "rollout-3")
GOAL_ANGLES = (-np.pi, np.pi)
# ||(wrap(shoulder - pi), wrap(elbow), shoulder_dot, elbow_dot)_f||_2: within 0.1 rad of
# upright and nearly at rest, a state the settle controller holds.
SUCCESS_TOLERANCE = 0.1


def mjcf_path() -> str:
    """Filesystem path of ``acrobot.xml``, beside this module (installed as package data)."""
    return str(Path(__file__).with_name("acrobot.xml"))


def make_system() -> System:
    """The entry point (``trajmoe.systems``: ``acrobot = "trajmoe_acrobot:make_system"``)."""
    return System(
        name="acrobot",
        mjcf=mjcf_path(),
        state_names=("shoulder", "elbow", "shoulder_dot", "elbow_dot"),
        control_names=("elbow",),
        angle_states=(0, 1),
        ocp=OCP(
            tf_bounds=(1.0, 8.0),
            u_lower=(-1.0,),
            u_upper=(1.0,),
            control_weights=(EFFORT_WEIGHT,),
            control_margin=CONTROL_MARGIN,
            goals=tuple(Goal(f"shoulder_f={a / np.pi:+.0f}pi", (float(a), 0.0, 0.0, 0.0))
                        for a in GOAL_ANGLES),
            n_knots=40,
            initial_guess="rollout",
            guesses=ROLLOUT_GUESSES,
        ),
        sampling=Sampling(
            lower=(-0.5, -0.5, -0.5, -0.5),
            upper=(0.5, 0.5, 0.5, 0.5),
            train_n=600,
            validation_n=200,
            # every cold start on 150 states of a set: the optima are rugged (how and when
            # to pump), and of 200 validation states solved from a cold subset of 40 or 60
            # (the rest warm from them, swept from every neighbour), 63 ended >= 0.1 %
            # costlier (up to 17 %) than from a subset of 150; sweeps did not find the better
            # minima
            cold_samples=150,
        ),
        success_tolerance=SUCCESS_TOLERANCE,
        description="acrobot swing-up, elbow actuated (underactuated example plugin); 2 goals",
    )
