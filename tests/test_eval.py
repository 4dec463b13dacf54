"""The experiment layer: train -> evaluate through the CLI on a small real dataset, caches,
tables and configs."""

import json
from pathlib import Path

import numpy as np
import pytest

from eval.config import ExperimentConfig
from eval.evaluation import huber, load_rollouts, save_rollouts
from eval.report import write_table
from optimal_control.errors import TrajmoeError
from optimal_control.generate import generate

N = 24
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def small_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    train = generate("pendulum", str(root / "train"), split="train", n=120, seed=0, workers=1,
                     progress=False)
    val = generate("pendulum", str(root / "val"), split="validation", n=N, seed=0, workers=1,
                   progress=False)
    return root, train, val


def test_train_then_evaluate_through_the_cli(small_data, cli, tmp_path):
    root, train, val = small_data
    model = tmp_path / "moe"
    res = cli("train", "--data", root / "train", "--out", model, "--model", "moe",
              "--max-epochs", "60", "--seed", "1")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["experts"] == 3 and summary["samples"] == int(train.converged.sum())
    # the sizes come from the system's shipped config (its first MoE row) and are printed
    first_moe = next(m for m in ExperimentConfig.load("pendulum").models if m.model == "moe")
    for key in ("classifier_hidden", "regressor_hidden"):
        assert summary[key] == first_moe.params[key]
    assert "moe sizes: classifier_hidden" in res.stderr and "pendulum.toml" in res.stderr
    rrd = tmp_path / "eval.rrd"
    res = cli("evaluate", "--model", model, "--data", root / "val", "--json", "--rrd", rrd)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["n"] == N and out["oracle_success"] == N  # exact solutions track
    assert 0 <= out["success"] <= N and out["validation_error"] > 0
    assert (model / "evaluation.json").is_file() and (model / "evaluation.md").is_file()
    assert rrd.stat().st_size > 0
    # a second train into the same directory needs --overwrite, with one clear line
    res = cli("train", "--data", root / "train", "--out", model)
    assert res.returncode == 2 and "--overwrite" in res.stderr
    # the same model in other physics: a variant, latency and noise, its own rollouts
    res = cli("evaluate", "--model", model, "--data", root / "val", "--json", "--out",
              tmp_path / "heavy", "--physics", "pendulum[mass_scale=1.5]", "--latency", "5",
              "--obs-noise", "0.01", "--noise-seed", "2")
    assert res.returncode == 0, res.stderr
    heavy = json.loads(res.stdout)
    assert heavy["tracker"]["model"] != out["tracker"]["model"]
    assert heavy["tracker"]["latency"] == 5 and heavy["tracker"]["obs_noise"] == [0.01, 0.01]
    assert heavy["oracle_success"] < N  # the exact plans, tracked in heavier physics
    for flags, needle in ((("--physics", "vehicle[mass_scale=2]"), "is a variant of 'vehicle'"),
                          (("--obs-noise", "0.1,0.1,0.1"), "obs_noise")):
        res = cli("evaluate", "--model", model, "--data", root / "val", "--out",
                  tmp_path / "bad", *flags)
        assert res.returncode == 2 and needle in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1


