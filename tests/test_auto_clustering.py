"""clustering="auto": groups of continuous solutions found from P and Z (synthetic maps with
known jumps; fast)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from moe import MoE, MoEError, load_model
from moe.clustering import GroupReport, find_continuous_groups

T = np.linspace(0, 1, 30)


def grid(n1: int = 40, n2: int = 30) -> np.ndarray:
    a, b = np.meshgrid(np.linspace(-1, 1, n1), np.linspace(-1, 1, n2))
    return np.column_stack([a.ravel(), b.ravel()])


def uniform(n: int = 1500, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 2))


def trajectories(P: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """A smooth map from P to 30-point curves, plus ``offset * t`` (a jump where it jumps)."""
    smooth = np.sin(2 * np.outer(P[:, 0], T)) + np.cos(3 * np.outer(P[:, 1], T))
    return smooth + offset[:, None] * T


def step(P):
    return (P[:, 0] > 0.1).astype(int)


def circle(P):
    return (np.hypot(P[:, 0] - 0.2, P[:, 1]) < 0.5).astype(int)


def nested(P):
    r = np.hypot(P[:, 0] - 0.2, P[:, 1])
    return (r < 0.5).astype(int) + (r < 0.25)


def steep(P, height: float = 3.0, steepness: float = 2.0):
    """A continuous offset rising by ``2 * height`` over a band around x = 0.1."""
    return height * np.tanh(steepness * (P[:, 0] - 0.1))


@pytest.mark.parametrize(
    ("points", "truth", "jump"),
    [
        (grid, step, 3.0),
        (uniform, step, 3.0),
        (grid, step, 0.7),  # a small jump
        (grid, circle, 3.0),
        (uniform, circle, 3.0),
        (grid, nested, 2.0),
    ],
    ids=["step-grid", "step-uniform", "small-step-grid", "circle-grid", "circle-uniform",
         "nested-grid"],
)
def test_recovers_known_jumps(points, truth, jump):
    P = points()
    true = truth(P)
    check_recovered(P, true, trajectories(P, jump * true))


def test_small_jump_on_a_steep_slope():
    """A unit step where the map also rises steeply (slope 8 there, 0 at the edges): the scale of
    the samples along the step is that of the slope, so the step is seen only against the
    flatter samples two hops away (missed when the scale came from one hop)."""
    P = grid()
    true = step(P)
    check_recovered(P, true, trajectories(P, 1.0 * true + steep(P, 2.0, 4.0)))


def six_dimensional(n: int = 4000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Uniform samples of [-1, 1]^6 and a smooth map of all six to 30-point curves: the
    quadrotor's sparsity (the 10 nearest neighbours of a sample lie ~0.8 standard deviations
    apart, wider than the narrow band below)."""
    P = np.random.default_rng(seed).uniform(-1, 1, size=(n, 6))
    smooth = (np.sin(2 * np.outer(P[:, 0], T)) + np.cos(3 * np.outer(P[:, 1], T))
              + np.outer(P[:, 2] * P[:, 3], T) + np.sin(np.outer(P[:, 4] + P[:, 5], T)))
    return P, smooth


@pytest.mark.parametrize("seed", [0, 1])
def test_narrow_band_in_six_dimensions(seed):
    """Three classes along p0, the middle one a band 15 % of the box wide (like the
    quadrotor's narrow classes), each offset by a jump of 3 t."""
    P, smooth = six_dimensional(seed=seed)
    true = (P[:, 0] > -0.15).astype(int) + (P[:, 0] > 0.15)
    labels, report = find_continuous_groups(P, smooth + 3.0 * true[:, None] * T)
    assert report.n_groups == 3, report.summary(labels, true)
    assert adjusted_rand_score(true, labels) >= 0.9, report.summary(labels, true)


def test_continuous_map_in_six_dimensions_gives_one_group():
    P, smooth = six_dimensional()
    labels, report = find_continuous_groups(P, smooth + 3.0 * np.tanh(2 * P[:, :1]) * T)
    assert report.n_groups == 1, report.summary()


def check_recovered(P, true, Z):
    labels, report = find_continuous_groups(P, Z)
    assert report.n_groups == true.max() + 1, report.summary(labels, true)
    assert adjusted_rand_score(true, labels) >= 0.95, report.summary(labels, true)
    assert report.sizes == np.bincount(labels).tolist()
    assert report.kept_apart and min(k["statistic"] for k in report.kept_apart) >= report.threshold


