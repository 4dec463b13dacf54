"""Planning dynamics derived from the MJCF (optimal_control.mjcf_dynamics) against MuJoCo's own
``mj_forward``: dm_control's suite models, a model with every supported feature, the hand-written
pendulum and cart-pole models, and the refusals."""

import glob
import os

import mujoco
import numpy as np
import pytest

from optimal_control.errors import SystemDefinitionError
from optimal_control.mjcf_dynamics import (
    MjcfDynamics,
    UnsupportedModel,
    dynamics_from_mjcf,
    joint_limit_bounds,
)
from optimal_control.system import OCP, Goal, Sampling, System
from tests import hand_models

dm_control = pytest.importorskip("dm_control")
SUITE = os.path.join(os.path.dirname(dm_control.__file__), "suite")
RTOL = 1e-10

# what each refused suite model is refused for (a feature its message must name)
SUITE_REFUSED = {
    "ball_in_cup": "tendon 'string'",
    "dog": "free joint on body 'torso'",
    "finger": "frictionloss on joint 'hinge'",
    "fish": "free joint on body 'torso'",
    "humanoid": "free joint on body 'torso'",
    "humanoid_CMU": "free joint on body 'root'",
    "lqr": "no hinge or slide joint",  # a template: the suite generates its joints in code
    "manipulator": "equality 'coupling' constraint",
    "point_mass": "tendon transmission of actuator 't1'",
    "quadruped": "free joint on body 'torso'",
    "stacker": "tendon 'grasp'",
    "swimmer": "fluid forces",
}
# accepted as they are, or (contacts) once the author states their geoms never touch
SUITE_ACCEPTED = {"acrobot": "refuse", "cartpole": "refuse", "pendulum": "refuse",
                  "reacher": "refuse", "cheetah": "ignore", "hopper": "ignore",
                  "walker": "ignore"}


def qacc_error(model, contacts="refuse", n=1000, seed=0):
    """Max over n seeded (qpos, qvel, ctrl) of |qacc - mj_forward's| / max(1, |qacc|) (inf
    norms), with MuJoCo's constraints (contacts, limits) disabled."""
    f = dynamics_from_mjcf(model, contacts=contacts)
    rng = np.random.default_rng(seed)
    Q = rng.uniform(-np.pi, np.pi, (n, model.nq))
    V = rng.uniform(-3.0, 3.0, (n, model.nv))
    lo, hi = model.actuator_ctrlrange.T
    limited = model.actuator_ctrllimited.astype(bool)
    U = rng.uniform(np.where(limited, lo, -2.0), np.where(limited, hi, 2.0), (n, model.nu))
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    data = mujoco.MjData(model)
    want = np.empty((n, model.nv))
    for k in range(n):
        data.qpos[:], data.qvel[:], data.ctrl[:] = Q[k], V[k], U[k]
        mujoco.mj_forward(model, data)
        want[k] = data.qacc
    got = np.asarray(f.map(n)(np.hstack([Q, V]).T, U.T)).T
    np.testing.assert_array_equal(got[:, : model.nq], V)
    err = np.abs(got[:, model.nq:] - want).max(axis=1) / np.maximum(np.abs(want).max(axis=1), 1)
    return float(err.max())


def test_dm_control_suite_models_accepted_match_mj_forward_refused_name_the_feature():
    report = {}
    for path in sorted(glob.glob(os.path.join(SUITE, "*.xml"))):
        name = os.path.basename(path)[:-4]
        model = mujoco.MjModel.from_xml_path(path)
        try:
            dynamics_from_mjcf(model)
        except UnsupportedModel as exc:
            if SUITE_ACCEPTED.get(name) == "ignore":
                assert all(f.startswith("possible contact") for f in exc.features), exc
                error = qacc_error(model, "ignore")
                report[name] = f"accepted with contacts='ignore', error {error:.1e}"
            else:
                assert SUITE_REFUSED[name] in str(exc), (name, str(exc))
                report[name] = f"refused: {'; '.join(exc.features[:2])}"
            continue
        assert SUITE_ACCEPTED[name] == "refuse", name
        report[name] = f"accepted, error {qacc_error(model):.1e}"
    print("\n" + "\n".join(f"  {k:13s} {v}" for k, v in report.items()))
    assert set(report) == set(SUITE_REFUSED) | set(SUITE_ACCEPTED)
    for name in SUITE_ACCEPTED:
        assert float(report[name].split("error ")[1]) <= RTOL, report[name]