def test_bad_inputs_are_one_line_exit_2(small_data, cli, tmp_path):
    root, _, _ = small_data
    afile = tmp_path / "afile"
    afile.write_text("x")
    for argv, needle in [
        (("systems", "--bogus"), "unrecognized arguments: --bogus"),
        (("validate-system", "pendulum", "--seed", "-1"), "--seed"),
        (("evaluate", "--model", root / "val", "--data", root / "val", "--workers", "0"),
         "--workers"),
        (("generate", "pendulum", "--out", afile, "--n", "2"), "is a file"),
        (("reproduce", "pendulum", "--out", "/proc/no/such"), "cannot create --out"),
        (("train", "--data", root / "val", "--out", "/proc/no/such/m"), "cannot create"),
        (("dataset", "info", afile), "is a file"),
        (("train", "--data", tmp_path / "nothing", "--out", tmp_path / "m"), "nothing"),
        (("evaluate", "--model", tmp_path / "nomodel", "--data", root / "val"), "nomodel"),
        (("reproduce", "pendulum", "--n", "5"), "trains on its grid"),
        (("train", "--data", root / "train", "--out", tmp_path / "m", "--model", "moe",
          "--hidden", "300"), "--hidden sets a size of --model snn"),
        (("train", "--data", root / "train", "--out", tmp_path / "m", "--model", "snn",
          "--classifier-hidden", "5"), "--classifier-hidden sets a size of --model moe"),
        (("view", afile), "is not a Rerun recording"),
        (("generate", "vehicle", "--out", tmp_path / "g", "--per-class", "-1"), "--per-class"),
        (("reproduce", "rl", "--moe", tmp_path / "nomoe"), "no saved model"),
        (("view", tmp_path / "missing.rrd"), "missing.rrd"),
    ]:
        res = cli(*argv)
        assert res.returncode == 2, (argv, res.stderr)
        assert needle in res.stderr and "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_rollout_cache_round_trips_and_checks_its_key(small_data, tmp_path):
    from tracking import Tracker

    _, _, val = small_data
    tracker = Tracker(val.system)
    res = tracker.rollout_batch(val.P[:4], val.Z[:4], workers=1)
    path = tmp_path / "r.npz"
    save_rollouts(path, res, {"model": "a"})
    back = load_rollouts(path, {"model": "a"})
    np.testing.assert_array_equal(back.success, res.success)
    np.testing.assert_array_equal(back.final_state, res.final_state)
    assert load_rollouts(path, {"model": "b"}) is None  # another model: recompute


def test_rollout_cache_is_written_atomically_under_any_name(small_data, tmp_path):
    from tracking import Tracker

    _, _, val = small_data
    res = Tracker(val.system).rollout_batch(val.P[:2], val.Z[:2], workers=1)
    path = tmp_path / "cache" / "rollouts"  # no .npz: np.savez must not rename it
    save_rollouts(path, res, {"model": "a"})
    assert load_rollouts(path, {"model": "a"}) is not None
    assert sorted(p.name for p in path.parent.iterdir()) == ["rollouts"]


@pytest.mark.parametrize("paper", [False, True])
def test_success_bars_name_only_what_they_draw(tmp_path, monkeypatch, paper):
    """A plugin's rows have no paper figures: no "paper" legend entry then."""
    from eval import figures

    drawn = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: drawn.append(fig) or path)
    rows = [{"id": m, "success": k, "n": 100, "oracle_success": 98,
             **({"paper_success": 90} if paper else {})} for m, k in (("snn", 70), ("moe", 97))]
    figures.success_bars(rows, tmp_path / "success.png", title="t")
    legend = {t.get_text() for t in drawn[0].axes[0].get_legend().get_texts()}
    assert legend == ({"trajmoe", "paper", "oracle"} if paper else {"trajmoe", "oracle"})
    bars = [b for c in drawn[0].axes[0].containers for b in c]
    assert len(bars) == (4 if paper else 2)


def test_configs_load_and_flags_override():
    cfg = ExperimentConfig.load("pendulum")
    assert [m.id for m in cfg.models] == [
        "snn", "moe-custom", "moe-random", "moe-kmeans-3", "moe-kmeans-4", "moe-kmeans-10",
        "moe-custom-argmax", "moe-custom-softmax-1.0", "moe-custom-softmax-0.1", "moe-auto"]
    # the authors' code's sizes, the coupled MoE's own
    assert cfg.models[1].params["classifier_hidden"] == [100]
    assert cfg.models[1].params["regressor_hidden"] == "scaled:300"
    assert (cfg.models[2].params["k"], cfg.models[2].params["regressor_hidden"]) == (5, [60])
    assert cfg.models[0].authors_code == {"success_rate": 0.863}
    assert cfg.report.strict_tolerance == 0.1 and len(cfg.report.notes) == 3
    cfg = ExperimentConfig.load("vehicle", workers=1, train_n=500)
    assert cfg.data.train_n == 500 and cfg.workers == 1 and cfg.data.validation_n == 10000
    with pytest.raises(TrajmoeError, match="no experiment config"):
        ExperimentConfig.load("nosuch")


