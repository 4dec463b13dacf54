"""A plugin that states only the required System fields: derived defaults, and the whole
pipeline (generate -> train -> evaluate) through the CLI."""

import json
import os

import numpy as np
import pytest

from optimal_control.errors import TrajmoeError
from optimal_control.registry import get_system

MINIMAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "minimal_system.py")


def test_defaults_are_derived():
    s = get_system(MINIMAL)
    assert (s.ocp.n_knots, s.ocp.substeps, s.n_experts) == (25, 2, 2)
    assert s.ocp.starts == [(0, "default"), (1, "default")]
    assert s.ocp.x_lower == (-np.inf, -np.inf) and s.labeling_names == ("expert",)
    x0 = np.array([0.2, -0.1])
    X, U, tf = s.ocp.cold_start(x0, s.ocp.goals[1], "default", 25)
    np.testing.assert_allclose(X[[0, -1]], [x0, [1.0, 0.0]])
    assert U.shape == (24, 1) and s.ocp.tf_bounds[0] < tf < s.ocp.tf_bounds[1]
    # the MuJoCo map is (qpos, qvel) <-> state, ctrl = u
    qpos, qvel = s.mujoco.to_mujoco(x0, np.zeros(1))
    assert qpos.tolist() == [0.2] and qvel.tolist() == [-0.1]
    # success: distance to the nearest goal, the angle wrapped; labels: the nearest final knot
    err, ok = s.succeeded(np.array([[1.0, 0.0], [-1.0 + 2 * np.pi, 0.03], [0.0, 0.0]]))
    np.testing.assert_allclose(err, [0.0, 0.03, 1.0], atol=1e-12)
    assert ok.tolist() == [True, True, False]
    Xs = np.zeros((2, 25, 2))
    Xs[:, -1, 0] = [0.9, -1.1]
    np.testing.assert_array_equal(s.classes(s.pack(Xs, np.zeros((2, 24, 1)), 1.0)), [1, 0])


def test_unknown_labeling_is_one_line():
    with pytest.raises(TrajmoeError, match=r"^system 'vehicle' has no labeling 'foo' "
                                           r"\(known: expert, expert\+cusp\)$"):
        get_system("vehicle").labels(np.zeros((1, 149)), "foo")


def _old_expert_cusp(classes, cusp):
    """The rule eval/experiment.py applied to the stored cusp column before this change."""
    split = classes * 2 + cusp
    counts = np.bincount(split, minlength=2 * (classes.max() + 1))
    labels = np.where(counts[split] >= 2, split, classes * 2)
    return np.unique(labels, return_inverse=True)[1]


def test_vehicle_expert_cusp_labels_equal_the_old_rule():
    """On random arrival directions, headings and cusps, including parts of 1 sample."""
    veh = get_system("vehicle")
    rng = np.random.default_rng(4)
    from optimal_control.systems.vehicle import has_cusp

    for trial in range(20):
        n = int(rng.integers(3, 40))
        X = np.zeros((n, 25, 4))
        X[:, -1, 2] = rng.choice([-2 * np.pi, 0.0, 2 * np.pi], n)
        sign = rng.choice([-1.0, 1.0], n)
        X[:, 1:-1, 3] = sign[:, None]
        flip = rng.random(n) < (0.1 if trial % 2 else 0.5)  # a cusp: the other sign first
        X[flip, 1:5, 3] = -sign[flip, None]
        Z = veh.pack(X, np.zeros((n, 24, 2)), 1.0)
        cusp = has_cusp(veh, Z)
        np.testing.assert_array_equal(cusp, flip)
        np.testing.assert_array_equal(veh.labels(Z, "expert+cusp"),
                                      _old_expert_cusp(veh.classes(Z), cusp.astype(np.int64)))
        np.testing.assert_array_equal(veh.labels(Z), np.unique(veh.classes(Z),
                                                               return_inverse=True)[1])


def test_minimal_plugin_generate_train_evaluate(tmp_path, cli):
    train, val, model = tmp_path / "train", tmp_path / "val", tmp_path / "moe"
    for split, out, n in (("train", train, 30), ("validation", val, 10)):
        res = cli("generate", MINIMAL, "--split", split, "--n", n, "--out", out, "--no-codegen",
                  "--quiet")
        assert res.returncode == 0, res.stderr
        assert "converged 30 (100.00%)" in res.stdout or split == "validation"
    res = cli("train", "--data", train, "--out", model, "--max-epochs", 50)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout.splitlines()[-1])["experts"] == 2
    res = cli("evaluate", "--model", model, "--data", val, "--json")
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert report["system"] == "hinge" and report["n"] == 10
    assert report["oracle_success"] == 10  # the exact solutions, tracked in MuJoCo
    assert 0 <= report["success"] <= 10 and np.isfinite(report["validation_error"])


