"""Wrapping an existing model as it is: dm_control's own suite/cartpole.xml (relative includes,
default classes, damping, a limited slider, a geared motor), with the planning model's constants
read from the compiled MuJoCo model (examples/trajmoe-cartpole/README.md describes the recipe)."""

import os

import numpy as np
import pytest

from optimal_control.registry import check_system
from optimal_control.system import OCP, Goal, Sampling, System

dm_control = pytest.importorskip("dm_control")
SUITE_CARTPOLE = os.path.join(os.path.dirname(dm_control.__file__), "suite", "cartpole.xml")


def wrap_suite_cartpole() -> System:
    import mujoco

    model = mujoco.MjModel.from_xml_path(SUITE_CARTPOLE)  # the compiler's numbers, not the XML's
    cart, pole = model.body("cart").id, model.body("pole_1").id
    M, m = model.body_mass[cart], model.body_mass[pole]
    lc = model.body_ipos[pole][2]  # hinge to the pole's centre of mass (the pole points up)
    inertia = model.body_inertia[pole][1]  # about y through the centre of mass
    b_x, b_th = model.dof_damping
    gear = model.actuator_gear[0, 0]
    g = -model.opt.gravity[2]

    def dynamics(x, u):
        import casadi as ca

        s, c = ca.sin(x[1]), ca.cos(x[1])
        a = gear * u[0] - b_x * x[2] + m * lc * s * x[3] ** 2
        b = m * g * lc * s - b_th * x[3]
        det = (M + m) * (m * lc**2 + inertia) - (m * lc * c) ** 2
        xddot = ((m * lc**2 + inertia) * a - m * lc * c * b) / det
        thetaddot = ((M + m) * b - m * lc * c * a) / det
        return ca.vertcat(x[2], x[3], xddot, thetaddot)

    track = float(model.jnt_range[0, 1])
    return System(
        name="suite-cartpole", mjcf=SUITE_CARTPOLE,
        state_names=("x", "theta", "xdot", "thetadot"), control_names=("ctrl",),
        angle_states=(1,), dynamics=dynamics,
        ocp=OCP(tf_bounds=(0.5, 10.0), u_lower=(-1.0,), u_upper=(1.0,), control_weights=(0.1,),
                x_lower=(-track, -np.inf, -np.inf, -np.inf),
                x_upper=(track, np.inf, np.inf, np.inf),
                goals=(Goal("up-", (0.0, -2 * np.pi, 0.0, 0.0)), Goal("up", (0.0, 0.0, 0.0, 0.0)),
                       Goal("up+", (0.0, 2 * np.pi, 0.0, 0.0)))),
        sampling=Sampling(lower=(-0.5, np.pi - 0.5, -0.5, -1.0),
                          upper=(0.5, np.pi + 0.5, 0.5, 1.0)),
        success_tolerance=0.1,
    )


def test_suite_cartpole_wrapped_as_it_is():
    from tracking.dmc import environment
    from tracking.physics_check import derivative_error, openloop_runs

    s = wrap_suite_cartpole()
    check_system(s)
    assert derivative_error(s, n=500) < 1e-9  # damping, gear and the compiled inertia included
    runs = openloop_runs(s, n_sequences=3)
    assert max(r.error for r in runs) < 1e-9
    # its relative includes (./common/skybox.xml, ...) resolve: the env builds from the path
    env = environment(s, random=1, control_timestep=0.02)
    ts = env.step(np.array([0.5]))
    assert ts.observation["state"].shape == (4,)


def test_variant_scales_masses_set_by_default_classes():
    """The suite's pole takes its geom mass from the default class "pole"."""
    s = wrap_suite_cartpole()
    heavy = s.variant(mass_scale=1.1)
    np.testing.assert_allclose(heavy.model().body_mass, 1.1 * s.model().body_mass, rtol=1e-12)
    np.testing.assert_allclose(heavy.model().body_inertia, 1.1 * s.model().body_inertia,
                               rtol=1e-9)
    assert heavy.settings_parts()["mjcf"] != s.settings_parts()["mjcf"]
