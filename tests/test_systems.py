"""The System spec, the registry and its plugin defects, physics validation, dm_control."""

import json
import os
import textwrap

import numpy as np
import pytest

from optimal_control import PluginError, Registry, SystemDefinitionError, SystemNotFound
from optimal_control.registry import get_system
from optimal_control.system import rk4
from tracking.dmc import environment
from tracking.physics_check import validate_system

BUILTINS = ["pendulum", "vehicle", "quadrotor"]
#: a plugin that states only the required fields (tests/minimal_system.py)
MINIMAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "minimal_system.py")


def registered():
    return [e.name for e in Registry().entries() if e.healthy]


def conformance():
    return [*registered(), MINIMAL]


# -- conformance: the same checks over every registered system and the minimal plugin --------
@pytest.mark.parametrize("name", conformance())
def test_every_registered_system_passes_physics_validation(name):
    # the acrobot's cold starts cost ~9 s a state: 2 of its states keep the test short
    report = validate_system(get_system(name), n=1000, n_sequences=3,
                             oracle=2 if name == "acrobot" else 20)
    assert report.passed, report.to_dict()
    assert report.derivative_samples == 1000


@pytest.mark.parametrize("name", conformance())
def test_trajectory_layout_round_trips(name):
    s = get_system(name)
    rng = np.random.default_rng(0)
    Z = rng.normal(size=(3, s.trajectory_dim))
    X, U, tf = s.unpack(Z)
    assert X.shape == (3, s.n_knots, s.nx) and U.shape == (3, s.n_knots - 1, s.nu)
    np.testing.assert_array_equal(s.pack(X, U, tf), Z)


@pytest.mark.parametrize("name", conformance())
def test_dm_control_environment_matches_the_system(name):
    s = get_system(name)
    env = environment(s, random=3, control_timestep=0.02)
    ts = env.reset()
    x0 = ts.observation["state"]
    assert x0.shape == (s.nx,)
    assert np.all(x0 >= np.asarray(s.sampling.lower) - 1e-9)
    assert np.all(x0 <= np.asarray(s.sampling.upper) + 1e-9)
    spec = env.action_spec()
    np.testing.assert_array_equal(spec.minimum, s.ocp.u_lower)
    np.testing.assert_array_equal(spec.maximum, s.ocp.u_upper)
    u = 0.5 * np.asarray(s.ocp.u_upper)
    ts = env.step(u)
    running = s.ocp.time_weight + np.sum(np.asarray(s.ocp.control_weights) * u**2)
    assert ts.reward == pytest.approx(-running * 0.02)
    # one control step of 20 ms against the planning model (RK4 at MuJoCo's step)
    h = float(s.model().opt.timestep)
    x_ref = rk4(lambda x, v: s.xdot(x, v)[0], x0, u, h, substeps=round(0.02 / h))
    np.testing.assert_allclose(ts.observation["state"], x_ref, atol=2e-3)
    # same seed, same episode
    env2 = environment(s, random=3)
    np.testing.assert_array_equal(env2.reset().observation["state"], x0)


def test_builtin_sizes_and_paper_layouts():
    p, v = get_system("pendulum"), get_system("vehicle")
    assert p.trajectory_dim == 75 and v.trajectory_dim == 149
    assert p.parameters("train").shape == (1281, 2)
    assert p.parameters("validation").shape == (1000, 2)
    assert v.sampling.train_n == 120_009 and v.sampling.validation_n == 10_000
    assert len(p.ocp.starts) == 3 and len(v.ocp.starts) == 6


def test_pendulum_validation_figures():
    r = validate_system(get_system("pendulum"), oracle=0)
    assert r.derivative_max_rel_error <= 1e-6
    assert r.openloop_max_final_error <= 1e-6


def test_vehicle_validation_figures():
    r = validate_system(get_system("vehicle"), oracle=0)
    assert r.derivative_max_rel_error <= 1e-2
    assert r.openloop_max_final_error <= r.openloop_tol <= 0.1


def test_variant_scales_masses_with_pymjcf():
    p = get_system("pendulum")
    heavy = p.variant(mass_scale=1.1)
    assert heavy.name == "pendulum[mass_scale=1.1]"
    assert heavy.model().body_mass[1] == pytest.approx(1.1 * p.model().body_mass[1])
    fine = p.variant(timestep=0.001)
    assert fine.model().opt.timestep == 0.001


