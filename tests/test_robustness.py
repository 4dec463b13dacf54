"""`trajmoe robustness`: perturbation families, their splits, and a study end to end."""

import json

import numpy as np
import pytest
from tiny_configs import TINY_PENDULUM, write_config

from eval.config import ExperimentConfig
from optimal_control import get_system
from optimal_control.errors import TrajmoeError
from tracking import Tracker
from tracking.perturbations import FAMILIES, check_ranges, perturb, split_values

TINY = TINY_PENDULUM + """[[models]]
id = "unstudied"
model = "snn"
hidden = [5]
max_epochs = 2
[robustness]
models = ["snn"]
families = ["mass", "push"]
grid = 2
draws = 1
failures_logged = 2
[robustness.ranges]
push = { in_range = [0, 0.5], extreme = [0, 3.0] }
"""


def test_split_values_are_grid_centres_then_seeded_draws():
    rng = np.random.default_rng(0)
    inside = split_values((0.75, 1.25), (0.5, 1.5), "in_range", grid=4, draws=50, rng=rng)
    np.testing.assert_allclose(inside[:4], [0.8125, 0.9375, 1.0625, 1.1875])
    assert ((inside >= 0.75) & (inside <= 1.25)).all()
    outside = split_values((0.75, 1.25), (0.5, 1.5), "extreme", grid=4, draws=200,
                           rng=np.random.default_rng(0))
    np.testing.assert_allclose(outside[:4], [0.5625, 0.6875, 1.3125, 1.4375])
    assert (((outside >= 0.5) & (outside <= 0.75)) | ((outside >= 1.25) & (outside <= 1.5))).all()
    assert (outside[4:] < 1).any() and (outside[4:] > 1).any()  # both sides drawn
    again = split_values((0.75, 1.25), (0.5, 1.5), "extreme", grid=4, draws=200,
                         rng=np.random.default_rng(0))
    np.testing.assert_array_equal(outside, again)
    one_sided = split_values((0.0, 1.0), (0.0, 2.0), "extreme", grid=2, draws=0, rng=rng)
    np.testing.assert_allclose(one_sided, [1.25, 1.75])


@pytest.mark.parametrize("name, ranges, message", [
    ("push", (None, None), "no default range"),
    ("mass", ((0.8, 0.9), (0.5, 1.5)), "hold the nominal"),
    ("mass", ((0.75, 1.25), (0.75, 1.25)), "reach beyond"),
    ("mass", ((0.75, 1.25), (-1.0, 1.5)), "> 0"),
    ("latency", ((0.0, 1.0), ("a", 2)), "must be \\[low, high\\]"),
])
def test_bad_ranges_are_one_line(name, ranges, message):
    with pytest.raises(TrajmoeError, match=message) as err:
        check_ranges(FAMILIES[name], *ranges)
    assert "\n" not in str(err.value)


def test_perturb_composes_edits_and_effects_on_the_nominal_planner():
    system = get_system("pendulum")
    tracker = Tracker(system)
    physics, tr = perturb(system, tracker, {"mass": 1.5, "timestep": 0.5, "latency": 0.5,
                                            "obs_noise": 0.1, "push": 0.2},
                          state_scale=[1.0, 2.0])
    assert physics.name == "pendulum[mass_scale=1.5,timestep=0.001]"
    assert tr.model.body_mass[1] == pytest.approx(1.5) and tr.timestep == pytest.approx(0.001)
    assert tr.latency == round(0.5 * tr.physics_per_control)
    np.testing.assert_allclose(tr.obs_noise, [0.1, 0.2])
    assert tr.push == 0.2 and tr.settings()["model"] != tracker.settings()["model"]
    assert tr.system is system  # the controller plans with the nominal model
    _, same = perturb(system, tracker, {"latency": 1.0})
    assert same.model_fingerprint == tracker.model_fingerprint
    assert same._planning is tracker._planning  # the linearisations are shared


