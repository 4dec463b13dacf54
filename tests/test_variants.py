"""Model edits (System.variant): each changes the compiled MuJoCo model as stated and nothing
else, through default classes too; specs carry them and round-trip; bad values are one line."""

import dataclasses
import inspect
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from optimal_control import SystemDefinitionError, TrajmoeError, get_system
from optimal_control.registry import VARIANT_EDITS, split_spec
from optimal_control.system import System, _check_variant_model, model_fingerprint

#: every compiled array some edit touches (a check that an edit changed only its own)
TOUCHED = ("body_mass", "body_inertia", "dof_damping", "dof_armature", "dof_frictionloss",
           "actuator_gear", "actuator_ctrlrange", "actuator_forcerange", "geom_friction")


def arrays(model) -> dict:
    out = {name: np.array(getattr(model, name)) for name in TOUCHED}
    out["timestep"] = np.array(model.opt.timestep)
    return out


def assert_changed_only(system: System, edits: dict, expected: dict):
    """variant(**edits) compiles to the nominal arrays with ``expected``'s replaced."""
    want = arrays(system.model())
    got = arrays(system.variant(**edits).model())
    for name, value in expected.items():
        want[name] = np.asarray(value, dtype=float)
    for name in want:
        np.testing.assert_allclose(got[name], want[name], rtol=1e-12, atol=0, err_msg=name)


def with_mjcf(xml: str, name: str = "pend") -> System:
    """The pendulum (its planning model derived from the MJCF) on another MJCF."""
    return dataclasses.replace(get_system("pendulum"), name=name, mjcf=xml)


def pendulum_xml(old: str, new: str) -> str:
    xml = get_system("pendulum").mjcf_xml()
    assert old in xml
    return xml.replace(old, new)


# damping and armature set by the main default class (the built-in systems have none)
DAMPED = '<joint damping="0.3" armature="0.05" frictionloss="0"/>'


@pytest.fixture(scope="module")
def damped():
    return with_mjcf(pendulum_xml('<joint damping="0" armature="0" frictionloss="0"/>', DAMPED),
                     "damped")


def qacc(model, qpos, qvel, ctrl):
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:], data.ctrl[:] = qpos, qvel, ctrl
    mujoco.mj_forward(model, data)
    return data.qacc.copy()


def test_variant_edits_are_the_variant_keywords_in_name_order():
    params = inspect.signature(System.variant).parameters
    assert tuple(n for n, p in params.items() if p.kind is p.KEYWORD_ONLY) == VARIANT_EDITS


# -- each edit on the built-in systems: the compiled arrays change exactly as stated ---------
@pytest.mark.parametrize("name", ["pendulum", "vehicle", "quadrotor"])
def test_mass_scale(name):
    m = get_system(name).model()
    assert_changed_only(get_system(name), {"mass_scale": 1.5},
                        {"body_mass": 1.5 * m.body_mass, "body_inertia": 1.5 * m.body_inertia})


@pytest.mark.parametrize("name", ["pendulum", "vehicle", "quadrotor"])
@pytest.mark.parametrize("edit", ["damping_scale", "armature_scale"])
def test_joint_scales_keep_zero_at_zero(name, edit):
    assert_changed_only(get_system(name), {edit: 2.0}, {})  # none of them has any


@pytest.mark.parametrize("edit, attr", [("damping_scale", "dof_damping"),
                                        ("armature_scale", "dof_armature")])
def test_joint_scales_in_the_default_class(damped, edit, attr):
    m = damped.model()
    assert getattr(m, attr)[0] > 0
    assert_changed_only(damped, {edit: 2.0}, {attr: 2.0 * getattr(m, attr)})


@pytest.mark.parametrize("name", ["pendulum", "vehicle"])
@pytest.mark.parametrize("value", [0.1, 0.0])
def test_frictionloss_is_set_on_every_joint(name, value):
    nv = get_system(name).model().nv
    assert_changed_only(get_system(name), {"frictionloss": value},
                        {"dof_frictionloss": np.full(nv, value)})


def test_frictionloss_refuses_a_free_joint_only_model():
    with pytest.raises(SystemDefinitionError, match="free joint takes none"):
        get_system("quadrotor").variant(frictionloss=0.1)
    assert_changed_only(get_system("quadrotor"), {"frictionloss": 0.0}, {})


@pytest.mark.parametrize("name", ["pendulum", "vehicle", "quadrotor"])
def test_gear_scale(name):
    m = get_system(name).model()
    assert_changed_only(get_system(name), {"gear_scale": 0.5},
                        {"actuator_gear": 0.5 * m.actuator_gear})