def test_expert_labels_recover_the_goal():
    p = get_system("pendulum")
    X = np.zeros((3, 25, 2))
    X[:, -1, 0] = [-np.pi, np.pi, 3 * np.pi]
    Z = p.pack(X, np.zeros((3, 24, 1)), np.ones(3))
    np.testing.assert_array_equal(p.classes(Z), [0, 1, 2])


def test_vehicle_direction_is_how_the_trajectory_arrives():
    """A trajectory that runs forward, then reverses into the goal, is a backward one, though
    the integral of its v is positive (the classes must not split at a cusp)."""
    veh = get_system("vehicle")
    X = np.zeros((4, 25, 4))
    X[:, -1, 2] = [0.0, 0.0, 2 * np.pi, -2 * np.pi]
    X[:, :-1, 3] = 2.0
    X[1, 20:-1, 3] = -0.5  # a cusp: forward most of the way, backward on arrival
    X[3, :-1, 3] = -2.0
    Z = veh.pack(X, np.zeros((4, 24, 2)), np.ones(4))
    assert X[1, :, 3].sum() > 0
    np.testing.assert_array_equal(veh.classes(Z), [2, 3, 4, 1])


def test_success_wraps_any_upright():
    p = get_system("pendulum")
    _, ok = p.succeeded(np.array([[np.pi, 0.0], [3 * np.pi, 0.0], [-np.pi + 0.05, 0.0],
                                  [0.0, 0.0], [np.pi, 0.5]]))
    assert ok.tolist() == [True, True, True, False, False]


# -- plugin defects: each named with its reason, the others still load -----------------------
DEFECTS = {
    "import_error": "import no_such_module_xyz\n",
    "factory_raises": "def make_system():\n    raise RuntimeError('boom in factory')\n",
    "not_a_system": "def make_system():\n    return 42\n",
    "missing_field": textwrap.dedent("""
        from optimal_control.system import System
        def make_system():
            return System(name="nofield")
    """),
    "wrong_type": textwrap.dedent("""
        import dataclasses
        from optimal_control.systems.pendulum import make_system as _make
        def make_system():
            s = _make()
            return dataclasses.replace(s, name="wrongtype", state_names="theta")
    """),
    "bad_mjcf": textwrap.dedent("""
        import dataclasses
        from optimal_control.systems.pendulum import make_system as _make
        def make_system():
            return dataclasses.replace(
                _make(), name="badmjcf", mjcf="<mujoco><worldbody><bodyy/></worldbody></mujoco>")
    """),
    "dim_mismatch": textwrap.dedent("""
        import dataclasses
        from optimal_control.systems.vehicle import make_system as _veh
        from optimal_control.systems.pendulum import make_system as _make
        def make_system():
            return dataclasses.replace(_make(), name="dimmismatch", mjcf=_veh().mjcf,
                                       dynamics=lambda x, u: x)
    """),
}

EXPECTED = {
    "import_error": "ModuleNotFoundError",
    "factory_raises": "boom in factory",
    "not_a_system": "not a trajmoe System",
    "missing_field": "missing",
    "wrong_type": "state_names",
    "bad_mjcf": "does not compile",
    "dim_mismatch": "dimensions disagree",
}


@pytest.fixture
def defect_files(tmp_path):
    files = {}
    for key, body in DEFECTS.items():
        f = tmp_path / f"{key}.py"
        f.write_text(body)
        files[key] = f
    return files


@pytest.mark.parametrize("defect", sorted(DEFECTS))
def test_each_plugin_defect_is_reported_and_others_load(defect, defect_files):
    registry = Registry()
    entry = registry.load_file(str(defect_files[defect]))
    assert not entry.healthy
    assert EXPECTED[defect] in entry.error
    assert {"pendulum", "vehicle"} <= {e.name for e in registry.entries() if e.healthy}
    with pytest.raises(PluginError, match=EXPECTED[defect]):
        get_system(str(defect_files[defect]))


@pytest.mark.parametrize("defect", ["import_error", "bad_mjcf", "dim_mismatch", "missing_field"])
def test_cli_defect_is_one_line_exit_2(defect, defect_files, cli):
    res = cli("validate-system", defect_files[defect])
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and EXPECTED[defect] in lines[0] and "Traceback" not in res.stderr
    listing = cli("systems", "--system", defect_files[defect])
    assert listing.returncode == 0
    assert "BROKEN" in listing.stdout
    assert "pendulum" in listing.stdout and "vehicle" in listing.stdout