@pytest.mark.parametrize("steepness", [2.0, 4.0])
@pytest.mark.parametrize("points", [grid, uniform])
def test_continuous_map_gives_one_group(points, steepness):
    P = points()
    labels, report = find_continuous_groups(P, trajectories(P, steep(P, 3.0, steepness)))
    assert report.n_groups == 1 and (labels == 0).all()


def test_deterministic_and_independent_of_sample_order():
    P = uniform(800, seed=1)
    Z = trajectories(P, 3.0 * nested(P))
    first, report = find_continuous_groups(P, Z)
    again, report_again = find_continuous_groups(P, Z)
    np.testing.assert_array_equal(first, again)
    assert {**report.to_dict(), "seconds": 0} == {**report_again.to_dict(), "seconds": 0}
    perm = np.random.default_rng(0).permutation(len(P))
    shuffled, _ = find_continuous_groups(P[perm], Z[perm])
    assert adjusted_rand_score(first[perm], shuffled) == 1.0


def test_borders_kept_apart_name_the_groups_of_the_labels():
    """Three strips along p0: the borders kept apart are left-middle and middle-right, in the
    numbering of the returned labels, also where the first sample of a group lies on a border
    (it joins its group after the groups are numbered inside)."""
    P = grid()
    true = (P[:, 0] > -0.3).astype(int) + (P[:, 0] > 0.3)
    edge = np.flatnonzero(true == 2)[np.argmin(P[true == 2, 0])]
    order = np.r_[0, edge, np.delete(np.arange(1, len(P)), edge - 1)]
    P, true = P[order], true[order]
    labels, report = find_continuous_groups(P, trajectories(P, 3.0 * true))
    group = [int(np.bincount(labels[true == t]).argmax()) for t in range(3)]
    assert group[2] == 1  # the first sample after the first is the right strip's
    assert [k["groups"] for k in report.kept_apart] == sorted(
        sorted((group[t], group[t + 1])) for t in range(2)), report.summary(labels, true)


def test_duplicated_parameters_and_constant_solutions():
    P = np.repeat(grid(10, 10), 2, axis=0)  # every point twice
    labels, report = find_continuous_groups(P, np.zeros((len(P), 3)))
    assert report.n_groups == 1 and (labels == 0).all()



@pytest.mark.parametrize(
    ("P", "Z", "kwargs", "message"),
    [
        (np.zeros((1, 2)), np.zeros((1, 3)), {}, "needs at least 2 samples, got 1"),
        (np.zeros((5, 2)), np.zeros((4, 3)), {}, "same number of samples; got 5 and 4"),
        (np.full((5, 2), np.nan), np.zeros((5, 3)), {}, "P contains NaN or infinity"),
        (np.zeros(5), np.zeros((5, 3)), {}, "P must be a 2-D array"),
        (np.zeros((5, 2)), np.zeros((5, 3)), {"n_neighbors": 0}, "n_neighbors must be an int"),
        (np.zeros((5, 2)), np.zeros((5, 3)), {"min_group_fraction": 1.5}, "min_group_fraction"),
        (np.zeros((5, 2)), np.zeros((5, 3)), {"threshold": 0}, "threshold must be a number > 0"),
    ],
)
def test_bad_input_is_refused_clearly(P, Z, kwargs, message):
    with pytest.raises(MoEError, match=message):
        find_continuous_groups(P, Z, **kwargs)


def test_summary_has_the_contingency_table():
    P = grid()
    true = step(P)
    labels, report = find_continuous_groups(P, trajectories(P, 3.0 * true))
    text = report.summary(labels, true, reference_name="label")
    assert "2 groups" in text and "| group | size | label 0 | label 1 |" in text
    for g in range(2):
        row = [int((labels == g).sum())] + [int(((labels == g) & (true == c)).sum())
                                            for c in range(2)]
        assert f"| {g} | " + " | ".join(map(str, row)) + " |" in text
    assert GroupReport(**json.loads(json.dumps(report.to_dict()))) == report


FAST = {"classifier_hidden": (20,), "regressor_hidden": (20,), "max_epochs": 15, "patience": 5}