@pytest.mark.parametrize("name, scaled", [
    ("pendulum", [0]),
    ("vehicle", [0]),  # drive only: steer is a velocity servo, tyres a damper
    ("quadrotor", [0, 1, 2, 3]),  # 0 .. 3.5 N -> 0 .. 1.75 N
])
def test_force_range_scale_scales_motor_ctrlranges(name, scaled):
    ctrlrange = get_system(name).model().actuator_ctrlrange.copy()
    ctrlrange[scaled] *= 0.5
    assert_changed_only(get_system(name), {"force_range_scale": 0.5},
                        {"actuator_ctrlrange": ctrlrange})


def test_force_range_scale_scales_a_forcerange():
    system = with_mjcf(pendulum_xml('ctrlrange="-1 1"', 'ctrlrange="-1 1" forcerange="-0.8 0.8"'))
    assert_changed_only(system, {"force_range_scale": 0.5},
                        {"actuator_ctrlrange": [[-0.5, 0.5]],
                         "actuator_forcerange": [[-0.4, 0.4]]})


@pytest.mark.parametrize("name", ["pendulum", "vehicle", "quadrotor"])
def test_friction_scale(name):
    m = get_system(name).model()
    assert_changed_only(get_system(name), {"friction_scale": 0.5},
                        {"geom_friction": 0.5 * m.geom_friction})


def test_timestep_and_composition():
    p = get_system("pendulum")
    m = p.model()
    edits = {"mass_scale": 1.5, "damping_scale": 2.0, "gear_scale": 0.5,
             "force_range_scale": 0.5, "friction_scale": 2.0, "frictionloss": 0.05,
             "timestep": 0.001}
    assert_changed_only(p, edits, {
        "body_mass": 1.5 * m.body_mass, "body_inertia": 1.5 * m.body_inertia,
        "actuator_gear": 0.5 * m.actuator_gear, "actuator_ctrlrange": [[-0.5, 0.5]],
        "geom_friction": 2.0 * m.geom_friction, "dof_frictionloss": [0.05], "timestep": 0.001})
    # the name lists the edits in VARIANT_EDITS order, whatever the keywords' order
    assert p.variant(timestep=0.001, gear_scale=0.5, frictionloss=0.0).name == (
        "pendulum[frictionloss=0.0,gear_scale=0.5,timestep=0.001]")
    assert p.variant().name == "pendulum"


# -- default classes: a value a class sets is scaled there, once ------------------------------
CLASSES = """<mujoco model="classes">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -1" integrator="RK4"/>
  <default>
    <joint damping="0.1"/>
    <geom contype="0" conaffinity="0" mass="0.5" friction="0.7"/>
    <motor gear="2"/>
    <default class="arm">
      <joint damping="0.4" armature="0.02"/>
      <geom friction="0.9 0.01"/>
    </default>
  </default>
  <worldbody>
    <body name="pole" childclass="arm">
      <joint name="hinge" type="hinge" axis="0 1 0"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 -1" size="0.02"/>
      <geom name="bob" type="sphere" pos="0 0 -1" size="0.08" class="main"
            friction="0.3 0.002 0.0002"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" ctrlrange="-1 1"/>
  </actuator>
</mujoco>"""


def test_edits_through_default_classes_and_childclass():
    system = with_mjcf(CLASSES, "classes")
    m = system.model()
    assert m.dof_damping[0] == 0.4 and m.actuator_gear[0, 0] == 2.0
    assert m.body_mass[1] == 1.0  # two geoms of 0.5 from the main class
    np.testing.assert_allclose(m.geom_friction, [[0.9, 0.01, 0.0001], [0.3, 0.002, 0.0002]])
    assert_changed_only(system, {"mass_scale": 2.0, "damping_scale": 3.0,
                                 "armature_scale": 0.5, "gear_scale": 0.25,
                                 "friction_scale": 2.0}, {
        "body_mass": 2.0 * m.body_mass, "body_inertia": 2.0 * m.body_inertia,
        "dof_damping": 3.0 * m.dof_damping, "dof_armature": 0.5 * m.dof_armature,
        "actuator_gear": 0.25 * m.actuator_gear, "geom_friction": 2.0 * m.geom_friction})


def test_every_edit_on_the_dm_control_suite_cartpole():
    """A third-party MJCF: damping, geom masses and the motor's gear come from its classes."""
    from tests.test_wrap_existing_mjcf import wrap_suite_cartpole

    suite = wrap_suite_cartpole()
    m = suite.model()
    assert m.dof_damping.all()
    assert_changed_only(suite, {"mass_scale": 1.2, "damping_scale": 2.0, "armature_scale": 3.0,
                                "frictionloss": 0.01, "gear_scale": 0.5,
                                "force_range_scale": 0.5, "friction_scale": 2.0}, {
        "body_mass": 1.2 * m.body_mass, "body_inertia": 1.2 * m.body_inertia,
        "dof_damping": 2.0 * m.dof_damping, "dof_armature": 3.0 * m.dof_armature,
        "dof_frictionloss": np.full(m.nv, 0.01), "actuator_gear": 0.5 * m.actuator_gear,
        "actuator_ctrlrange": 0.5 * m.actuator_ctrlrange, "geom_friction": 2.0 * m.geom_friction})