def test_broken_entry_point_plugin_does_not_stop_the_listing(tmp_path, cli):
    """A real distribution on sys.path whose entry points are broken in two ways."""
    dist = tmp_path / "brokenplugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: brokenplugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        "[trajmoe.systems]\nghost = brokenplugin_mod:make_system\n"
    )
    (tmp_path / "brokenplugin_mod.py").write_text(
        "import no_such_dependency_abc\n"
    )
    env = {"PYTHONPATH": str(tmp_path)}
    res = cli("systems", "--json", env=env)
    assert res.returncode == 0, res.stderr
    rows = {r["name"]: r for r in json.loads(res.stdout)}
    assert rows["pendulum"]["healthy"] and rows["vehicle"]["healthy"]
    assert not rows["ghost"]["healthy"] and "no_such_dependency_abc" in rows["ghost"]["error"]
    assert "brokenplugin 0.1" in rows["ghost"]["source"]
    res = cli("validate-system", "ghost", env=env)
    assert res.returncode == 2 and "ghost" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_misnamed_entry_point_is_a_defect():
    registry = Registry(discover=False)
    from optimal_control.systems.pendulum import make_system

    entry = registry.add_factory("notpendulum", make_system)
    assert not entry.healthy and "returned a system named 'pendulum'" in entry.error


def test_unknown_system_suggests_the_nearest(cli):
    with pytest.raises(SystemNotFound, match="did you mean 'pendulum'"):
        get_system("pendulm")
    res = cli("validate-system", "no-such-system")
    assert res.returncode == 2
    assert res.stderr.strip().startswith("trajmoe validate-system: error: unknown system")
    assert len(res.stderr.strip().splitlines()) == 1


def test_system_checks_its_fields():
    import dataclasses

    from optimal_control.systems.pendulum import make_system

    s = make_system()
    with pytest.raises(SystemDefinitionError, match="ocp.u_lower.*1 entries"):
        dataclasses.replace(s, ocp=dataclasses.replace(s.ocp, u_lower=(-1.0, -1.0)))
    with pytest.raises(SystemDefinitionError, match="'dynamics' must be callable"):
        dataclasses.replace(s, dynamics=3)


def test_cli_systems_and_validate_print_figures(cli):
    res = cli("systems")
    assert res.returncode == 0
    for name in BUILTINS:
        assert name in res.stdout
    res = cli("validate-system", "pendulum", "--json")
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert report["passed"] and report["derivative_max_rel_error"] <= 1e-6


def test_validate_exits_1_outside_tolerance(tmp_path, cli):
    """A pendulum whose MJCF is heavier than its planning model fails check (b) with exit 1."""
    f = tmp_path / "heavy.py"
    f.write_text(textwrap.dedent("""
        import dataclasses
        from optimal_control.systems.pendulum import make_system as _make
        def make_system():
            s = _make()
            return dataclasses.replace(s.variant(mass_scale=1.2), name="heavy")
    """))
    res = cli("validate-system", f"{f}:make_system")
    assert res.returncode == 1, res.stdout + res.stderr
    assert "FAIL" in res.stdout and "max relative error" in res.stdout


def test_registry_loads_only_the_requested_plugin(tmp_path, cli):
    """An installed plugin whose import leaves a mark: `generate pendulum` never imports it,
    `trajmoe systems` does (and lists it)."""
    dist = tmp_path / "markplugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: markplugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[trajmoe.systems]\nmarked = markplugin_mod:make\n")
    mark = tmp_path / "imported"
    (tmp_path / "markplugin_mod.py").write_text(textwrap.dedent(f"""
        import dataclasses
        open({str(mark)!r}, "a").write("x")
        def make():
            from optimal_control.systems.pendulum import make_system
            return dataclasses.replace(make_system(), name="marked")
    """))
    env = {"PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    res = cli("generate", "pendulum", "--split", "validation", "--n", 2, "--out",
              tmp_path / "ds", "--no-codegen", "--quiet", env=env)
    assert res.returncode == 0, res.stderr
    assert not mark.exists()
    res = cli("systems", "--json", env=env)
    assert res.returncode == 0 and mark.read_text() == "x"  # imported once
    assert {r["name"]: r["healthy"] for r in json.loads(res.stdout)}["marked"]


