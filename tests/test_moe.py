"""Tests of the moe package on a synthetic discontinuous map (fast: small nets, few epochs)."""

from __future__ import annotations

import copy
import json
import math
import pickle
import threading

import numpy as np
import pytest
import torch
from sklearn.base import clone

import moe
from moe import SNN, ModelFileError, MoE, MoEError, NotFittedError
from moe import clustering as clustering_module
from moe import fast as fast_module
from moe.scaling import Standardizer
from moe.training import EpochReport

FAST = {"max_epochs": 12, "patience": 5}
ALL_PATHS = [
    ("custom", "none"),
    ("kmeans", "none"),
    ("pca-kmeans", "none"),
    ("random", "none"),
    ("custom", "argmax"),
    ("custom", "softmax"),
]


def jump_map(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """p in [-1, 1]; z jumps at p = 0 in three of its four dimensions. Returns P, Z, labels."""
    p = np.random.default_rng(seed).uniform(-1, 1, size=(n, 1))
    side = np.where(p[:, 0] >= 0, 1.0, -1.0)
    Z = np.column_stack([side + p[:, 0], np.cos(2 * p[:, 0]), 0.5 * side + p[:, 0] ** 2, side])
    return p, Z, (side > 0).astype(int)


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return jump_map(400, seed=0)


@pytest.fixture(scope="module")
def snn(data) -> SNN:
    P, Z, _ = data
    return SNN((40,), max_epochs=150, patience=30, random_state=0).fit(P, Z)


@pytest.fixture(scope="module")
def mixture(data) -> MoE:
    P, Z, labels = data
    model = MoE(2, classifier_hidden=(20,), regressor_hidden=(20,), max_epochs=150, patience=30)
    return model.set_params(random_state=0).fit(P, Z, labels)


def fit_path(clustering: str, retrain: str, data, seed: int = 3) -> MoE:
    P, Z, labels = data
    model = MoE(2, clustering=clustering, retrain=retrain, random_state=seed, **FAST)
    return model.fit(P, Z, labels if clustering == "custom" else None)


def assert_agrees(single: np.ndarray, batch: np.ndarray) -> None:
    """The fast path equals the batch path up to floating-point rounding."""
    np.testing.assert_allclose(single, batch, rtol=1e-10, atol=1e-12)


# --- learning ----------------------------------------------------------------------------


def test_moe_error_next_to_the_jump_is_far_below_the_snn_error(snn, mixture):
    P, Z, _ = jump_map(2000, seed=1)
    near = (np.abs(P[:, 0]) > 0.01) & (np.abs(P[:, 0]) < 0.1)
    snn_error = np.abs(snn.predict(P) - Z)[near].mean()
    moe_error = np.abs(mixture.predict(P) - Z)[near].mean()
    assert moe_error < 0.25 * snn_error, (moe_error, snn_error)
    assert mixture.classifier_accuracy_ > 0.95


def test_kmeans_on_standardised_trajectories_finds_the_jump(data):
    _, Z, labels = data
    found = clustering_module.cluster_trajectories(Z, "kmeans", 2, seed=0)
    agreement = np.mean(found == labels)
    assert max(agreement, 1 - agreement) == 1.0


def test_pca_kmeans_switches_to_minibatch_above_the_threshold(data, monkeypatch):
    _, Z, labels = data
    monkeypatch.setattr(clustering_module, "MINIBATCH_ABOVE", 100)
    found = clustering_module.cluster_trajectories(Z, "pca-kmeans", 2, seed=0)
    again = clustering_module.cluster_trajectories(Z, "pca-kmeans", 2, seed=0)
    np.testing.assert_array_equal(found, again)
    agreement = np.mean(found == labels)
    assert max(agreement, 1 - agreement) > 0.95


@pytest.mark.parametrize(("clustering", "retrain"), ALL_PATHS)
def test_every_clustering_and_retraining_runs_and_is_deterministic(data, clustering, retrain):
    P, Z, _ = data
    first, second = fit_path(clustering, retrain, data), fit_path(clustering, retrain, data)
    np.testing.assert_array_equal(first.predict(P), second.predict(P))
    np.testing.assert_array_equal(first.labels_, second.labels_)
    assert first.history_ == second.history_
    assert first.predict(P).shape == Z.shape
    assert first.labels_.shape == (len(P),)
    proba = first.predict_proba(P[:7])
    np.testing.assert_allclose(proba.sum(axis=1), 1.0)
    np.testing.assert_array_equal(first.predict_expert(P[:7]), proba.argmax(axis=1))
    stages = set(first.history_)
    if clustering == "random":
        assert stages == {"coupled"} and first.classifier_accuracy_ is None
    else:
        assert {"classifier", "regressor 1/2", "regressor 2/2"} <= stages
        assert 0.0 <= first.classifier_accuracy_ <= 1.0
    if retrain != "none":
        assert f"retrain {retrain}" in stages


def test_a_different_seed_gives_a_different_model(data):
    P, _, _ = data
    a, b = fit_path("custom", "none", data, seed=1), fit_path("custom", "none", data, seed=2)
    assert not np.array_equal(a.predict(P), b.predict(P))


def test_snn_is_deterministic_and_predict_one_matches_predict(data, snn):
    P, Z, _ = data
    again = SNN((40,), max_epochs=150, patience=30, random_state=0).fit(P, Z)
    np.testing.assert_array_equal(snn.predict(P), again.predict(P))
    assert_agrees(snn.predict_one(P[3]), snn.predict(P[3:4])[0])  # the fast path: rounding


def test_moe_predict_one_and_batches_agree(data, mixture):
    P, _, _ = data
    batch = mixture.predict(P)
    assert_agrees(mixture.predict_one(P[5]), mixture.predict(P[5:6])[0])  # fast path: rounding
    np.testing.assert_allclose(mixture.predict(P[5:6])[0], batch[5], rtol=1e-12, atol=1e-12)


def test_prediction_matches_the_torch_networks(data, mixture):
    P, _, _ = data
    with torch.inference_mode():
        x = torch.as_tensor(P, dtype=torch.float32)
        expert = mixture.classifier_(x).argmax(1).numpy()
        outputs = torch.stack([r(x) for r in mixture.regressors_], 1).numpy()
    np.testing.assert_array_equal(mixture.predict_expert(P), expert)
    np.testing.assert_allclose(mixture.predict(P), outputs[np.arange(len(P)), expert], atol=1e-4)


def test_scaled_regressor_widths_follow_the_authors_rule(data):
    assert moe.regressor_widths("scaled:600", [0.5, 1 / 6, 0.01]) == [(300,), (100,), (20,)]
    assert moe.regressor_widths((20, 10), [0.5, 0.5]) == [(20, 10), (20, 10)]
    P, Z, labels = data
    model = MoE(2, regressor_hidden="scaled:100", random_state=0, **FAST).fit(P, Z, labels)
    shares = np.bincount(labels) / len(labels)
    assert [r.sizes[1] for r in model.regressors_] == [max(int(s * 100), 20) for s in shares]


def test_two_layer_regressor_widths_follow_the_authors_vehicle_rule():
    # n**2 + (4 + 149) n = share * 70600: all the data gives the reference (200, 200) network
    widths = moe.regressor_widths("scaled2:70600", [1.0, 1 / 6, 0.001], 4, 149)
    assert widths == [(200, 200), (56, 56), (20, 20)]


def test_the_coupled_moe_predicts_with_the_blend_it_was_trained_on(data):
    P, _, _ = data
    blended = fit_path("random", "none", data)
    with torch.inference_mode():
        x = torch.as_tensor(P, dtype=torch.float32)
        weights = torch.softmax(blended.classifier_(x) / blended.eps, 1).numpy()
        outputs = torch.stack([r(x) for r in blended.regressors_], 1).numpy()
    np.testing.assert_allclose(blended.predict(P), (weights[..., None] * outputs).sum(1),
                               atol=1e-4)
    argmax = clone(blended).set_params(prediction="argmax").fit(P, data[1])
    expert = argmax.predict_expert(P)
    np.testing.assert_allclose(argmax.predict(P), outputs[np.arange(len(P)), expert], atol=1e-4)
    custom = fit_path("custom", "none", data)
    soft = clone(custom).set_params(prediction="blend").fit(P, data[1], data[2])
    assert not np.allclose(soft.predict(P), custom.predict(P))  # same nets, other prediction


def test_joint_expert_training_matches_one_by_one(data):
    """Experts of different sizes and widths, trained in one batched loop: the same epochs,
    early stops and predictions as one by one (up to float rounding)."""
    P, Z, _ = data
    params = dict(clustering="kmeans", regressor_hidden="scaled:200", max_epochs=60,
                  patience=5, tol=0.05, random_state=3)
    alone = MoE(3, **params).fit(P, Z)
    joint = MoE(3, joint_experts=True, **params).fit(P, Z)
    widths = {tuple(r.sizes) for r in joint.regressors_}
    assert len(widths) > 1 and len(set(np.bincount(joint.labels_))) > 1
    assert {k: len(v) for k, v in joint.history_.items()} == {
        k: len(v) for k, v in alone.history_.items()}
    assert any(len(v) < 60 for k, v in joint.history_.items() if k.startswith("regressor"))
    for a, b in zip(alone.regressors_, joint.regressors_, strict=True):
        assert a.sizes == b.sizes
    np.testing.assert_allclose(joint.predict(P), alone.predict(P), atol=1e-4)


def test_progress_reports_every_epoch_and_fit_leaves_torch_state_alone(data):
    P, Z, labels = data
    reports: list[EpochReport] = []
    threads = torch.get_num_threads()
    torch.manual_seed(123)
    expected_next = torch.rand(1)
    torch.manual_seed(123)
    model = MoE(2, random_state=0, n_threads=1, verbose=True, **FAST)
    model.fit(P, Z, labels, progress=reports.append)
    assert torch.rand(1) == expected_next
    assert torch.get_num_threads() == threads
    assert [r.stage for r in reports if r.done] == ["classifier", "regressor 1/2", "regressor 2/2"]
    classifier = [r for r in reports if r.stage == "classifier"]
    assert [r.epoch for r in classifier] == list(range(1, len(classifier) + 1))
    assert all(r.val_accuracy is not None for r in classifier)
    assert len(model.history_["classifier"]) == len(classifier)


def test_estimators_follow_the_scikit_learn_contract():
    model = MoE(4, clustering="kmeans", regressor_hidden="scaled:200", random_state=7)
    assert clone(model).get_params() == model.get_params()
    assert not any(name.endswith("_") for name in vars(model))  # __init__ only stores
    assert "n_features_in_" not in vars(SNN())


def test_nearly_constant_dimensions_are_left_unscaled():
    X = np.column_stack([np.linspace(0, 1, 11), np.full(11, 5.0) + 1e-5 * np.arange(11)])
    scaler = Standardizer.fit(X)
    assert scaler.scale[1] == 1.0 and scaler.scale[0] == pytest.approx(X[:, 0].std())


# --- one-query fast path -------------------------------------------------------------------


@pytest.mark.parametrize(("clustering", "retrain"), ALL_PATHS)
def test_fast_path_agrees_with_predict_for_every_clustering(data, clustering, retrain):
    P, _, _ = data
    model = fit_path(clustering, retrain, data)
    batch, fast = model.predict(P), model.fast_predictor()
    one = np.array([model.predict_one(p) for p in P])
    assert_agrees(one, batch)
    np.testing.assert_array_equal(np.array([fast(p) for p in P]), one)  # same arithmetic
    assert one.dtype == np.float64 and one.shape == batch.shape


@pytest.mark.parametrize(
    "model",
    [
        SNN((40,), random_state=1, **FAST),
        SNN((12, 9, 7), random_state=1, **FAST),  # deep
        SNN((), random_state=1, **FAST),  # no hidden layer
        SNN((300, 40), random_state=1, **FAST),  # wide: not doubled
        MoE(2, classifier_hidden=(6, 5), regressor_hidden=(7, 4), random_state=1, **FAST),
        MoE(2, classifier_hidden=(), regressor_hidden=(), random_state=1, **FAST),
        MoE(3, classifier_hidden=(600,), regressor_hidden=(300,), random_state=1, **FAST),
        MoE(1, random_state=1, **FAST),
        MoE(3, classifier_hidden=(6, 5), regressor_hidden=(7, 4), prediction="blend",
            random_state=1, **FAST),
    ],
    ids=[
        "snn",
        "snn-deep",
        "snn-linear",
        "snn-wide",
        "moe-deep",
        "moe-linear",
        "moe-wide",
        "moe-1",
        "moe-blend-deep",
    ],
)
def test_fast_path_agrees_with_predict_for_any_architecture(data, model):
    P, Z, labels = data
    P2 = np.column_stack([P, P**2, np.sin(3 * P)])  # 3 features
    if isinstance(model, MoE):
        ranks = np.argsort(np.argsort(P[:, 0]))
        model.fit(P2, Z, ranks * model.n_experts // len(P))  # k groups along p
    else:
        model.fit(P2, Z)
    batch, fast = model.predict(P2), model.fast_predictor()
    assert_agrees(np.array([model.predict_one(p) for p in P2]), batch)
    assert_agrees(np.array([fast(p) for p in P2]), batch)


@pytest.mark.parametrize("double", [True, False])
def test_both_activation_layouts_agree_with_predict(data, mixture, snn, double):
    P, _, _ = data
    for networks, gate, model in (
        (mixture._frozen_experts, mixture._frozen_gate, mixture),
        ([snn._frozen], None, snn),
    ):
        f = fast_module.build_predictor(networks, gate=gate, checked=False, double=double)
        assert_agrees(np.array([f(p) for p in P]), model.predict(P))


def test_predict_one_validates_its_input(mixture, snn):
    for model in (mixture, snn):
        reference = model.predict_one(np.array([0.25]))
        for p in (
            [0.25],
            (0.25,),
            np.array([0.25], dtype=np.float32),
            np.array([[0.25, 9.0]])[0, ::2],
        ):
            assert_agrees(model.predict_one(p), reference)
        assert_agrees(model.predict_one(np.array([1])), model.predict(np.ones((1, 1)))[0])
        for bad in (np.zeros((1, 1)), np.zeros(2), np.float64(0.3), 0.3, []):
            with pytest.raises(MoEError, match=r"p must be a 1-D array of shape \(n_features,\)"):
                model.predict_one(bad)
        for bad in (np.nan, np.inf, -np.inf):
            with pytest.raises(MoEError, match="p contains NaN or infinity"):
                model.predict_one(np.array([bad]))
            with pytest.raises(MoEError, match="p contains NaN or infinity"):
                model.predict_one([bad])
        with pytest.raises(MoEError, match="p must be a numeric array"):
            model.predict_one(["a"])
        huge = np.array([1e308])  # finite: passes the check (its sum test then the full one)
        with np.errstate(over="ignore", invalid="ignore"):
            assert model.predict_one(huge).shape == (model.n_outputs_,)


def test_predict_one_checks_nan_and_inf_in_every_position(data):
    P, Z, labels = data
    P3 = np.column_stack([P, -P, P**2])
    model = MoE(2, random_state=0, **FAST).fit(P3, Z, labels)
    for i in range(3):
        for bad in (np.nan, np.inf, -np.inf):
            p = P3[0].copy()
            p[i] = bad
            with pytest.raises(MoEError, match="p contains NaN or infinity"):
                model.predict_one(p)
    p = np.array([1e308, 1e308, 0.0])  # the sum overflows, the values are finite
    with np.errstate(over="ignore", invalid="ignore"):
        np.testing.assert_array_equal(model.predict_one(p), model.fast_predictor()(p))


def test_fast_predictor_before_fit_and_returned_arrays_are_fresh(data, mixture):
    for model in (MoE(), SNN()):
        for method in ("predict_one", "fast_predictor"):
            with pytest.raises(NotFittedError, match=f"before using '{method}'"):
                getattr(model, method)(*([np.zeros(1)] if method == "predict_one" else []))
    P, _, _ = data
    f, g = mixture.fast_predictor(), mixture.fast_predictor()
    first = f(P[0])
    kept = first.copy()
    first[:] = 123.0  # the caller owns the returned array
    np.testing.assert_array_equal(f(P[0]), kept)
    np.testing.assert_array_equal(mixture.predict_one(P[0]), kept)
    for p, q in zip(P[:20], P[-20:], strict=True):  # closures have their own buffers
        a, b = f(p), g(q)
        np.testing.assert_array_equal(a, mixture.predict_one(p))
        np.testing.assert_array_equal(b, mixture.predict_one(q))


def test_predict_one_is_thread_safe(data, mixture):
    P, _, _ = data
    expected = np.array([mixture.predict_one(p) for p in P])
    errors = []

    def work(offset: int) -> None:
        for r in range(3):
            for i in range(len(P)):
                j = (i * 7 + offset + r) % len(P)
                if not np.array_equal(mixture.predict_one(P[j]), expected[j]):
                    errors.append(j)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


@pytest.mark.parametrize("which", ["snn", "mixture"])
def test_fast_path_is_rebuilt_on_load_pickle_and_copy(which, request, data, tmp_path):
    model = request.getfixturevalue(which)
    P, _, _ = data
    one = np.array([model.predict_one(p) for p in P[:50]])
    model.save(tmp_path / "m")
    assert "_one" not in model.__getstate__()
    for other in (
        type(model).load(tmp_path / "m"),
        pickle.loads(pickle.dumps(model)),
        copy.deepcopy(model),
    ):
        assert other._one is not model._one
        np.testing.assert_array_equal(np.array([other.predict_one(p) for p in P[:50]]), one)
        np.testing.assert_array_equal(np.array([other.fast_predictor()(p) for p in P[:50]]), one)
        np.testing.assert_array_equal(other.predict(P), model.predict(P))


# --- persistence ---------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["snn", "mixture"])
def test_save_load_round_trips_predictions_bit_for_bit(which, request, data, tmp_path):
    model = request.getfixturevalue(which)
    P, _, _ = data
    path = tmp_path / "model"
    model.save(path, metadata={"manifest_sha256": "abc123"})
    loaded = type(model).load(path)
    assert type(loaded) is type(model)
    np.testing.assert_array_equal(loaded.predict(P), model.predict(P))
    assert loaded.get_params() == model.get_params()
    assert loaded.history_ == model.history_ and loaded.seed_ == model.seed_
    assert loaded.metadata_ == model.metadata_ == {"manifest_sha256": "abc123"}
    assert type(moe.load_model(path)) is type(model)
    document = json.loads((path / "model.json").read_text())
    assert {"numpy", "torch", "scikit-learn", "python"} <= set(document["versions"])
    model.save(tmp_path / "again")
    assert (tmp_path / "again" / "weights.bin").read_bytes() == (path / "weights.bin").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again", "model"]  # no temp dirs left


def test_loaded_moe_keeps_its_fitted_attributes(mixture, tmp_path):
    mixture.save(tmp_path / "m")
    loaded = MoE.load(tmp_path / "m")
    np.testing.assert_array_equal(loaded.labels_, mixture.labels_)
    assert loaded.classifier_accuracy_ == mixture.classifier_accuracy_
    assert [r.sizes for r in loaded.regressors_] == [r.sizes for r in mixture.regressors_]


def test_loading_the_wrong_kind_says_so(snn, tmp_path):
    snn.save(tmp_path / "snn")
    with pytest.raises(ModelFileError, match=r"holds a saved SNN, not a MoE; load it with SNN.lo"):
        MoE.load(tmp_path / "snn")


def test_corrupted_truncated_or_missing_files_are_clear_errors(snn, tmp_path):
    path = tmp_path / "m"
    snn.save(path)
    weights = path / "weights.bin"
    original = weights.read_bytes()

    flipped = bytearray(original)
    flipped[len(flipped) // 2] ^= 0xFF
    weights.write_bytes(bytes(flipped))
    with pytest.raises(ModelFileError, match="corrupted: its SHA-256 does not match"):
        SNN.load(path)

    weights.write_bytes(original[:-10])
    with pytest.raises(ModelFileError, match="truncated"):
        SNN.load(path)

    weights.unlink()
    with pytest.raises(ModelFileError, match="weights.bin is missing"):
        SNN.load(path)

    (path / "model.json").write_text('{"format": "trajmoe.moe", "format_v')
    with pytest.raises(ModelFileError, match="not valid JSON"):
        SNN.load(path)

    with pytest.raises(ModelFileError, match="no saved model at"):
        SNN.load(tmp_path / "nowhere")


def test_mismatched_architecture_is_a_clear_error(snn, tmp_path):
    path = tmp_path / "m"
    snn.save(path)
    document = json.loads((path / "model.json").read_text())
    document["architecture"]["network"] = [1, 41, 4]
    (path / "model.json").write_text(json.dumps(document))
    with pytest.raises(ModelFileError, match="model.json does not match weights.bin"):
        SNN.load(path)


def test_save_never_clobbers_without_permission(snn, tmp_path):
    path = tmp_path / "m"
    snn.save(path)
    with pytest.raises(ModelFileError, match="already exists; pass overwrite=True"):
        snn.save(path)
    snn.save(path, overwrite=True)
    other = tmp_path / "not_a_model"
    other.mkdir()
    with pytest.raises(ModelFileError, match="is not a saved model"):
        snn.save(other, overwrite=True)
    with pytest.raises(MoEError, match="not JSON-serialisable"):
        snn.save(tmp_path / "x", metadata={"bad": object()})
    assert not (tmp_path / "x").exists()


# --- bad input -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("P", "Z", "message"),
    [
        (
            np.zeros(3),
            np.zeros((3, 2)),
            r"P must be a 2-D .* \(n_samples, n_features\), got shape \(3,\)$",
        ),
        (np.zeros((3, 1)), np.zeros(3), r"Z must be a 2-D array of shape \(n_samples, n_outputs\)"),
        (np.zeros((4, 1)), np.zeros((3, 2)), "same number of samples; got 4 rows in P and 3"),
        (np.array([[0.0], [np.nan], [1.0]]), np.zeros((3, 2)), r"P contains NaN .* row 1"),
        (np.zeros((3, 1)), np.array([[0, 1], [2, np.inf], [0, 0]]), "Z contains NaN or infinity"),
        ([["a"], ["b"]], np.zeros((2, 2)), "P must be a numeric array"),
        (np.zeros((1, 1)), np.zeros((1, 2)), "at least 2 samples"),
    ],
)
def test_bad_arrays_are_rejected_with_the_argument_named(P, Z, message):
    for model, extra in ((SNN(), ()), (MoE(1, clustering="kmeans"), ())):
        with pytest.raises(MoEError, match=message):
            model.fit(P, Z, *extra)


@pytest.mark.parametrize(
    ("model", "labels", "message"),
    [
        (MoE(2), None, "clustering='custom' needs labels"),
        (MoE(2), np.r_[np.zeros(200), np.full(200, 2)], r"labels must be in \[0, 2\).*found 2"),
        (MoE(2), np.zeros(10), r"labels must be a 1-D array of shape \(n_samples,\) = \(400,\)"),
        (MoE(2), np.full(400, 0.5), "labels must be integers"),
        (MoE(2, clustering="kmeans"), np.zeros(400), "labels are only used with clustering="),
        (MoE(2), np.r_[np.zeros(399), 1], "every expert needs at least 2 samples.*expert 1: 1"),
        (MoE(500, clustering="kmeans"), None, "n_experts=500 is larger than the number of samples"),
    ],
)
def test_bad_labels_and_expert_counts_are_rejected(data, model, labels, message):
    P, Z, _ = data
    with pytest.raises(MoEError, match=message):
        model.fit(P, Z, labels)


@pytest.mark.parametrize(
    ("model", "message"),
    [
        (MoE(0), r"The 'n_experts' parameter of MoE must be an int in the range \[1, inf\). Got 0"),
        (MoE(clustering="dbscan"), "The 'clustering' parameter of MoE must be a str among"),
        (MoE(regressor_hidden="scaled:x"), "'regressor_hidden' parameter of MoE must be a tuple"),
        (MoE(classifier_hidden=(50, 0)), "'classifier_hidden' parameter of MoE"),
        (MoE(retrain="both"), "The 'retrain' parameter"),
        (MoE(eps=0.0), "The 'eps' parameter"),
        (MoE(prediction="mean"), "The 'prediction' parameter of MoE must be a str among"),
        (MoE(clustering="random", retrain="argmax"), "clustering='random' trains gate and"),
        (SNN(lr=0), r"The 'lr' parameter of SNN must be a float in the range \(0, inf\). Got 0"),
        (SNN(batch_size=0), "The 'batch_size' parameter of SNN must be 'auto' or an int"),
        (SNN(random_state=-1), "The 'random_state' parameter"),
        (SNN(validation_fraction=1.0), "The 'validation_fraction' parameter"),
        (SNN(hidden=300), "The 'hidden' parameter of SNN must be a tuple of positive ints"),
    ],
)
def test_bad_parameters_are_reported_at_fit(data, model, message):
    P, Z, labels = data
    with pytest.raises(MoEError, match=message):
        model.fit(P, Z, labels) if isinstance(model, MoE) else model.fit(P, Z)


def test_cosine_schedule_decays_the_rate_from_lr_to_zero_over_the_budget(data):
    P, Z, labels = data
    reports = []
    kw = dict(max_epochs=12, patience=100, lr=4e-3, random_state=0)
    MoE(2, classifier_hidden=(8,), regressor_hidden=(8,), lr_schedule="cosine", **kw).fit(
        P, Z, labels, progress=reports.append)
    for stage in ("classifier", "regressor 1/2", "regressor 2/2"):
        lrs = [r.lr for r in reports if r.stage == stage]
        expected = [2e-3 * (1 + math.cos(math.pi * e / 12)) for e in range(12)]
        np.testing.assert_allclose(lrs, expected, rtol=1e-12, atol=1e-15)
    constant = []
    SNN((8,), **kw).fit(P, Z, progress=constant.append)
    assert {r.lr for r in constant} == {4e-3}
    with pytest.raises(MoEError, match="The 'lr_schedule' parameter of SNN must be a str among"):
        SNN(lr_schedule="step").fit(P, Z)


def test_predict_before_fit_and_on_wrong_shapes(mixture, snn):
    for method in ("predict", "predict_expert", "predict_proba"):
        with pytest.raises(NotFittedError, match=f"not fitted yet.*before using '{method}'"):
            getattr(MoE(), method)(np.zeros((1, 1)))
    with pytest.raises(NotFittedError):
        SNN().predict_one(np.zeros(1))
    with pytest.raises(ValueError, match="not fitted"):  # callers may catch ValueError
        SNN().save("unused")
    with pytest.raises(MoEError, match="P has 2 features per sample, but this MoE was fitted wi"):
        mixture.predict(np.zeros((3, 2)))
    with pytest.raises(MoEError, match=r"p must be a 1-D array of shape \(n_features,\) = \(1,\)"):
        snn.predict_one(np.zeros((1, 1)))
    with pytest.raises(MoEError, match="p contains NaN"):
        mixture.predict_one(np.array([np.nan]))
    assert mixture.predict(np.zeros((0, 1))).shape == (0, 4)
