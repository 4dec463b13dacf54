"""dm_control's suite reacher as a trajmoe system, from the shortest path: the MJCF as it ships
(suite/reacher.xml: two hinged links, damped joints, geared motors, a limited wrist, contacts
disabled), goals, a cost and sampling boxes. No hand-written dynamics: the planning model,
the state bounds of the wrist's limit and the MuJoCo map are derived from the compiled model.

Task: bring the finger to rest on the point at radius 0.15 m, angle pi/4. Two arm postures reach
it (elbow one way or the other, wrist +-1.79 rad), and with the elbow bent negatively the
shoulder may arrive by either way round: three terminal states, three homotopy classes (experts).
(The fourth, elbow positive after a full extra shoulder turn, was never optimal in the sampling
box: 0 of 20 probe samples.)

    trajmoe validate-system examples/reacher/reacher.py
    trajmoe generate examples/reacher/reacher.py --split train --n 400 --out runs/reacher-train
"""

import os

import numpy as np

from optimal_control.system import OCP, Goal, Sampling, System

LINK, FINGER = 0.12, 0.12  # shoulder to wrist, wrist to finger (m; suite/reacher.xml)
RADIUS, ANGLE = 0.15, np.pi / 4  # the target point, polar


def _goals():
    wrist = np.arccos((RADIUS**2 - LINK**2 - FINGER**2) / (2 * LINK * FINGER))
    goals = []
    for elbow, turns in ((+1, (0,)), (-1, (0, -1))):
        q2 = elbow * wrist
        q1 = ANGLE - np.arctan2(FINGER * np.sin(q2), LINK + FINGER * np.cos(q2))
        for k in turns:
            goals.append(Goal(f"elbow{elbow:+d},turn{k:+d}",
                              (float(q1 + 2 * np.pi * k), float(q2), 0.0, 0.0)))
    return tuple(goals)


def make_system() -> System:
    import dm_control

    return System(
        name="reacher",
        mjcf=os.path.join(os.path.dirname(dm_control.__file__), "suite", "reacher.xml"),
        state_names=("shoulder", "wrist", "shoulder_rate", "wrist_rate"),
        control_names=("shoulder_torque", "wrist_torque"),
        angle_states=(0,),
        # 4 RK4 substeps per knot interval: the damped wrist is stiff (rate ~50/s)
        ocp=OCP(tf_bounds=(0.05, 5.0), u_lower=(-1.0, -1.0), u_upper=(1.0, 1.0),
                control_weights=(0.1, 0.1), goals=_goals(), substeps=4),
        sampling=Sampling(lower=(-np.pi, -2.5, 0.0, 0.0), upper=(np.pi, 2.5, 0.0, 0.0),
                          train_n=1000, validation_n=200),
        success_tolerance=0.1,
        description="dm_control suite reacher, finger to a point at rest; 3 homotopy classes",
    )