@pytest.mark.parametrize(
    "path", sorted(str(p.relative_to(ROOT)) for p in ROOT.glob("examples/*/*.toml")
                   if p.name != "pyproject.toml"))
def test_example_configs_load_with_their_systems(path):
    from optimal_control.registry import get_system

    cfg = ExperimentConfig.load(ROOT / path)
    assert get_system(cfg.system).name and cfg.models


def test_huber_matches_its_definition():
    assert huber(np.array([0.5, 3.0]), np.zeros(2)) == pytest.approx((0.125 + 2.5) / 2)


def test_table_rows_have_the_documented_fields(tmp_path):
    row = {"id": "snn", "validation_error": 0.05, "mse": 0.01, "success": 700, "n": 1000,
           "oracle_success": 1000, "paper_validation_error": 0.046, "paper_success": 717}
    js, md = write_table([row], tmp_path, "table1", title="T")
    rows = json.loads(js.read_text())
    assert {"id", "validation_error", "success", "n", "oracle_success",
            "paper_validation_error", "paper_success"} <= set(rows[0])
    assert "| snn | 0.0500 |" in md.read_text()


SMOKE = """
system = "pendulum"
seed = 0
workers = 2
[data]
train_n = 90
validation_n = 12
[tracking]
control_rate = 50.0
settle_time = 1.0
[rerun]
successes_logged = 2
failures_logged = 3
[report]
name = "table1"
strict_tolerance = 0.1
notes = ["A difference on purpose."]
[[models]]
id = "snn"
model = "snn"
hidden = [40]
max_epochs = 30
paper = { validation_error = 0.046, success = 717 }
authors_code = { success_rate = 0.863 }
[[models]]
id = "moe-kmeans-4"
model = "moe"
clustering = "kmeans"
k = 4
max_epochs = 30
paper = { validation_error = 0.029, success = 1000 }
[[models]]
id = "moe-auto"
model = "moe"
clustering = "auto"
max_epochs = 30
"""


