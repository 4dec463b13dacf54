"""Replanning in MuJoCo: the Planner re-solving from the simulated state as a rollout goes
(real IPOPT solves, real MuJoCo physics)."""

import numpy as np
import pytest
from tiny_configs import TINY_PENDULUM, write_config

from optimal_control import get_system
from optimal_control.planner import Planner
from tracking import Tracker
from tracking.perturbations import perturb
from tracking.reference import shift_reference


class NoGuess:
    """A model of the pendulum that never has a guess: the planner's plans are its cold
    starts' (the global optimum of each state), its re-solves the rest of the plan's."""

    def __init__(self, system):
        self.n_features_in_, self.n_outputs_ = system.nx, system.trajectory_dim
        self.metadata_ = {"system": system.name}

    def predict(self, P):
        return np.full((len(np.atleast_2d(P)), self.n_outputs_), np.nan)


@pytest.fixture(scope="module")
def optimal():
    system = get_system("pendulum")
    planner = Planner(system, NoGuess(system), codegen=False)
    X0 = system.parameters("validation", 16, seed=3)
    plans = planner.plan_batch(X0)
    assert all(p.converged and p.cold for p in plans)
    return system, planner, X0, np.array([p.z for p in plans])


def test_shifting_a_plan_keeps_the_rest_of_it(optimal):
    system, _, X0, Z = optimal
    same = shift_reference(system, Z, 0.0, X0)
    np.testing.assert_allclose(same, Z, atol=1e-12)
    X, U, tf = system.unpack(Z)
    h = tf / (system.n_knots - 1)
    # two intervals on: the knots from the third on, the controls from the third interval
    rest = shift_reference(system, Z, 2 * h, X[:, 2])
    Xr, Ur, tfr = system.unpack(rest)
    np.testing.assert_allclose(tfr, tf - 2 * h)
    np.testing.assert_allclose(Xr[:, 0], X[:, 2])
    np.testing.assert_allclose(Xr[:, -1], X[:, -1], atol=1e-12)
    np.testing.assert_allclose(Ur[:, 0], U[:, 2])
    np.testing.assert_allclose(Ur[:, -1], U[:, -1])


def test_replanning_without_a_perturbation_tracks_like_tvlqr(optimal):
    system, planner, X0, Z = optimal
    tvlqr = Tracker(system, settle_time=2.0)
    replanning = tvlqr.replace(replanner=planner, replan_every=0.5)
    a, b = tvlqr.rollout_batch(X0, Z), replanning.rollout_batch(X0, Z)
    assert a.n_success == b.n_success == len(X0)
    # the re-solves are the optimal plans' own rest (Bellman): the same final states
    np.testing.assert_allclose(b.final_state, a.final_state, atol=1e-5)
    assert (b.replans >= 1).all() and (b.plan_seconds > 0).all()
    np.testing.assert_array_equal(np.abs(b.horizon - a.horizon) <= 1, True)
    assert a.replans is None and "replanner" in b.settings and "replanner" not in a.settings
    assert tvlqr.settings() != replanning.settings()
    assert replanning.replace(replanner=None).settings() == tvlqr.settings()


def test_replanning_recovers_what_tvlqr_misses_in_weaker_actuators(optimal):
    system, planner, X0, Z = optimal
    _, weak = perturb(system, Tracker(system, settle_time=2.0), {"force_range": 0.55})
    a = weak.rollout_batch(X0, Z)
    b = weak.replace(replanner=planner, replan_every=0.5).rollout_batch(X0, Z)
    # the plans use the full torque: 55 % of it leaves TVLQR behind on some states
    assert a.n_success <= len(X0) - 2, a.reason
    assert b.n_success == len(X0), b.reason


def test_a_recorded_replanning_rollout_ends_as_the_unrecorded_one(optimal):
    system, planner, X0, Z = optimal
    _, heavy = perturb(system, Tracker(system, settle_time=2.0), {"mass": 1.5})
    tracker = heavy.replace(replanner=planner, replan_every=0.5)
    plain = tracker.rollout_batch(X0[:4], Z[:4])
    rec = tracker.rollout_batch(X0[:4], Z[:4], record=True)
    np.testing.assert_array_equal(rec.final_state, plain.final_state)
    np.testing.assert_array_equal(rec.replans, plain.replans)
    # each re-solve starts its reference at the state reached: after the first (25 periods of
    # 20 ms) the reference is the new plan from that state
    j = tracker.replan_periods
    np.testing.assert_allclose(rec.ref_states[:, j], rec.states[:, j], atol=1e-9)
    assert rec.states.shape[1] == rec.horizon.max() + 1


def test_replanning_settings_are_checked(optimal):
    system, planner, *_ = optimal
    with pytest.raises(ValueError, match="both a replanner and replan_every"):
        Tracker(system, replanner=planner)
    with pytest.raises(ValueError, match="replan_every must be a positive"):
        Tracker(system, replanner=planner, replan_every=0.0)
    with pytest.raises(ValueError, match="replan"):
        Tracker(system, replanner=object(), replan_every=0.5)


TINY = TINY_PENDULUM + """[[planners]]
id = "snn-polished"
model = "snn"
solver = "fatrop"
[[planners]]
id = "snn-replan"
model = "snn"
replan_every = 0.5
[[planners]]
id = "oracle-replan"
model = "oracle"
replan_every = 0.5
[[planners]]
id = "snn-memory"
model = "snn"
memory = true
[robustness]
models = ["snn-replan", "oracle-replan"]
families = ["force_range"]
grid = 1
draws = 1
"""