def test_system_settings_reach_the_solver_and_the_tracker():
    import dataclasses

    from optimal_control.ocp import Transcription
    from optimal_control.system import TrackingSettings
    from tracking import Tracker

    s = get_system(MINIMAL)
    capped = dataclasses.replace(s, ocp=dataclasses.replace(
        s.ocp, ipopt_options={"ipopt.max_iter": 2}, n_knots=9, substeps=3), _cache={})
    r = Transcription(capped).solve_cold(np.array([0.1, 0.0]), 1, "default")
    assert r.status == "Maximum_Iterations_Exceeded" and r.iterations == 2
    assert Transcription(s).solve_cold(np.array([0.1, 0.0]), 1, "default").converged
    assert capped.trajectory_dim == 9 * 2 + 8 + 1
    assert capped.settings()["ocp"]["ipopt_options"] == {"ipopt.max_iter": 2}
    assert "ipopt_options" not in s.settings()["ocp"]  # older hashes stay valid
    assert capped.settings_parts()["ocp"] != s.settings_parts()["ocp"]
    slow = dataclasses.replace(s, tracking=TrackingSettings(control_rate=25.0, settle_time=0.5))
    t = Tracker(slow)
    assert (t.control_period, t.settle_time) == (0.04, 0.5)
    assert Tracker(slow, control_rate=50.0).control_period == 0.02  # an argument wins
    assert Tracker(s).control_period == 0.02 and Tracker(s).settle_time == 2.0


def test_nan_warnings_are_counted_not_printed(tmp_path, cli):
    """Dynamics that are NaN for q < -0.3 (sqrt of a negative number): CasADi's warnings are
    counted in the summary and the manifest, and none reaches stderr."""
    plugin = tmp_path / "nanhinge.py"
    plugin.write_text(
        "import dataclasses\n"
        "import casadi as ca\n"
        "from tests.minimal_system import make_system as _make\n"
        "def make_system():\n"
        "    return dataclasses.replace(_make(), name='nanhinge', dynamics=lambda x, u: "
        "ca.vertcat(x[1], u[0] + 1e-6 * ca.sqrt(x[0] + 0.3)), _cache={})\n")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {"PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    res = cli("generate", plugin, "--split", "validation", "--n", 6, "--out", tmp_path / "ds",
              "--no-codegen", "--max-sweeps", 0, env=env)
    assert res.returncode == 0, res.stderr
    assert "NaN detected" not in res.stderr
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    n = manifest["counts"]["nan_warnings"]
    assert n > 0 and f"NaN        {n} CasADi 'NaN detected' warnings" in res.stdout


ONE_GOAL = '''
import sys
sys.path.insert(0, {tests!r})
from minimal_system import MJCF, dynamics
from optimal_control.system import OCP, Goal, Sampling, System


def make_system():
    return System(
        name="hinge1", mjcf=MJCF, state_names=("q", "qdot"), control_names=("tau",),
        angle_states=(0,), dynamics=dynamics,
        ocp=OCP(tf_bounds=(0.1, 10.0), u_lower=(-1.0,), u_upper=(1.0,), control_weights=(1.0,),
                goals=(Goal("q_f=+1", (1.0, 0.0)),)),
        sampling=Sampling(lower=(-0.5, -0.5), upper=(0.5, 0.5)), success_tolerance=0.05)
'''


def test_a_system_without_expert_classes_trains_auto_by_default(tmp_path, cli):
    plugin = tmp_path / "one_goal.py"
    plugin.write_text(ONE_GOAL.format(tests=os.path.dirname(MINIMAL)))
    assert get_system(MINIMAL).default_clustering == "custom"  # two goals: two classes
    assert get_system(str(plugin)).default_clustering == "auto"
    data, model = tmp_path / "train", tmp_path / "moe"
    res = cli("generate", plugin, "--n", 40, "--out", data, "--no-codegen", "--quiet")
    assert res.returncode == 0, res.stderr
    res = cli("train", "--data", data, "--out", model, "--max-epochs", 20)
    assert res.returncode == 0, res.stderr
    assert "clustering='auto'" in res.stdout  # the summary of what it found
    summary = json.loads(res.stdout.splitlines()[-1])
    assert summary["experts"] >= 1
    res = cli("train", "--data", data, "--out", tmp_path / "k", "--k", 3)
    assert res.returncode == 2 and "defaults to auto" in res.stderr