def test_reproduce_pendulum_smoke_writes_everything_and_caches(tmp_path):
    """The main job end to end on a tiny config; the second run reuses every stage."""
    import time

    import rerun as rr

    from eval.reproduce import run_config

    cfg = tmp_path / "smoke.toml"
    cfg.write_text(SMOKE)
    out = tmp_path / "run"
    first = run_config(cfg, out, quiet=True)
    rows = json.loads((out / "table1.json").read_text())
    assert [r["id"] for r in rows] == ["snn", "moe-kmeans-4", "moe-auto"]
    assert all(r["n"] == 12 and r["oracle_success"] == 12 for r in rows)
    for name in ("table1.md", "fig1_theta_f.png", "fig1c_clusters.png", "final_state_error.png",
                 "success.png", "fig1c_auto_groups.png"):
        assert (out / name).stat().st_size > 0, name
    md = (out / "table1.md").read_text()
    # what made it: date, commit, command, machine and wall time, in the report and stages.json
    run = json.loads((out / "stages.json").read_text())["run"]
    assert md.splitlines()[2] == "| date | commit | command | machine | wall time |"
    assert f"| {run['date']} | {run['commit']} |" in md and run["reused"] == []
    assert run["report"] == "table1.md" and "CPUs" in run["machine"]
    assert "![success](success.png)" in md  # the figures, linked beside the report
    assert "moe-kmeans-4: clusters against the expert classes" in md
    # the system's tolerance, the stricter one beside it, the authors' code, the notes
    assert "| success (< 0.5) | success (< 0.1) |" in md and "| authors' code |" in md
    errors = np.load(out / "rollouts" / "snn.npz")["error"]
    assert rows[0]["success_strict"] == int(np.sum(errors < 0.1)) <= rows[0]["success"]
    assert "| 0.863 |" in md and "- A difference on purpose." in md
    assert "## moe-auto: the groups found from the data" in md and "adjusted Rand" in md
    # where the time went: every stage with its wall and CPU seconds, and each row's fit time
    stages = json.loads((out / "stages.json").read_text())["stages"]
    names = [s["stage"] for s in stages]
    assert names[:4] == ["training set", "validation set", "rollouts oracle",
                         "training (3 models, 2 at a time)"]
    assert names[4:] == ["rollouts snn", "rollouts moe-kmeans-4", "rollouts moe-auto",
                         "figures and Rerun log"]
    assert stages[0]["cpu_s"] > 0 and stages[3]["wall_s"] > 0
    assert "## Where the time went" in md and f"| training set | {stages[0]['wall_s']:.1f} |" in md
    made = json.loads((out / "data" / "train" / "manifest.json").read_text())["wall_time_s"]
    assert stages[0]["generated_wall_s"] == made
    assert f"snn {rows[0]['fit_seconds']:.0f} s" in md
    # the .rrd holds one subtree per logged rollout, named by model, index and reason
    reader = rr.chunk.RrdReader(first.files["rrd"])
    entities = {c.entity_path for c in reader.store().stream()}
    for mid in ("snn", "moe-kmeans-4", "moe-auto"):
        assert any(e.startswith(f"/rollouts/{mid}/") for e in entities), mid
    # models trained two at a time in processes equal those trained one after the other
    import dataclasses

    from eval.experiment import ExperimentConfig, fit_all
    from moe import load_model
    from optimal_control.dataset import load_dataset

    train = load_dataset(out / "data" / "train")
    serial = dataclasses.replace(ExperimentConfig.load(str(cfg)), workers=1)
    fit_all(serial, train.system, train, tmp_path / "serial", quiet=True)
    P = train.P[:50]
    for mid in ("snn", "moe-kmeans-4"):
        np.testing.assert_array_equal(load_model(tmp_path / "serial" / mid).predict(P),
                                      load_model(out / "models" / mid).predict(P))
    t0 = time.perf_counter()
    again = run_config(cfg, out, quiet=True)
    assert again.rows == first.rows
    reused = json.loads((out / "stages.json").read_text())["run"]["reused"]
    assert reused == ["training set", "validation set", "3 of 3 models"]
    assert time.perf_counter() - t0 < first.seconds


def test_custom_labels_come_from_the_system_labeling_of_the_row(small_data):
    from eval.config import ModelSpec
    from eval.experiment import custom_labels

    _, train, _ = small_data
    mask = train.converged
    plain = ModelSpec("m", "moe", {"clustering": "custom"})
    np.testing.assert_array_equal(custom_labels(plain, train.system, train, mask),
                                  train.system.labels(train.Z[mask], "expert"))
    assert custom_labels(ModelSpec("m", "moe", {"clustering": "kmeans"}), train.system, train,
                         mask) is None
    with pytest.raises(TrajmoeError, match="has no labeling 'bogus'"):
        custom_labels(ModelSpec("m", "moe", {"labels": "bogus"}), train.system, train, mask)


def test_redefined_expert_labels_relabel_on_load_and_retrain_the_custom_moe(small_data, tmp_path):
    """A system that changes its classes under an unchanged dataset: the loaded labels follow
    the system, `dataset info` says how many changed, and a cached custom MoE is retrained."""
    import dataclasses

    from eval.config import ModelSpec
    from eval.experiment import fit_or_load
    from optimal_control.dataset import load_dataset

    root, train, _ = small_data
    spec = ModelSpec("m", "moe", {"clustering": "custom", "max_epochs": 3})
    first, seconds = fit_or_load(spec, train.system, train, tmp_path / "m", 0)
    assert seconds > 0 and fit_or_load(spec, train.system, train, tmp_path / "m", 0)[1] == 0.0

    def one_class(system, Z):  # everything in class 0
        return np.zeros(len(np.atleast_2d(Z)), dtype=np.int64)

    merged = dataclasses.replace(train.system, expert_labels=one_class)
    again = load_dataset(root / "train", system=merged)
    conv = again.converged
    assert again.relabelled == int((train.labels[conv] != 0).sum()) > 0
    assert (again.labels[conv] == 0).all() and again.info()["relabelled"] == again.relabelled
    model, seconds = fit_or_load(spec, merged, again, tmp_path / "m", 0)
    assert seconds > 0 and (model.labels_ == 0).all()  # retrained on the new labels


