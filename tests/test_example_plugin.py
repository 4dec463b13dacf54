"""The example plugin examples/trajmoe-cartpole, as a user installs it.

It must be pip-installed (``pip install -e examples/trajmoe-cartpole``; ``.ci/run`` does it):
these tests check that it is discovered through the ``trajmoe.systems`` entry point, healthy, and
that its CasADi model is MuJoCo's physics.
"""

from importlib import metadata

import numpy as np
import pytest

pytest.importorskip(
    "trajmoe_cartpole",
    reason="the example plugin is not installed: pip install -e examples/trajmoe-cartpole",
)

import mujoco  # noqa: E402
import trajmoe_cartpole  # noqa: E402

from optimal_control.registry import GROUP, Registry  # noqa: E402
from tests import hand_models  # noqa: E402


@pytest.fixture(scope="module")
def system():
    return Registry().get("cartpole")


def test_entry_point_is_declared_by_the_plugin_distribution():
    eps = [ep for ep in metadata.entry_points(group=GROUP) if ep.name == "cartpole"]
    assert len(eps) == 1, eps
    assert eps[0].value == "trajmoe_cartpole:make_system"
    assert eps[0].dist is not None and eps[0].dist.name == "trajmoe-cartpole"
    assert eps[0].load() is trajmoe_cartpole.make_system


def test_registry_discovers_it_healthy_beside_the_builtins():
    entries = {e.name: e for e in Registry().entries()}
    assert "cartpole" in entries, sorted(entries)
    entry = entries["cartpole"]
    assert entry.healthy, entry.error
    assert "trajmoe-cartpole" in entry.source
    assert {"pendulum", "vehicle"} <= set(entries)


def test_spec_matches_the_mjcf(system):
    model = system.model()
    assert (model.nq, model.nv, model.nu) == (2, 2, 1)
    assert system.state_names == ("x", "theta", "xdot", "thetadot")
    # the module's physical constants are the MJCF's
    cart, pole = model.body("cart"), model.body("pole")
    np.testing.assert_allclose(cart.mass, [hand_models.CART_MASS])
    np.testing.assert_allclose(pole.mass, [hand_models.POLE_MASS])
    np.testing.assert_allclose(pole.ipos, [0, 0, -hand_models.POLE_COM])
    np.testing.assert_allclose(pole.inertia[:2], [hand_models.POLE_INERTIA] * 2)
    np.testing.assert_allclose(model.opt.gravity, [0, 0, -hand_models.GRAVITY])
    # the actuator's range is the OCP's control box; no damping, armature, friction, contacts
    u_box = [system.ocp.u_lower[0], system.ocp.u_upper[0]]
    np.testing.assert_allclose(model.actuator_ctrlrange[0], u_box)
    assert not model.dof_damping.any() and not model.dof_armature.any()
    assert not model.dof_frictionloss.any() and not model.geom_contype.any()
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert model.opt.timestep == pytest.approx(0.002)


def test_casadi_dynamics_equal_mujoco_qacc_at_random_states(system):
    """Beyond the sampling box: any angle, fast velocities, the whole track, any force."""
    model = system.model()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(12345)
    n = 1000
    X = rng.uniform([-2, -np.pi, -5, -15], [2, np.pi, 5, 15], size=(n, 4))
    U = rng.uniform(system.ocp.u_lower, system.ocp.u_upper, size=(n, 1))
    want = system.xdot(X, U)
    worst = 0.0
    for x, u, w in zip(X, U, want, strict=True):
        data.qpos[:], data.qvel[:] = system.mujoco.to_mujoco(x, u)
        data.ctrl[:] = system.mujoco.ctrl(x, u)
        mujoco.mj_forward(model, data)
        got = system.mujoco.state_rate(data.qpos, data.qvel, data.qacc)
        worst = max(worst, float(np.max(np.abs(got - w)) / max(np.max(np.abs(w)), 1.0)))
    assert worst < 1e-9, worst


def test_hanging_and_upright_are_equilibria(system):
    for theta in (0.0, np.pi, -np.pi):
        xdot = system.xdot(np.array([[0.5, theta, 0.0, 0.0]]), np.zeros((1, 1)))
        np.testing.assert_allclose(xdot, 0.0, atol=1e-12)


def test_goals_guesses_labels_and_success(system):
    o = system.ocp
    assert [g.target for g in o.goals] == [(0.0, -np.pi, 0.0, 0.0), (0.0, np.pi, 0.0, 0.0)]
    assert system.n_experts == len(o.goals) == 2
    x0 = system.parameters("validation", n=1, seed=0)[0]
    Z = []
    for gi, guess in o.starts:
        X, U, tf = o.initial_guess(x0, o.goals[gi], guess, o.n_knots)
        assert X.shape == (o.n_knots, 4) and U.shape == (o.n_knots - 1, 1)
        assert o.tf_bounds[0] <= tf <= o.tf_bounds[1]
        np.testing.assert_allclose(X[0], x0)
        np.testing.assert_allclose(X[-1], o.goals[gi].target)
        assert np.all(np.abs(X[:, 0]) <= o.x_upper[0])
        Z.append(system.pack(X, U, tf))
    labels = system.classes(np.array(Z))
    np.testing.assert_array_equal(labels, [gi for gi, _ in o.starts])
    finals = np.array([
        [0, np.pi, 0, 0], [0, -np.pi, 0, 0], [0, 3 * np.pi, 0, 0],  # every upright at rest
        [0.05, np.pi + 0.05, 0.02, 0.02],  # close: error 0.076 < 0.1
        [0, 0, 0, 0],  # hanging
        [0, np.pi, 0, 0.5],  # upright but still turning
    ])
    _, ok = system.succeeded(finals)
    np.testing.assert_array_equal(ok, [True, True, True, True, False, False])


def test_sampling_box_lies_inside_the_state_bounds(system):
    P = system.parameters("validation", n=500, seed=1)
    assert np.all(P >= np.asarray(system.ocp.x_lower))
    assert np.all(P <= np.asarray(system.ocp.x_upper))
    assert np.all(np.abs(P[:, 1]) <= np.pi / 2)