def _config(tmp_path, text=TINY):
    return write_config(tmp_path, text, "study.toml")


@pytest.mark.parametrize("old, new, message", [
    ('"push"]', '"push", "wind"]', "'wind' .* has no default range"),
    ('"push"]', '"latency"]', "ranges\\] push: not one of the families studied"),
    ('models = ["snn"]', 'models = ["snn", "moe"]', "no \\[\\[models\\]\\] row 'moe'"),
    ("grid = 2", "grid = -1", "grid must be an integer >= 0"),
    ("grid = 2\ndraws = 1", "grid = 0\ndraws = 0", "grid \\+ draws >= 1"),
    ("draws = 1", "draws = 1\nspeed = 2", "unknown key 'speed' in \\[robustness\\]"),
    ("extreme = [0, 3.0]", "extreme = [0, 3.0], step = 1",
     "unknown key 'step' in \\[robustness.ranges\\] push"),
])
def test_robustness_tables_are_checked_when_loaded(tmp_path, old, new, message):
    assert ExperimentConfig.load(_config(tmp_path)).robustness.families == ("mass", "push")
    assert old in TINY
    with pytest.raises(TrajmoeError, match=message) as err:
        ExperimentConfig.load(_config(tmp_path, TINY.replace(old, new)))
    assert "\n" not in str(err.value)


def test_a_systems_own_edits_are_families_and_unknown_ones_are_refused(tmp_path):
    from eval.robustness import study_families, study_plan

    quad = get_system("quadrotor")
    text = TINY.replace('system = "pendulum"', 'system = "quadrotor"').replace(
        '"push"]', '"thrust_scale"]')
    cfg = ExperimentConfig.load(_config(tmp_path, text.replace("[robustness.ranges]\n", "")
                                        .replace("push = { in_range = [0, 0.5], extreme = "
                                                 "[0, 3.0] }", "")))
    studies = study_families(cfg, quad)
    thrust = studies[1]
    assert (thrust.family.name, thrust.in_range) == ("thrust_scale", (0.75, 1.25))
    # every split of every family (the system's own too) holds each studied state once
    states = np.arange(3, 40)
    plan = study_plan(studies, states, grid=2, draws=3, seed=0)
    for fam in ("mass", "thrust_scale"):
        for split in ("in_range", "extreme"):
            parts = [p[4] for p in plan if p[0].family.name == fam and p[1] == split]
            assert len(parts) == 5
            np.testing.assert_array_equal(np.sort(np.concatenate(parts)), states)
    again = study_plan(studies, states, grid=2, draws=3, seed=0)
    assert [p[3] for p in plan] == [p[3] for p in again]  # seeded
    physics, tr = perturb(quad, Tracker(quad), {"thrust_scale": 0.8})
    np.testing.assert_allclose(tr.model.actuator_gear[:, 2], 0.8)
    np.testing.assert_allclose(np.abs(tr.model.actuator_gear[:, 5]), 0.016)  # drag stays
    assert physics.name == "quadrotor[thrust_scale=0.8]"
    bad = ExperimentConfig.load(_config(tmp_path, TINY.replace('"push"]', '"gravity"]')
                                        .replace("push = {", "# push = {")))
    with pytest.raises(TrajmoeError, match="unknown perturbation family 'gravity'") as err:
        study_families(bad, get_system("pendulum"))
    assert "\n" not in str(err.value)


def test_cli_refuses_a_family_that_changes_nothing_before_any_work(tmp_path, cli):
    # the pendulum's joint has no damping: scaling it would study nothing
    path = _config(tmp_path, TINY.replace('families = ["mass", "push"]', 'families = ["damping"]')
                   .replace("push = {", "# push = {"))
    out = tmp_path / "never"
    res = cli("robustness", path, "--out", out)
    assert res.returncode == 2 and "changes nothing" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not out.exists()
    bare = _config(tmp_path, TINY.split("[robustness]")[0])
    res = cli("robustness", bare, "--out", out)
    assert res.returncode == 2 and "no [robustness] table" in res.stderr and not out.exists()