GOOD = """
system = "pendulum"
[data]
validation_n = 10
[tracking]
control_rate = 50.0
[rerun]
failures_logged = 3
[[models]]
id = "snn"
model = "snn"
hidden = [10]
paper = { success = 1 }
[[models]]
id = "moe"
model = "moe"
clustering = "custom"
labels = "expert"
[defaults.moe]
classifier_hidden = [5]
"""


@pytest.mark.parametrize("old, new, key, near", [
    ("[tracking]", "[trackng]", "trackng", "tracking"),
    ("[data]\nvalidation_n", "[data]\nvalidaton_n", "validaton_n", "validation_n"),
    ("control_rate = 50.0", "control_rat = 50.0", "control_rat", "control_rate"),
    ("failures_logged", "failure_logged", "failure_logged", "failures_logged"),
    ("hidden = [10]", "hiden = [10]", "hiden", "hidden"),
    ("paper = { success = 1 }", "paper = { sucess = 1 }", "sucess", "success"),
    ("classifier_hidden = [5]", "clasifier_hidden = [5]", "clasifier_hidden",
     "classifier_hidden"),
    ("[defaults.moe]", "[defaults.mo]", "mo", "moe"),
    ('system = "pendulum"', 'system = "pendulum"\nsed = 1', "sed", "seed"),
])
def test_an_unknown_config_key_names_itself_the_file_and_the_nearest_key(tmp_path, old, new,
                                                                          key, near):
    path = tmp_path / "exp.toml"
    path.write_text(GOOD)
    cfg = ExperimentConfig.load(path)  # the unchanged config parses
    assert cfg.tracking == {"control_rate": 50.0} and cfg.rerun.failures_logged == 3
    assert cfg.models[1].params == {"classifier_hidden": [5], "clustering": "custom",
                                    "labels": "expert"}
    assert GOOD.count(old) == 1
    path.write_text(GOOD.replace(old, new))
    with pytest.raises(TrajmoeError) as err:
        ExperimentConfig.load(path)
    msg = str(err.value)
    assert f"unknown key {key!r}" in msg and str(path) in msg and f"did you mean {near!r}" in msg
    assert "\n" not in msg


def test_a_model_key_of_the_other_estimator_is_refused():
    from eval.config import estimator_params, parse

    assert "hidden" in estimator_params("snn") and "hidden" not in estimator_params("moe")
    raw = {"system": "pendulum", "models": [{"id": "m", "model": "moe", "hidden": [3]}]}
    with pytest.raises(TrajmoeError, match="unknown key 'hidden' in \\[\\[models\\]\\] 'm'"):
        parse(raw, "x.toml")


def test_run_refuses_bad_configs_in_one_line_and_writes_nothing(cli, tmp_path):
    out = tmp_path / "out"
    for old, new, needle in [
        ("[tracking]", "[trackng]", "unknown key 'trackng' in the top level"),
        ("hidden = [10]", "hiden = [10]", "unknown key 'hiden'"),
        ('system = "pendulum"', 'system = "unicycle"', "unknown system 'unicycle'"),
        ('labels = "expert"', 'labels = "nope"', "has no labeling 'nope' (known: expert"),
        ("validation_n = 10", "validation_n = 10\nvalidation_cold_fraction = 2",
         "[data] validation_cold_fraction: cold_fraction (--cold-fraction) must be in (0, 1]"),
    ]:
        path = tmp_path / "exp.toml"
        path.write_text(GOOD.replace(old, new))
        res = cli("run", path, "--out", out)
        assert res.returncode == 2, (new, res.stderr)
        assert needle in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert not out.exists()