EVERY_FEATURE = """
<mujoco model="features">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0.3 -0.5 -9.81"/>
  <default><geom contype="0" conaffinity="0" density="700"/></default>
  <worldbody>
    <body name="base" pos="0.1 0.2 0.3" quat="0.9 0.1 0.3 0.2">
      <joint name="slide" type="slide" axis="1 0.2 0" ref="0.3" damping="0.4" armature="0.05"
             stiffness="2" springref="0.1" range="-1 1"/>
      <joint name="yaw" type="hinge" axis="0 0 1" pos="0.05 0 0" ref="0.7" margin="0.1"
             range="-2 2"/>
      <geom type="box" size="0.2 0.1 0.05"/>
      <body name="welded" pos="0.2 0 0" euler="0.3 0.2 0.1">
        <geom type="capsule" fromto="0 0 0 0.3 0.1 0" size="0.03"/>
        <body name="arm" pos="0.3 0.1 0">
          <joint name="pitch" type="hinge" axis="0 1 0.3" pos="0 0.02 0" damping="0.2"/>
          <joint name="roll" type="hinge" axis="1 0 0" armature="0.01" stiffness="0.5"/>
          <inertial pos="0.2 0.05 -0.1" quat="0.8 0.2 0.5 0.1" mass="0.7"
                    diaginertia="0.02 0.03 0.015"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="slide" gear="2" ctrlrange="-1 1"/>
    <position joint="yaw" kp="5" kv="0.5" ctrlrange="-1 1"/>
    <velocity joint="pitch" kv="3" gear="1.5" ctrlrange="-2 2" forcerange="-2 2"/>
    <general joint="roll" gaintype="affine" gainprm="2 0.3 0.1" biastype="affine"
             biasprm="0.2 -1 -0.3" ctrlrange="-1 1"/>
    <motor joint="roll" gear="0.5" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""


def test_every_supported_feature_matches_mj_forward():
    """Several joints per body, a welded body, ref, stiffness/springref, damping, armature,
    gear, motor/position/velocity/affine general actuators, forcerange, tilted gravity."""
    model = mujoco.MjModel.from_xml_string(EVERY_FEATURE)
    assert qacc_error(model, n=300) <= RTOL


def test_joint_limits_become_state_bounds():
    model = mujoco.MjModel.from_xml_string(EVERY_FEATURE)
    lower, upper = joint_limit_bounds(model)
    np.testing.assert_allclose(lower, [-1.0, -1.9, -np.inf, -np.inf])
    np.testing.assert_allclose(upper, [1.0, 1.9, np.inf, np.inf])


@pytest.mark.parametrize("name", ["pendulum", "cartpole"])
def test_derived_equals_the_hand_written_model(name):
    from optimal_control.registry import Registry

    pytest.importorskip("trajmoe_cartpole")
    system = Registry().get(name)
    assert isinstance(system.dynamics, MjcfDynamics)
    hand = getattr(hand_models, f"{name}_dynamics")
    rng = np.random.default_rng(1)
    X = rng.uniform(-6, 6, (500, system.nx))
    U = rng.uniform(system.ocp.u_lower, system.ocp.u_upper, (500, system.nu))
    import casadi as ca

    x, u = ca.SX.sym("x", system.nx), ca.SX.sym("u", system.nu)
    want = np.asarray(ca.Function("h", [x, u], [hand(x, u)]).map(500)(X.T, U.T)).T
    err = np.abs(system.xdot(X, U) - want).max(axis=1) / np.maximum(np.abs(want).max(axis=1), 1)
    # the pendulum's MJCF bob has inertia 1e-12 that the hand-written ODE leaves out
    assert err.max() <= RTOL, err.max()


UNSUPPORTED = """
<mujoco model="unsupported">
  <option density="1.2"/>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="link" gravcomp="1">
      <joint name="hinge" axis="0 1 0" frictionloss="0.1"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 -1" size="0.05"/>
      <site name="tip" pos="0 0 -1"/>
    </body>
    <body name="other" pos="1 0 0">
      <joint name="slider" type="slide" axis="1 0 0"/>
      <geom name="box" type="box" size="0.1 0.1 0.1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <tendon><fixed name="coupling"><joint joint="hinge" coef="1"/></fixed></tendon>
  <equality><joint name="lock" joint1="hinge" joint2="slider"/></equality>
  <actuator>
    <general name="spin" site="tip" gear="0 0 0 0 1 0"/>
    <general name="lag" joint="slider" dyntype="filter" dynprm="0.1"/>
  </actuator>