def test_a_study_end_to_end(tmp_path):
    """The nominal split is the experiment's own table; each split tracks every state once; the
    perturbations change outcomes; a second run reuses every rollout; the .rrd names them."""
    import time

    import rerun as rr

    from eval.experiment import run_experiment
    from eval.robustness import run_robustness

    cfg = ExperimentConfig.load(_config(tmp_path))
    out = tmp_path / "run"
    table = {r["id"]: r for r in run_experiment(cfg, out, quiet=True).rows}
    report = run_robustness(cfg, out, quiet=True)
    assert report["sources"] == ["oracle", "snn"]  # the studied rows only
    nominal = report["splits"]["snn"]["nominal"]
    assert (nominal["success"], nominal["n"]) == (table["snn"]["success"], 12)
    assert report["splits"]["oracle"]["nominal"]["success"] == table["snn"]["oracle_success"]
    for split in ("in_range", "extreme"):  # 2 families, every state once in each
        assert report["splits"]["snn"][split]["n"] == 24
    rows = report["per_value"]
    assert {r["physics"] for r in rows if r["family"] == "mass"} == {
        f"pendulum[mass_scale={r['value']}]" for r in rows if r["family"] == "mass"}
    assert all(r["tracker_effects"] == {"push": r["value"], "noise_seed": 0}
               for r in rows if r["family"] == "push")
    # the extreme pushes (up to 3 units of velocity) break some rollouts the nominal keeps
    assert report["per_family"]["push"]["oracle"]["extreme"]["success"] < 12
    md = (out / "robustness" / "robustness.md").read_text()
    assert md.splitlines()[2] == "| date | commit | command | machine | wall time |"
    assert "| oracle | 12/12 (100.0 %) |" in md and "## Failures by reason" in md
    assert json.loads((out / "robustness" / "stages.json").read_text())["run"]["report"] == \
        "robustness.md"
    assert (out / "robustness" / "robustness_curves.png").stat().st_size > 10_000

    reader = rr.chunk.RrdReader(str(out / "robustness" / "pendulum_robustness_failures.rrd"))
    outcomes = {c.entity_path for c in reader.store().stream()
                if c.entity_path.endswith("/outcome")}
    # /rollouts/<source>/<family>=<value>/<state>_<reason>/outcome ("=" escaped by Rerun)
    parts = [p.replace("\\", "").split("/") for p in outcomes]
    assert parts and all(p[3].split("=")[0] in ("mass", "push") for p in parts)
    assert len(outcomes) <= 2 * 2  # failures_logged per source
    # each failure re-simulated in its perturbed physics ends as it did in the study
    for chunk in reader.store().stream():
        if chunk.entity_path.endswith("/outcome"):
            text = chunk.to_record_batch().to_pylist()[0]
            reason = chunk.entity_path.rsplit("/", 2)[-2].split("_", 1)[1]
            assert f"FAILURE ({reason})" in str(text), text

    t0 = time.perf_counter()
    again = run_robustness(cfg, out, quiet=True)
    assert time.perf_counter() - t0 < 20
    assert again["splits"] == report["splits"]

    # a seeded subset of the states: their nominal outcomes are the experiment's
    import dataclasses

    sub = dataclasses.replace(cfg, robustness=dataclasses.replace(cfg.robustness, states=5))
    part = run_robustness(sub, out, quiet=True)
    assert part["states"] == 5 and part["splits"]["snn"]["in_range"]["n"] == 2 * 5
    success = np.load(out / "rollouts" / "snn.npz")["success"]
    studied = part["studied"]
    assert len(set(studied)) == 5
    assert part["splits"]["snn"]["nominal"]["success"] == int(success[studied].sum())
