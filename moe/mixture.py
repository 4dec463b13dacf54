"""The mixture of experts: a classifier picks ONE regressor, which predicts the solution."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

import numpy as np
from sklearn.base import RegressorMixin

from moe.base import NetworkEstimator
from moe.clustering import GroupReport, cluster_trajectories, find_continuous_groups
from moe.errors import MoEError
from moe.fast import Predictor, build_predictor
from moe.networks import FrozenMLP, Mixture, ScaledMLP
from moe.scaling import Standardizer
from moe.training import ProgressFn, Trainer, holdout_mask
from moe.validation import (
    WIDTHS,
    Constraint,
    check_labels,
    check_query,
    check_training_pair,
    int_at_least,
    is_widths,
    one_of,
    positive_real,
)

CLUSTERINGS = ("custom", "auto", "kmeans", "pca-kmeans", "random")
RETRAINS = ("none", "argmax", "softmax")
PREDICTIONS = ("auto", "argmax", "blend")

#: Narrowest hidden layer of a ``"scaled:H"`` / ``"scaled2:W"`` regressor (authors' rule).
MIN_SCALED_WIDTH = 20
_SCALED = re.compile(r"(scaled2?):([1-9][0-9]*)")


def regressor_widths(
    spec: tuple[int, ...] | str, shares: Sequence[float], n_in: int = 0, n_out: int = 0
) -> list[tuple[int, ...]]:
    """Hidden widths of each regressor.

    Args:
        spec: A tuple of widths used by every regressor, or a rule of the authors' code
            (``gen_archi_fun``), ``share`` being the expert's fraction of the training samples:
            ``"scaled:H"``, one hidden layer of ``max(int(share * H), 20)`` units (their
            pendulum rule with H = 300; ``"scaled:600"`` gives 100 units to an expert holding a
            sixth of the data); ``"scaled2:W"``, two equal hidden layers of n units with
            ``n**2 + (n_in + n_out) * n = int(share * W)`` weights, at least 20 (their vehicle
            rule: W = 70600, the weights of a (4, 200, 200, 149) network).
        shares: Fraction of the samples in each expert's cluster.
        n_in, n_out: Input and output dimensions (used by ``"scaled2:W"``).

    Returns:
        One tuple of hidden widths per expert.
    """
    if isinstance(spec, str):
        rule, size = _SCALED.fullmatch(spec).groups()
        if rule == "scaled":
            return [(max(int(share * int(size)), MIN_SCALED_WIDTH),) for share in shares]
        widths = []
        for share in shares:
            b, c = n_in + n_out, int(share * int(size))
            n = max(int((-b + math.sqrt(b * b + 4 * c)) / 2), MIN_SCALED_WIDTH)
            widths.append((n, n))
        return widths
    return [tuple(spec)] * len(shares)


class MoE(RegressorMixin, NetworkEstimator):
    """Mixture of experts: a classifier picks ONE regressor, which predicts the solution.

    Training (paper §II-III):

    1. Cluster the samples: ``"custom"`` uses the ``labels`` passed to ``fit``; ``"auto"`` finds
       the groups inside which Z varies continuously with P, and their number, from P and Z
       (:func:`moe.clustering.find_continuous_groups`); ``"kmeans"`` runs k-means on
       standardised Z; ``"pca-kmeans"`` first keeps 90% of their variance by PCA
       (and uses MiniBatchKMeans above 10,000 samples); both keep the best of 3 initialisations.
    2. Train individually: the classifier (cross-entropy, early stopping on held-out accuracy),
       and each regressor on its own cluster only, with its own scalers (SmoothL1).
    3. Optionally retrain (``retrain``): ``"argmax"`` freezes the classifier and retrains the
       regressors through the argmax selection; ``"softmax"`` trains classifier and regressors
       through the ``softmax(logits / eps)`` blend. Either loss is SmoothL1 on Z standardised
       over all samples.

    ``clustering="random"`` instead trains gate and experts coupled from random initialisation
    through the softmax blend (temperature ``eps``); its experts share the global scalers.
    Prediction takes the argmax expert's output, except for ``"random"``, which predicts with
    the blend it was trained on (as the authors' code does; ``prediction`` overrides). The
    held-out split is stratified by cluster so every expert keeps samples to stop early with.
    Defaults: see :mod:`moe.base`.

    Args:
        n_experts: Number of experts r (clusters); ignored by ``"auto"``, which finds it
            (``n_experts_``).
        clustering: ``"custom"``, ``"auto"``, ``"kmeans"``, ``"pca-kmeans"`` or ``"random"``.
        classifier_hidden: Hidden widths of the classifier, e.g. ``(50,)`` or ``(500,)``.
        regressor_hidden: Hidden widths of every regressor, e.g. ``(20,)``; or ``"scaled:H"``
            / ``"scaled2:W"`` (see :func:`regressor_widths`; equal shares for ``"random"``).
        retrain: ``"none"``, ``"argmax"`` or ``"softmax"`` (not with ``"random"``).
        eps: Softmax temperature of ``retrain="softmax"`` and ``clustering="random"``.
        prediction: ``"argmax"`` (the chosen expert's output), ``"blend"`` (the
            ``softmax(logits / T)``-weighted sum of all experts, T as in
            :meth:`predict_proba`) or ``"auto"``: ``"blend"`` for ``"random"``, else
            ``"argmax"``.
        max_epochs: Epoch budget of every stage.
        batch_size: Minibatch size, or ``"auto"`` (about 32 batches per epoch, in [32, 1024]).
        lr: Adam learning rate (the peak one under ``lr_schedule="cosine"``).
        lr_schedule: ``"constant"`` or ``"cosine"`` (decaying to 0 over ``max_epochs``).
        joint_experts: Train the regressors together, one batched Adam step for all experts at
            a time (:meth:`~moe.training.Trainer.regressors_jointly`): per expert the same
            procedure as one by one, up to float rounding; it pays when the experts are many
            and small (the vehicle's k-means 40: 928 s against 1,224 s). Ignored by
            ``"random"`` (trained coupled).
        patience: Epochs without held-out progress before a stage stops.
        tol: Relative decrease of the best held-out loss that counts as progress.
        validation_fraction: Share of the samples held out for early stopping.
        n_threads: Torch threads during ``fit`` (the caller's setting is restored afterwards).
        random_state: Seed of clustering, split, initialisation and shuffles; ``None`` draws
            one (kept in ``seed_``).
        verbose: Show a tqdm progress bar per stage during ``fit``.

    Attributes:
        n_features_in_: Input dimension d.
        n_outputs_: Output dimension m.
        seed_: The seed actually used.
        n_experts_: Number of experts trained (``n_experts``, or the number ``"auto"`` found).
        clustering_report_: What ``"auto"`` found (a :class:`~moe.clustering.GroupReport`;
            ``summary()`` prints it), ``None`` for the other clusterings.
        labels_: Cluster of each training sample, shape ``(n_samples,)`` (for ``"random"``:
            the trained gate's argmax).
        classifier_: The gate, a :class:`~moe.networks.ScaledMLP` giving logits.
        regressors_: The experts, a list of :class:`~moe.networks.ScaledMLP`.
        classifier_accuracy_: Held-out accuracy of the final gate against ``labels_``
            (``None`` for ``"random"``, which has no target clusters).
        history_: Per-stage lists of per-epoch records, keyed ``"classifier"``,
            ``"regressor i/r"``, ``"retrain argmax"``, ``"retrain softmax"`` or ``"coupled"``.
    """

    _parameter_constraints = {
        **NetworkEstimator._parameter_constraints,
        "n_experts": int_at_least(1),
        "clustering": one_of(CLUSTERINGS),
        "classifier_hidden": WIDTHS,
        "regressor_hidden": Constraint(
            lambda v: is_widths(v) or (isinstance(v, str) and _SCALED.fullmatch(v) is not None),
            "a tuple of positive ints, or 'scaled:H' / 'scaled2:W' with an int >= 1",
        ),
        "retrain": one_of(RETRAINS),
        "eps": positive_real(),
        "prediction": one_of(PREDICTIONS),
        "joint_experts": Constraint(lambda v: isinstance(v, bool), "a bool"),
    }
    _json_attributes = (
        "n_features_in_",
        "n_outputs_",
        "seed_",
        "classifier_accuracy_",
        "history_",
        "clustering_report_",
    )
    _optional_json_attributes = ("clustering_report_",)
    _tuple_params = ("classifier_hidden", "regressor_hidden")

    def __init__(
        self,
        n_experts: int = 3,
        *,
        clustering: str = "custom",
        classifier_hidden: tuple[int, ...] = (50,),
        regressor_hidden: tuple[int, ...] | str = (20,),
        retrain: str = "none",
        eps: float = 1.0,
        prediction: str = "auto",
        max_epochs: int = 1000,
        batch_size: int | str = "auto",
        lr: float = 1e-3,
        lr_schedule: str = "constant",
        joint_experts: bool = False,
        patience: int = 50,
        tol: float = 1e-3,
        validation_fraction: float = 0.2,
        n_threads: int = 1,
        random_state: int | None = None,
        verbose: bool = False,
    ) -> None:
        self.n_experts = n_experts
        self.clustering = clustering
        self.classifier_hidden = classifier_hidden
        self.regressor_hidden = regressor_hidden
        self.retrain = retrain
        self.eps = eps
        self.prediction = prediction
        self.max_epochs = max_epochs
        self.batch_size = batch_size
        self.lr = lr
        self.lr_schedule = lr_schedule
        self.joint_experts = joint_experts
        self.patience = patience
        self.tol = tol
        self.validation_fraction = validation_fraction
        self.n_threads = n_threads
        self.random_state = random_state
        self.verbose = verbose

    def _check_params(self) -> None:
        super()._check_params()
        if self.clustering == "random" and self.retrain != "none":
            raise MoEError(
                f"retrain={self.retrain!r} needs individually trained experts, but "
                "clustering='random' trains gate and experts coupled already; use retrain='none'"
            )

    def fit(self, P: Any, Z: Any, labels: Any = None, *, progress: ProgressFn | None = None) -> MoE:
        """Cluster, train the classifier and the regressors, and optionally retrain.

        Args:
            P: Problem parameters, shape ``(n_samples, n_features)``.
            Z: Solutions (trajectory vectors), shape ``(n_samples, n_outputs)``.
            labels: Expert index of every sample, shape ``(n_samples,)``, values in
                ``[0, n_experts)``; required by ``clustering="custom"``, refused otherwise.
            progress: Called with a :class:`~moe.training.EpochReport` after every epoch.

        Returns:
            self
        """
        self._check_params()
        P, Z = check_training_pair(P, Z)
        n, k = len(P), self.n_experts
        if k > n and self.clustering != "auto":
            raise MoEError(
                f"n_experts={k} is larger than the number of samples ({n}); use at most "
                f"{n // 2} experts (each needs 2 samples) or more data"
            )
        if self.clustering != "custom" and labels is not None:
            raise MoEError(
                f"labels are only used with clustering='custom', got clustering="
                f"{self.clustering!r}; drop labels or set clustering='custom'"
            )
        split_seed, cluster_seed, gate_seed, mixture_seed, *expert_seeds = self._seeds(4 + k)
        trainer = self._trainer(progress)
        rng = np.random.default_rng(split_seed)
        self.history_ = {}
        self.clustering_report_ = None
        if self.clustering == "random":
            self.n_experts_ = k
            held_out = holdout_mask(n, self.validation_fraction, rng)
            self._fit_coupled(trainer, P, Z, held_out, mixture_seed)
            self.labels_ = self._frozen_gate(P).argmax(axis=1)
            self.classifier_accuracy_ = None
        else:
            self.labels_ = self._cluster_labels(P, Z, labels, cluster_seed)
            self.n_experts_ = int(self.labels_.max()) + 1
            if self.n_experts_ != k:  # "auto": one seed per expert found (the first 4 stay)
                expert_seeds = self._child_seeds(4 + self.n_experts_)[4:]
            held_out = holdout_mask(n, self.validation_fraction, rng, groups=self.labels_)
            self._fit_individual(trainer, P, Z, held_out, gate_seed, expert_seeds)
            if self.retrain != "none":
                self._fit_retrain(trainer, P, Z, held_out, mixture_seed)
            picked = self._frozen_gate(P[held_out]).argmax(axis=1)
            self.classifier_accuracy_ = float(np.mean(picked == self.labels_[held_out]))
        self.n_features_in_, self.n_outputs_ = P.shape[1], Z.shape[1]
        self._build_fast()
        return self

    def _cluster_labels(self, P: np.ndarray, Z: np.ndarray, labels: Any, seed: int) -> np.ndarray:
        """The cluster of every sample, shape ``(n,)``; each cluster needs 2 samples."""
        n, k = len(Z), self.n_experts
        if self.clustering == "auto":
            labels, self.clustering_report_ = find_continuous_groups(P, Z)
            k = self.clustering_report_.n_groups
        elif self.clustering == "custom":
            if labels is None:
                raise MoEError(
                    "clustering='custom' needs labels: call fit(P, Z, labels) with the expert "
                    "index (0 .. n_experts-1) of every sample"
                )
            labels = check_labels(labels, n, k)
        else:
            labels = cluster_trajectories(Z, self.clustering, k, seed)
        counts = np.bincount(labels, minlength=k)
        small = np.flatnonzero(counts < 2)
        if small.size:
            sizes = ", ".join(f"expert {e}: {counts[e]}" for e in small)
            raise MoEError(
                "every expert needs at least 2 samples (one to train on, one to stop early "
                f"with); clustering={self.clustering!r} gave {sizes}. Use fewer n_experts"
                + (" or labels that give every expert 2" if self.clustering == "custom" else "")
            )
        return labels

    def _fit_individual(
        self,
        trainer: Trainer,
        P: np.ndarray,
        Z: np.ndarray,
        held_out: np.ndarray,
        gate_seed: int,
        expert_seeds: list[int],
    ) -> None:
        """Train the classifier on ``labels_`` and each regressor on its own cluster."""
        k = self.n_experts_
        self.classifier_, self.history_["classifier"] = trainer.classifier(
            P, self.labels_, held_out, tuple(self.classifier_hidden), k, gate_seed
        )
        shares = np.bincount(self.labels_, minlength=k) / len(P)
        self.regressors_ = []
        widths = regressor_widths(self.regressor_hidden, shares, P.shape[1], Z.shape[1])
        members = [self.labels_ == e for e in range(k)]
        parts = [
            (P[rows], Z[rows], held_out[rows], hidden, expert_seeds[e], f"regressor {e + 1}/{k}")
            for e, (rows, hidden) in enumerate(zip(members, widths, strict=True))
        ]
        if self.joint_experts:
            fitted = trainer.regressors_jointly(parts)
        else:
            fitted = [trainer.regressor(*part) for part in parts]
        for (module, history), part in zip(fitted, parts, strict=True):
            self.history_[part[5]] = history
            self.regressors_.append(module)
        self._freeze()

    def _fit_retrain(
        self, trainer: Trainer, P: np.ndarray, Z: np.ndarray, held_out: np.ndarray, seed: int
    ) -> None:
        """Retrain the individually trained gate and experts through the mixture's output."""

        def build() -> Mixture:
            return Mixture(
                self.classifier_,
                self.regressors_,
                Standardizer.fit(Z),
                eps=self.eps,
                hard=self.retrain == "argmax",
            )

        stage = f"retrain {self.retrain}"
        _, self.history_[stage] = trainer.mixture(build, P, Z, held_out, seed, stage)
        self.classifier_.requires_grad_(True)  # the argmax retrain froze it
        self._freeze()

    def _fit_coupled(
        self, trainer: Trainer, P: np.ndarray, Z: np.ndarray, held_out: np.ndarray, seed: int
    ) -> None:
        """Train gate and experts together from random initialisation (``"random"``)."""
        k, d, m = self.n_experts, P.shape[1], Z.shape[1]
        in_scaler, out_scaler = Standardizer.fit(P), Standardizer.fit(Z)

        def build() -> Mixture:
            gate = ScaledMLP((d, *self.classifier_hidden, k), in_scaler, None)
            experts = [
                ScaledMLP((d, *hidden, m), in_scaler, out_scaler)
                for hidden in regressor_widths(self.regressor_hidden, [1 / k] * k, d, m)
            ]
            return Mixture(gate, experts, out_scaler, eps=self.eps)

        mixture, self.history_["coupled"] = trainer.mixture(build, P, Z, held_out, seed, "coupled")
        self.classifier_, self.regressors_ = mixture.gate, list(mixture.experts)
        self._freeze()

    def _freeze(self) -> None:
        """Refresh the NumPy copies used for prediction."""
        self._frozen_gate = FrozenMLP(self.classifier_)
        self._frozen_experts = [FrozenMLP(module) for module in self.regressors_]

    def _blends(self) -> bool:
        """Whether ``predict`` blends the experts (see ``prediction``)."""
        if self.prediction == "auto":
            return self.clustering == "random"
        return self.prediction == "blend"

    def _temperature(self) -> float:
        """The gate's softmax temperature: ``eps`` where it was trained through the blend."""
        return self.eps if self.clustering == "random" or self.retrain == "softmax" else 1.0

    def _fast_predictor(self, checked: bool) -> Predictor:
        return build_predictor(
            self._frozen_experts,
            gate=self._frozen_gate,
            blend=self._temperature() if self._blends() else None,
            checked=checked,
        )

    def _predict(self, P: np.ndarray) -> np.ndarray:
        if self._blends():
            weights = self._proba(P)
            return sum(weights[:, [e]] * f(P) for e, f in enumerate(self._frozen_experts))
        expert = self._frozen_gate(P).argmax(axis=1)
        if len(P) == 1:
            return self._frozen_experts[expert[0]](P)
        out = np.empty((len(P), self.n_outputs_))
        for e in np.unique(expert):
            rows = expert == e
            out[rows] = self._frozen_experts[e](P[rows])
        return out

    def predict(self, P: Any) -> np.ndarray:
        """Predict for ``P`` of shape ``(n_queries, n_features)``: the argmax expert's output,
        or the gate-weighted blend of all experts (see ``prediction``).

        Returns:
            Array of shape ``(n_queries, n_outputs)``, float64.
        """
        self._check_fitted("predict")
        return self._predict(check_query("MoE", P, self.n_features_in_))

    def predict_expert(self, P: Any) -> np.ndarray:
        """Index of the expert the classifier picks for each query, shape ``(n_queries,)``."""
        self._check_fitted("predict_expert")
        return self._frozen_gate(check_query("MoE", P, self.n_features_in_)).argmax(axis=1)

    def predict_top(self, P: Any, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` most probable experts of each query and their own predictions (not
        blended): ``(experts (n_queries, k), predictions (n_queries, k, n_outputs))``, the
        gate's most probable expert first. Warm starts of a solver (``Planner``).
        """
        self._check_fitted("predict_top")
        P = check_query("MoE", P, self.n_features_in_)
        if not (isinstance(k, int | np.integer) and 1 <= k <= self.n_experts_):
            raise MoEError(f"k must be an int in [1, {self.n_experts_}] (the MoE's experts), "
                           f"got {k!r}")
        order = np.argsort(-self._frozen_gate(P), axis=1, kind="stable")[:, :k]
        out = np.empty((len(P), k, self.n_outputs_))
        for e in np.unique(order):
            rows, cols = np.nonzero(order == e)
            out[rows, cols] = self._frozen_experts[e](P[rows])
        return order, out

    def predict_proba(self, P: Any) -> np.ndarray:
        """Gate probabilities ``softmax(logits / T)``, shape ``(n_queries, n_experts_)``.

        ``T`` is ``eps`` for gates trained through the softmax blend (``"random"``,
        ``retrain="softmax"``) and 1 otherwise.
        """
        self._check_fitted("predict_proba")
        return self._proba(check_query("MoE", P, self.n_features_in_))

    def _proba(self, P: np.ndarray) -> np.ndarray:
        logits = self._frozen_gate(P) / self._temperature()
        weights = np.exp(logits - logits.max(axis=1, keepdims=True))
        return weights / weights.sum(axis=1, keepdims=True)

    def _networks(self) -> dict[str, ScaledMLP]:
        experts = {f"regressor_{e}": module for e, module in enumerate(self.regressors_)}
        return {"classifier": self.classifier_, **experts}

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"labels": self.labels_}

    def _restore(self, networks: dict[str, ScaledMLP], arrays: dict[str, np.ndarray]) -> None:
        self.classifier_ = networks["classifier"]
        n_regressors = sum(name.startswith("regressor_") for name in networks)
        self.regressors_ = [networks[f"regressor_{e}"] for e in range(n_regressors)]
        self.n_experts_ = n_regressors
        if isinstance(self.clustering_report_, dict):
            self.clustering_report_ = GroupReport.from_dict(self.clustering_report_)
        self.labels_ = arrays["labels"]
        self._freeze()
        self._build_fast()