def test_one_evaluation_path_for_the_oracle_a_model_and_a_policy(small_data, tmp_path):
    """``evaluate`` tracks the oracle's and a model's trajectories and runs a policy through
    the same loop; its cache is reused only under the same key."""
    from eval.evaluation import Oracle, evaluate
    from moe import SNN
    from tracking import Tracker
    from tracking.gym_env import TaskSpec

    _, train, val = small_data
    tracker = Tracker(val.system)
    conv = val.converged
    cache = tmp_path / "oracle.npz"
    oracle = evaluate(Oracle(val.Z[conv]), val.P[conv], tracker, cache=cache,
                      key={"model": "oracle"}, workers=1)
    assert oracle.n == int(conv.sum()) and oracle.n_success == oracle.n
    mtime = cache.stat().st_mtime_ns
    again = evaluate(Oracle(val.Z[conv]), val.P[conv], tracker, cache=cache,
                     key={"model": "oracle"}, workers=1)
    np.testing.assert_array_equal(again.rollouts.final_state, oracle.rollouts.final_state)
    assert cache.stat().st_mtime_ns == mtime  # read, not recomputed
    evaluate(Oracle(val.Z[conv]), val.P[conv], tracker, cache=cache, key={"model": "other"},
             workers=1)
    assert cache.stat().st_mtime_ns != mtime  # another key: recomputed
    P, Z = train.training_arrays()
    model = SNN(hidden=(8,), max_epochs=2, random_state=0).fit(P, Z)
    ev = evaluate(model, val.P, tracker, exact=val.Z, exact_mask=conv, workers=1)
    assert ev.validation_error == pytest.approx(huber(model.predict(val.P)[conv], val.Z[conv]))
    np.testing.assert_array_equal(ev.predictions, model.predict(val.P))
    task = TaskSpec.make(val.system)
    policy = evaluate(lambda obs, lo, hi: np.zeros((len(obs), 1)), val.P[:5], tracker,
                      task=task, workers=1)
    assert policy.predictions is None and policy.n == 5
    r = policy.rollouts
    assert (r.steps[~r.reached] == task.max_steps).all() and (r.steps[r.reached] < 100).all()
    assert np.isfinite(policy.rollouts.returns).all()


def test_cached_rollouts_are_bound_to_the_mujoco_model_that_made_them(tmp_path):
    """Two model variants with the same states and tracker settings are two computations: the
    cache of one is never handed to the other."""
    from eval.evaluation import Oracle, evaluate
    from optimal_control import get_system
    from tracking import Tracker, random_reference

    system = get_system("pendulum")
    X0, Z = random_reference(system, 6, tf=(1.0, 2.0))
    nominal = Tracker(system, settle_time=0.5)
    heavy = Tracker(system, settle_time=0.5, model=system.variant(mass_scale=1.5).model())
    assert nominal.settings()["model"] != heavy.settings()["model"]
    cache = tmp_path / "rollouts.npz"
    a = evaluate(Oracle(Z), X0, nominal, cache=cache, key={"model": "oracle"}, workers=1)
    b = evaluate(Oracle(Z), X0, heavy, cache=cache, key={"model": "oracle"}, workers=1)
    assert not np.allclose(a.rollouts.final_state, b.rollouts.final_state)
    again = evaluate(Oracle(Z), X0, heavy, cache=cache, key={"model": "oracle"}, workers=1)
    np.testing.assert_array_equal(again.rollouts.final_state, b.rollouts.final_state)


def test_a_config_sets_the_simulation_effects_in_tracking(tmp_path):
    from optimal_control import get_system

    path = tmp_path / "effects.toml"
    path.write_text('system = "pendulum"\n[tracking]\nlatency = 4\nobs_noise = [0.01, 0.02]\n'
                    '[[models]]\nid = "snn"\nmodel = "snn"\n')
    tracker = ExperimentConfig.load(path).tracker(get_system("pendulum"))
    assert tracker.latency == 4 and tracker.obs_noise.tolist() == [0.01, 0.02]
    assert tracker.settings()["latency"] == 4
