"""Cart-pole swing-up: the example trajmoe plugin, and the template for a new MJCF system.

State (x, theta, xdot, thetadot), control the horizontal force F on the cart. theta = 0 hangs
straight down, positive theta swings the pole toward +x, upright is theta = +-pi.

Planning model: derived from ``cartpole.xml`` (``System`` default ``dynamics="mjcf"``): a cart
of mass 1 kg on a frictionless slide, a uniform 0.3 kg rod of length 1 m on an undamped hinge, no
contacts. The former hand-written Lagrangian model (tests/hand_models.py) equals it to round-off.

OCP: min tf + R int F^2 dt, |F| <= 20 N, |x| <= 2 m (the track), tf in [0.5, 10] s, terminal
state x = xdot = thetadot = 0 and theta = -pi or +pi: two homotopy classes, swinging up through
negative or positive angles (two experts; by the symmetry (x, theta, F) -> (-x, -theta, -F) of the
symmetric sampling box each class holds about half the samples). Initial states are sampled
around the hanging position; from there an upright at +-3pi needs a full extra revolution and
was never cheaper in the prototype (60 samples, half of them at the box corners leaning and
turning toward one side: always >= 0.3 costlier), so the two goals cover the optima.

Two cold-start guesses per goal ("direct": a smooth swing straight to the goal, tf = 2 s;
"pump": the same with a 1 rad counter-swing first, tf = 3 s). A prototype (CasADi multiple
shooting with these settings, IPOPT defaults) on 200 validation samples: "direct" converged in
79% of solves, "pump" in 95%, every sample had a converged start; the best solutions had
tf = 1.6 +- 0.2 s (1.3 to 2.1), |x| <= 1.2 m, |F| <= 19 N, class shares 0.55 / 0.45, and
replaying their controls through the exact ODE ends within 2.3e-3 of the goal. ``trajmoe
generate cartpole --split validation --n 200`` agrees (200/200 converged, tf 1.58 +- 0.23 s), and
TVLQR tracking of those solutions in MuJoCo (``tracking.rollout.Tracker``) succeeds 200/200 with
final error <= 2.6e-3 at tf (<= 3.9e-4 after the 2 s settle).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from optimal_control.system import OCP, Goal, Sampling, System

FORCE_MAX = 20.0  # N; = the actuator's ctrlrange
TRACK = 2.0  # m; |x| <= TRACK in the OCP (the MuJoCo slide is unlimited, see cartpole.xml)
EFFORT_WEIGHT = 0.01  # R in J = tf + R int F^2 dt (1 s of time ~ 10 N held for 1 s)

GOAL_ANGLES = (-np.pi, np.pi)
# ||(x, wrap(theta - pi), xdot, thetadot)_f||_2 in m, rad, m/s, rad/s: within 0.1 rad (6 deg)
# of upright, 10 cm of the centre, nearly at rest, a state any balancing controller catches.
# The OCP's own discretisation (RK4, 2 substeps) leaves <= 2.3e-3 against the exact ODE and
# oracle TVLQR tracking in MuJoCo ends <= 2.6e-3 from the goal: a 40x margin, while a pole
# that is still swinging or falling is rejected.
SUCCESS_TOLERANCE = 0.1


def mjcf_path() -> str:
    """Filesystem path of ``cartpole.xml``, beside this module (installed as package data).

    Relative to ``__file__`` so that the module also works loaded as a single file
    (``trajmoe validate-system path/to/cartpole.py:make_system``).
    """
    return str(Path(__file__).with_name("cartpole.xml"))


def initial_guess(x0, goal: Goal, guess: str, n_knots: int):
    """A smooth (cosine-eased) path from x0 to the goal with consistent velocities, zero force.

    ``direct`` swings straight to the goal angle in 2 s; ``pump`` first swings 1 rad the other
    way (the energy-pumping shape) and takes 3 s.
    """
    if guess not in ("direct", "pump"):
        raise ValueError(f"cartpole guesses are 'direct' and 'pump', got {guess!r}")
    x0 = np.asarray(x0, dtype=float)
    tf, pump = (3.0, 1.0) if guess == "pump" else (2.0, 0.0)
    theta_f = float(goal.target[1])
    s = np.linspace(0.0, 1.0, n_knots)
    ease = (1.0 - np.cos(np.pi * s)) / 2.0  # 0 -> 1 with zero slope at both ends
    dease = np.pi / 2.0 * np.sin(np.pi * s) / tf  # d(ease)/dt
    away = -np.sign(theta_f) * pump  # the counter-swing goes against the goal's direction
    X = np.empty((n_knots, 4))
    X[:, 0] = x0[0] * (1.0 - ease)
    X[:, 1] = x0[1] + (theta_f - x0[1]) * ease + away * np.sin(np.pi * s)
    X[:, 2] = -x0[0] * dease
    X[:, 3] = (theta_f - x0[1]) * dease + away * np.pi / tf * np.cos(np.pi * s)
    X[0] = x0
    X[-1] = [0.0, theta_f, 0.0, 0.0]
    return X, np.zeros((n_knots - 1, 1)), tf


def make_system() -> System:
    """The entry point (``trajmoe.systems``: ``cartpole = "trajmoe_cartpole:make_system"``)."""
    return System(
        name="cartpole",
        mjcf=mjcf_path(),
        state_names=("x", "theta", "xdot", "thetadot"),
        control_names=("force",),
        angle_states=(1,),
        ocp=OCP(
            tf_bounds=(0.5, 10.0),
            u_lower=(-FORCE_MAX,),
            u_upper=(FORCE_MAX,),
            x_lower=(-TRACK, -np.inf, -np.inf, -np.inf),
            x_upper=(TRACK, np.inf, np.inf, np.inf),
            control_weights=(EFFORT_WEIGHT,),
            goals=tuple(
                Goal(f"theta_f={a / np.pi:+.0f}pi", (0.0, float(a), 0.0, 0.0)) for a in GOAL_ANGLES
            ),
            guesses=("direct", "pump"),
            initial_guess=initial_guess,
        ),
        sampling=Sampling(
            lower=(-1.0, -np.pi / 2, -0.5, -1.0),
            upper=(1.0, np.pi / 2, 0.5, 1.0),
            # `trajmoe generate` solved 200 samples in 34 s on 2 workers
            train_n=10_000,
            validation_n=1_000,
        ),
        # derived: the planning model from the MJCF; the OCP state is (qpos, qvel) = (x, theta,
        # xdot, thetadot) and ctrl is the force, so the MuJoCo map is joint_state_map(nq=2); the
        # success error is the distance to the nearest goal with theta wrapped; the expert label
        # the goal the final knot reaches; 25 knots, 2 RK4 substeps; the validation tolerances
        # (Validation(derivative_rtol=1e-6, openloop_horizon=3.0, openloop_tol=1e-6)).
        # Measured (trajmoe validate-system, derived model): xdot agrees to 1.7e-15 relative at
        # 1000 samples; the open loop (CasADi RK4 at 2 ms vs mj_step, RK4 at 2 ms; each
        # sequence stops where the cart reaches the track bound |x| = 2, after 0.5 to 1.3 s of
        # the 3 s) to 8.9e-16. 1e-6 keeps 9 orders of margin, yet every mass off by 1e-6
        # relative moves the open loop by 5.6e-6 (measured with the former hand-written model).
        success_tolerance=SUCCESS_TOLERANCE,
        description="cart-pole swing-up to either upright (example plugin); 2 homotopy classes",
    )