def test_get_system_builds_once_per_process():
    assert get_system("pendulum") is get_system("pendulum")


def test_dm_control_environment_of_an_mjcf_with_relative_includes(tmp_path):
    """The MJCF is compiled from its path, so includes resolve beside the file."""
    import dataclasses

    from tests.minimal_system import make_system

    (tmp_path / "common").mkdir()
    (tmp_path / "common" / "options.xml").write_text(
        '<mujoco><option timestep="0.01" integrator="RK4"/></mujoco>')
    (tmp_path / "common" / "arm.xml").write_text(textwrap.dedent("""
        <mujoco><body name="arm">
          <joint name="hinge" type="hinge" axis="0 1 0"/>
          <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
        </body></mujoco>"""))
    path = tmp_path / "hinge.xml"
    path.write_text(textwrap.dedent("""
        <mujoco model="hinge">
          <include file="common/options.xml"/>
          <worldbody><include file="common/arm.xml"/></worldbody>
          <actuator><motor joint="hinge" ctrlrange="-1 1" ctrllimited="true"/></actuator>
        </mujoco>"""))
    s = dataclasses.replace(make_system(), mjcf=str(path), _cache={})
    env = environment(s, random=0, control_timestep=0.02)
    x0 = env.reset().observation["state"]
    x1 = env.step(np.array([1.0])).observation["state"]
    # one 20 ms step of theta'' = 1 from x0 (exact for RK4 on a double integrator)
    np.testing.assert_allclose(x1, [x0[0] + 0.02 * x0[1] + 0.0002, x0[1] + 0.02], atol=1e-12)
    # the same model as the self-contained string, by the compiled-model hash
    assert s.settings_parts()["mjcf"] == make_system().settings_parts()["mjcf"]


def test_openloop_check_stops_at_joint_limits_and_state_bounds():
    """A hinge limited to |q| <= 0.6 in its MJCF: the open loop stops before the limit (where
    MuJoCo's limit force would part it from the planning model) and says so."""
    import dataclasses

    from tests.minimal_system import MJCF, make_system
    from tracking.physics_check import openloop_runs

    limited = MJCF.replace('type="hinge"', 'type="hinge" limited="true" range="-34 34"')
    s = dataclasses.replace(make_system(), mjcf=limited, _cache={})
    runs = openloop_runs(s, n_sequences=3)
    limits = {"joint 'hinge' reached its MJCF limit " + v for v in ("0.593412", "-0.593412")}
    assert all(r.limit in limits for r in runs), runs  # 34 degrees
    assert all(0 < r.stopped_at < 3.0 and r.error < 1e-12 for r in runs)
    report = validate_system(s, oracle=0)
    assert report.passed and len(report.openloop_limits) == 3
    assert "stopped at" in report.openloop_limits[0]
    bounded = dataclasses.replace(make_system(), ocp=dataclasses.replace(
        make_system().ocp, x_lower=(-np.inf, -0.3), x_upper=(np.inf, 0.3)), _cache={})
    assert {r.limit for r in openloop_runs(bounded, n_sequences=3)} <= {
        "state 'qdot' reached its OCP bound 0.3", "state 'qdot' reached its OCP bound -0.3"}


def test_derived_success_error_equals_the_former_explicit_ones():
    """The pendulum and vehicle used to state these formulas; the derived nearest-goal error
    agrees to round-off and gives the same success flags."""
    from optimal_control.system import wrap_angle

    rng = np.random.default_rng(0)
    former = {
        "pendulum": lambda x: np.hypot(wrap_angle(x[:, 0] - np.pi), x[:, 1]),
        "vehicle": lambda x: np.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2 + wrap_angle(x[:, 2]) ** 2
                                     + x[:, 3] ** 2),
    }
    for name, formula in former.items():
        s = get_system(name)
        goals = np.array([[t for t in g.target] for g in s.ocp.goals])
        X = np.concatenate([rng.uniform(-8, 8, (20000, s.nx)),
                            goals.repeat(5000, 0) + rng.normal(0, 0.2, (5000 * len(goals), s.nx))])
        err, ok = s.succeeded(X)
        np.testing.assert_allclose(err, formula(X), rtol=0, atol=1e-14)
        np.testing.assert_array_equal(ok, formula(X) < s.success_tolerance)