def _config(tmp_path, text=TINY):
    return write_config(tmp_path, text)


@pytest.mark.parametrize("old, new, message", [
    ('model = "snn"\nreplan_every', 'model = "nope"\nreplan_every', "model must name a"),
    ('id = "snn-polished"', 'id = "snn"', "already a row's"),
    ('replan_every = 0.5', 'replan_every = -1', "replan_every must be a positive"),
    ('replan_every = 0.5', 'replan_every = inf', "replan_every must be a positive"),
    ('replan_every = 0.5', 'candidates = 0', "candidates must be an integer >= 1"),
    ('solver = "fatrop"', 'solver = "snopt"', "solver must be one of ipopt, fatrop"),
    ('replan_every = 0.5', 'replan_every = 0.5\nreplan_iterations = 0',
     "replan_iterations must be an integer >= 1"),
    ('replan_every = 0.5', 'replan_evry = 0.5', "did you mean 'replan_every'"),
    ('models = ["snn-replan",', 'models = ["snn-other",', "no [[models]] row 'snn-other'"),
    ('memory = true', 'memory = 1', "memory must be true or false"),
    ('solver = "fatrop"', 'solver = "fatrop"\nmemory = true', "memory needs a model's guesses"),
    ('model = "oracle"', 'model = "oracle"\nmemory = true', "memory needs a model's guesses"),
])
def test_planner_rows_are_checked_when_loaded(tmp_path, old, new, message):
    from eval.config import ExperimentConfig
    from optimal_control.errors import TrajmoeError

    assert old in TINY
    with pytest.raises(TrajmoeError, match=message.replace("[", r"\[")) as err:
        ExperimentConfig.load(_config(tmp_path, TINY.replace(old, new)))
    assert "\n" not in str(err.value)


def test_planner_rows_in_an_experiment_and_a_study(tmp_path):
    """Planner rows are rows of the table (polished plans closer to the exact solutions than
    the model's guesses), logged to the .rrd, cached, and studied under perturbations."""
    import time

    import rerun as rr

    from eval.config import ExperimentConfig
    from eval.experiment import run_experiment
    from eval.robustness import run_robustness

    cfg = ExperimentConfig.load(_config(tmp_path))
    out = tmp_path / "run"
    rows = {r["id"]: r for r in run_experiment(cfg, out, quiet=True).rows}
    assert list(rows) == ["snn", "snn-polished", "snn-replan", "oracle-replan", "snn-memory"]
    snn, polished, replan = rows["snn"], rows["snn-polished"], rows["snn-replan"]
    # the oracle's row re-solves the exact solutions from the rest of each plan alone
    oracle = rows["oracle-replan"]
    assert oracle["validation_error"] == 0.0 and oracle["planner"]["model"] == "oracle"
    assert oracle["success"] == oracle["oracle_success"] == 12
    assert oracle["planner"]["re_solves_per_rollout"] > 1
    # the polish lands on optima (some of another class than the exact one): nearer the
    # exact solutions than a 20-epoch network's guesses
    assert polished["validation_error"] < 0.5 * snn["validation_error"]
    assert polished["success"] >= snn["success"] and polished["n"] == 12
    assert replan["planner"]["re_solves_per_rollout"] > 1
    assert polished["planner"]["re_solves_per_rollout"] == 0
    assert (polished["planner"]["solver"], replan["planner"]["solver"]) == ("fatrop", "ipopt")
    assert replan["planner"]["plan_ms_per_control_step"] > 0
    # polished from a multiplier memory of the training set: near the optima too
    memory = rows["snn-memory"]
    assert memory["planner"]["memory"] and not polished["planner"]["memory"]
    assert memory["validation_error"] < 0.5 * snn["validation_error"]
    assert memory["success"] >= snn["success"]
    md = (out / "pendulum.md").read_text()
    assert "## Planners" in md and "| snn-replan | snn | 1 | 0.5 s |" in md
    assert "| snn-memory | snn, multiplier memory | 1 | — |" in md
    reader = rr.chunk.RrdReader(str(out / "pendulum_rollouts.rrd"))
    logged = {c.entity_path.split("/")[2] for c in reader.store().stream()
              if c.entity_path.endswith("/outcome")}
    assert {"snn", "snn-polished", "snn-replan"} <= logged
    texts = [str(c.to_record_batch().to_pylist()[0]) for c in reader.store().stream()
             if c.entity_path.endswith("/outcome") and "/snn-replan/" in c.entity_path]
    assert texts and all("re-solved" in t for t in texts)  # the replays replanned too

    report = run_robustness(cfg, out, quiet=True)
    assert report["sources"] == ["oracle", "snn-replan", "oracle-replan"]
    assert report["splits"]["oracle-replan"]["nominal"]["success"] == 12
    nominal = report["splits"]["snn-replan"]["nominal"]
    assert (nominal["success"], nominal["n"]) == (replan["success"], 12)
    assert report["splits"]["snn-replan"]["extreme"]["n"] == 12
    t0 = time.perf_counter()
    again = run_experiment(cfg, out, quiet=True)  # every rollout and plan from the cache
    assert time.perf_counter() - t0 < 30
    assert {r["id"]: r["success"] for r in again.rows} == {k: r["success"]
                                                          for k, r in rows.items()}