</mujoco>
"""


def test_unsupported_features_are_listed_in_one_message_with_where_they_are():
    model = mujoco.MjModel.from_xml_string(UNSUPPORTED)
    with pytest.raises(UnsupportedModel) as info:
        dynamics_from_mjcf(model)
    message = str(info.value)
    assert "\n" not in message
    for part in ("frictionloss on joint 'hinge'", "gravcomp on body 'link'", "fluid forces",
                 "tendon 'coupling'", "equality 'lock' constraint",
                 "site transmission of actuator 'spin'",
                 "activation dynamics (filter) of actuator 'lag'",
                 "possible contact between geom 'floor' and geom 'rod'"):
        assert part in message, (part, message)
    assert "geom 'box'" not in message  # contype 0: never collides
    ball = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body name='b'><joint type='ball'/><geom size='.1'/></body>"
        "</worldbody></mujoco>")
    with pytest.raises(UnsupportedModel, match="ball joint on body 'b'"):
        dynamics_from_mjcf(ball)


def _system(mjcf, **kw):
    model = mujoco.MjModel.from_xml_string(mjcf)
    nq, nu = model.nq, model.nu
    ocp = dict(tf_bounds=(0.5, 5.0), u_lower=(-1.0,) * nu, u_upper=(1.0,) * nu,
               control_weights=(1.0,) * nu, goals=(Goal("g", (0.0,) * (2 * nq)),))
    ocp.update(kw.pop("ocp", {}))
    return System(name="derived", mjcf=mjcf, state_names=tuple(f"s{i}" for i in range(2 * nq)),
                  control_names=tuple(f"c{i}" for i in range(nu)), angle_states=(),
                  ocp=OCP(**ocp), sampling=Sampling(lower=(0.0,) * (2 * nq),
                                                    upper=(0.1,) * (2 * nq)),
                  success_tolerance=0.1, **kw)


def test_system_derives_its_model_bounds_and_checks():
    s = _system(EVERY_FEATURE, ocp=dict(x_lower=(-0.5,) + (-np.inf,) * 7))
    assert isinstance(s.dynamics, MjcfDynamics)
    np.testing.assert_allclose(s.ocp.x_lower[:4], [-0.5, -1.9, -np.inf, -np.inf])
    np.testing.assert_allclose(s.ocp.x_upper[:4], [1.0, 1.9, np.inf, np.inf])
    assert s.xdot(np.zeros((1, 8)), np.zeros((1, 5))).shape == (1, 8)
    with pytest.raises(SystemDefinitionError, match="ctrlrange"):
        _system(EVERY_FEATURE, ocp=dict(u_lower=(-3.0,) + (-1.0,) * 4))
    with pytest.raises(SystemDefinitionError, match="possible contact between geom 'floor'"):
        _system(UNSUPPORTED.replace('frictionloss="0.1"', ""))
    # contacts='ignore' is the author's word that those geoms never touch
    contact_only = """<mujoco><worldbody><geom name="floor" type="plane" size="1 1 .1"/>
      <body><joint name="j" axis="0 1 0"/><geom type="capsule" fromto="0 0 0 0 0 -1" size=".05"/>
      </body></worldbody><actuator><motor joint="j" ctrlrange="-1 1"/>
      </actuator></mujoco>"""
    with pytest.raises(SystemDefinitionError, match="possible contact"):
        _system(contact_only)
    _system(contact_only, dynamics=MjcfDynamics(contacts="ignore"))
    with pytest.raises(SystemDefinitionError, match="contacts"):
        MjcfDynamics(contacts="maybe")


def test_reacher_plugin_from_the_shortest_path():
    """examples/reacher: dm_control's reacher.xml with goals, cost and boxes only; the derived
    model, the wrist limit as a state bound, and goals that put the finger on the target."""
    from optimal_control.registry import Registry

    path = os.path.join(os.path.dirname(os.path.dirname(__file__)), "examples", "reacher",
                        "reacher.py")
    entry = Registry().load_file(path)
    assert entry.healthy, entry.error
    s = entry.system
    assert isinstance(s.dynamics, MjcfDynamics)
    model = s.model()
    np.testing.assert_allclose(s.ocp.x_upper[1], model.jnt_range[1, 1])
    assert np.isinf(s.ocp.x_upper[0])
    data = mujoco.MjData(model)
    for goal in s.ocp.goals:
        data.qpos[:] = goal.target[:2]
        mujoco.mj_kinematics(model, data)
        finger = data.body("finger").xpos[:2]
        np.testing.assert_allclose(finger, 0.15 * np.array([np.cos(np.pi / 4),
                                                            np.sin(np.pi / 4)]), atol=1e-12)