def test_an_edit_the_model_does_not_show_names_the_element(damped):
    nominal = damped.model()
    with pytest.raises(SystemDefinitionError, match="damping of joint 'hinge'"):
        _check_variant_model("damped", nominal, nominal, {"damping_scale": 2.0})
    with pytest.raises(SystemDefinitionError, match="gear of actuator 'torque'"):
        _check_variant_model("damped", nominal, nominal, {"gear_scale": 2.0})
    with pytest.raises(SystemDefinitionError, match="mass of body 'pole'"):
        _check_variant_model("damped", nominal, nominal, {"mass_scale": 2.0})


# -- physics: the same state and ctrl give the stated accelerations ---------------------------
# At the bottom (theta = 0) gravity has no moment: qacc = (gear * ctrl - damping * qvel) / I.
def test_damping_scale_changes_qacc_with_velocity(damped):
    nominal = qacc(damped.model(), 0.0, 1.0, 0.0)
    assert nominal[0] == pytest.approx(-0.3 / 1.05, rel=1e-9)
    assert qacc(damped.variant(damping_scale=2.0).model(), 0.0, 1.0, 0.0) == pytest.approx(
        2.0 * nominal, rel=1e-9)
    assert qacc(damped.variant(damping_scale=2.0).model(), 0.0, 0.0, 0.0) == pytest.approx(
        [0.0], abs=1e-12)


def test_gear_mass_and_force_range_change_qacc_under_the_same_ctrl():
    p = get_system("pendulum")
    nominal = qacc(p.model(), 0.0, 0.0, 0.5)
    assert nominal[0] == pytest.approx(0.5, rel=1e-9)
    assert qacc(p.variant(gear_scale=0.5).model(), 0.0, 0.0, 0.5) == pytest.approx(
        0.5 * nominal, rel=1e-9)
    assert qacc(p.variant(mass_scale=1.5).model(), 0.0, 0.0, 0.5) == pytest.approx(
        nominal / 1.5, rel=1e-9)
    # MuJoCo clamps ctrl 1 to the scaled ctrlrange 0.5
    assert qacc(p.variant(force_range_scale=0.5).model(), 0.0, 0.0, 1.0) == pytest.approx(
        [0.5], rel=1e-9)


# -- specs ------------------------------------------------------------------------------------
def test_a_spec_with_edits_builds_and_its_name_round_trips():
    v = get_system("pendulum[damping_scale=2,gear_scale=0.5]")
    assert v.name == "pendulum[damping_scale=2.0,gear_scale=0.5]"
    assert get_system("pendulum[ gear_scale=0.5 , damping_scale=2 ]").name == v.name
    assert model_fingerprint(get_system(v.name).model()) == model_fingerprint(v.model())
    assert v.model().actuator_gear[0, 0] == 0.5
    assert split_spec("pendulum[frictionloss=0]") == ("pendulum", {"frictionloss": 0.0})


@pytest.mark.parametrize("spec, message", [
    ("pendulum[frictionloss=-1]", "frictionloss must be a finite number >= 0, got -1"),
    ("pendulum[damping_scale=0]", "damping_scale must be a finite positive number, got 0"),
    ("pendulum[gear_scale=inf]", "gear_scale must be a finite positive number, got inf"),
    ("pendulum[friction_scale=nan]", "friction_scale must be a finite positive number"),
])
def test_out_of_domain_values_are_one_line(spec, message):
    with pytest.raises(TrajmoeError, match=message.replace("[", r"\[")) as info:
        split_spec(spec)
    assert "\n" not in str(info.value)


def test_variant_refuses_out_of_domain_values():
    with pytest.raises(SystemDefinitionError, match="frictionloss must be a finite number >= 0"):
        get_system("pendulum").variant(frictionloss=-1.0)
    with pytest.raises(SystemDefinitionError, match="armature_scale must be a finite positive"):
        get_system("pendulum").variant(armature_scale=0.0)


def test_cli_refuses_a_negative_frictionloss_in_one_line():
    run = subprocess.run(
        [sys.executable, "-m", "eval.cli", "validate-system", "pendulum[frictionloss=-1]"],
        capture_output=True, text=True, env={**os.environ, "MUJOCO_GL": "disable"}, timeout=120)
    assert run.returncode == 2
    lines = (run.stdout + run.stderr).strip().splitlines()
    assert len(lines) == 1 and "frictionloss must be a finite number >= 0" in lines[0], lines