@pytest.fixture(scope="module")
def auto_moe():
    P = grid()
    Z = trajectories(P, 2.0 * nested(P))
    return MoE(7, clustering="auto", random_state=0, **FAST).fit(P, Z), P, Z


def test_moe_auto_finds_its_number_of_experts(auto_moe):
    model, P, Z = auto_moe
    assert model.n_experts_ == 3 == model.clustering_report_.n_groups  # n_experts=7 ignored
    assert len(model.regressors_) == 3
    assert adjusted_rand_score(nested(P), model.labels_) >= 0.95
    assert model.predict_proba(P[:4]).shape == (4, 3)
    assert model.predict(P).shape == Z.shape
    np.testing.assert_allclose(model.predict_one(P[5]), model.predict(P[5:6])[0], atol=1e-9)
    np.testing.assert_allclose(model.fast_predictor()(P[7]), model.predict(P[7:8])[0],
                               atol=1e-9)


def test_moe_auto_is_deterministic_for_a_seed(auto_moe):
    model, P, Z = auto_moe
    again = MoE(7, clustering="auto", random_state=0, **FAST).fit(P, Z)
    np.testing.assert_array_equal(again.predict(P), model.predict(P))


def test_moe_auto_save_load_round_trip(auto_moe, tmp_path):
    model, P, _ = auto_moe
    model.save(tmp_path / "m")
    loaded = load_model(tmp_path / "m")
    assert loaded.n_experts_ == 3 and loaded.clustering == "auto"
    assert isinstance(loaded.clustering_report_, GroupReport)
    assert loaded.clustering_report_ == model.clustering_report_
    np.testing.assert_array_equal(loaded.labels_, model.labels_)
    np.testing.assert_array_equal(loaded.predict(P), model.predict(P))
    np.testing.assert_array_equal(loaded.predict_one(P[3]), model.predict_one(P[3]))


def test_model_saved_without_a_clustering_report_still_loads(tmp_path):
    """Models saved before "auto" existed have no clustering_report_ in model.json."""
    P = grid(12, 10)
    labels = step(P)
    model = MoE(2, random_state=0, **FAST).fit(P, trajectories(P, 3.0 * labels), labels)
    model.save(tmp_path / "m")
    doc_path = tmp_path / "m" / "model.json"
    doc = json.loads(doc_path.read_text())
    del doc["attributes"]["clustering_report_"]
    doc_path.write_text(json.dumps(doc))
    loaded = MoE.load(tmp_path / "m")
    assert loaded.clustering_report_ is None and loaded.n_experts_ == 2
    np.testing.assert_array_equal(loaded.predict(P), model.predict(P))


def test_model_with_a_report_of_an_earlier_auto_still_loads(auto_moe, tmp_path):
    """A report written by an earlier method of "auto" (other fields) is dropped on load; the
    groups (labels_) and predictions stay."""
    model, P, _ = auto_moe
    model.save(tmp_path / "m")
    doc_path = tmp_path / "m" / "model.json"
    doc = json.loads(doc_path.read_text())
    doc["attributes"]["clustering_report_"] = {"sizes": [1200], "n_jump_edges": 0}
    doc_path.write_text(json.dumps(doc))
    loaded = MoE.load(tmp_path / "m")
    assert loaded.clustering_report_ is None
    np.testing.assert_array_equal(loaded.labels_, model.labels_)
    np.testing.assert_array_equal(loaded.predict(P), model.predict(P))


def test_moe_auto_refuses_labels():
    P = grid(12, 10)
    labels = step(P)
    with pytest.raises(MoEError, match="labels are only used with clustering='custom'"):
        MoE(2, clustering="auto", **FAST).fit(P, trajectories(P, labels), labels)


def test_figure_of_the_found_groups(tmp_path):
    from eval.figures import found_groups

    P = grid()
    true = circle(P)
    labels, _ = find_continuous_groups(P, trajectories(P, 3.0 * true))
    path = found_groups(P, labels, tmp_path / "groups.png", xlabel="p0", ylabel="p1",
                        reference=true)
    assert path.stat().st_size > 10_000


def test_train_cli_refuses_k_with_auto(tmp_path, capsys):
    from eval.cli import main

    code = main(["train", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "m"),
                 "--clustering", "auto", "--k", "3"])
    assert code == 2 and "--k is not used with --clustering auto" in capsys.readouterr().err
