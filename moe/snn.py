"""The single-network baseline (the paper's "SNN")."""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.base import RegressorMixin

from moe.base import NetworkEstimator
from moe.fast import Predictor, build_predictor
from moe.networks import FrozenMLP, ScaledMLP
from moe.training import ProgressFn, holdout_mask
from moe.validation import WIDTHS, check_query, check_training_pair


class SNN(RegressorMixin, NetworkEstimator):
    """A single MLP regressor ``P -> Z``.

    Hidden layers use LeakyReLU(0.2); inputs and outputs are standardised per dimension
    (a dimension with std < 1e-3 is left unscaled); the loss is SmoothL1 (delta = 1) on the
    standardised outputs; Adam; early stopping on a seeded held-out split, keeping the best
    weights. Defaults: see :mod:`moe.base`. Prediction runs in NumPy (float64), not torch.

    Args:
        hidden: Hidden-layer widths, e.g. ``(300,)`` (pendulum) or ``(200, 200)`` (vehicle).
        max_epochs: Epoch budget.
        batch_size: Minibatch size, or ``"auto"`` (about 32 batches per epoch, in [32, 1024]).
        lr: Adam learning rate (the peak one under ``lr_schedule="cosine"``).
        lr_schedule: ``"constant"`` or ``"cosine"`` (decaying to 0 over ``max_epochs``).
        patience: Epochs without held-out progress before stopping.
        tol: Relative decrease of the best held-out loss that counts as progress.
        validation_fraction: Share of the samples held out for early stopping.
        n_threads: Torch threads during ``fit`` (the caller's setting is restored afterwards).
        random_state: Seed of the split, initialisation and shuffles; ``None`` draws one (kept
            in ``seed_``).
        verbose: Show a tqdm progress bar during ``fit``.

    Attributes:
        n_features_in_: Input dimension d.
        n_outputs_: Output dimension m.
        seed_: The seed actually used.
        network_: The trained :class:`~moe.networks.ScaledMLP` (raw inputs -> raw outputs).
        history_: Per-epoch records ``{"epoch", "train_loss", "val_loss", "val_accuracy"}``.
    """

    _parameter_constraints = {**NetworkEstimator._parameter_constraints, "hidden": WIDTHS}
    _json_attributes = ("n_features_in_", "n_outputs_", "seed_", "history_")
    _tuple_params = ("hidden",)

    def __init__(
        self,
        hidden: tuple[int, ...] = (300,),
        *,
        max_epochs: int = 1000,
        batch_size: int | str = "auto",
        lr: float = 1e-3,
        lr_schedule: str = "constant",
        patience: int = 50,
        tol: float = 1e-3,
        validation_fraction: float = 0.2,
        n_threads: int = 1,
        random_state: int | None = None,
        verbose: bool = False,
    ) -> None:
        self.hidden = hidden
        self.max_epochs = max_epochs
        self.batch_size = batch_size
        self.lr = lr
        self.lr_schedule = lr_schedule
        self.patience = patience
        self.tol = tol
        self.validation_fraction = validation_fraction
        self.n_threads = n_threads
        self.random_state = random_state
        self.verbose = verbose

    def fit(self, P: Any, Z: Any, *, progress: ProgressFn | None = None) -> SNN:
        """Fit the network.

        Args:
            P: Problem parameters, shape ``(n_samples, n_features)``.
            Z: Solutions (trajectory vectors), shape ``(n_samples, n_outputs)``.
            progress: Called with a :class:`~moe.training.EpochReport` after every epoch.

        Returns:
            self
        """
        self._check_params()
        P, Z = check_training_pair(P, Z)
        split_seed, net_seed = self._seeds(2)
        rng = np.random.default_rng(split_seed)
        held_out = holdout_mask(len(P), self.validation_fraction, rng)
        self.network_, self.history_ = self._trainer(progress).regressor(
            P, Z, held_out, tuple(self.hidden), net_seed, "snn"
        )
        self.n_features_in_, self.n_outputs_ = P.shape[1], Z.shape[1]
        self._freeze()
        self._build_fast()
        return self

    def _freeze(self) -> None:
        """Refresh the NumPy copy used for prediction."""
        self._frozen = FrozenMLP(self.network_)

    def _fast_predictor(self, checked: bool) -> Predictor:
        return build_predictor([self._frozen], checked=checked)

    def predict(self, P: Any) -> np.ndarray:
        """Predict solutions for ``P`` of shape ``(n_queries, n_features)``.

        Returns:
            Array of shape ``(n_queries, n_outputs)``, float64.
        """
        self._check_fitted("predict")
        return self._frozen(check_query("SNN", P, self.n_features_in_))

    def _networks(self) -> dict[str, ScaledMLP]:
        return {"network": self.network_}

    def _restore(self, networks: dict[str, ScaledMLP], arrays: dict[str, np.ndarray]) -> None:
        self.network_ = networks["network"]
        self._freeze()
        self._build_fast()
