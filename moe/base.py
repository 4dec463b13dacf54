"""What SNN and MoE share: parameter checks, seeding, progress, fitted checks and persistence.

Training defaults, chosen for the paper's problems on a 2-core CPU:

- ``max_epochs=1000``, ``patience=50``, ``tol=1e-3``: a stage stops after 50 epochs without
  progress on the held-out part (a loss at least 0.1% below the best so far; for the
  classifier, a higher accuracy) and keeps its best epoch's weights. Small regressors trained
  with Adam at lr 1e-3 improve slowly for a long time, so most stages use the full budget;
- ``batch_size="auto"``: about 32 minibatches per epoch, clipped to [32, 1024] samples (the
  pendulum's ~1,000 training samples give 32-sample batches, the vehicle's ~96,000 give
  1,024-sample batches), so an epoch costs ~10 ms for the pendulum and ~0.3 s for the vehicle's
  classifier. A vehicle-sized MoE (6 experts, 120,009 x 149, ``bench/moe_speed.py``) costs
  about 6-7 CPU-minutes on one thread, its regressors running the full 1000 epochs;
- ``lr=1e-3`` (Adam), ``validation_fraction=0.2``; ``n_threads=1``: these small networks
  train about as fast on one thread as on two, and a fixed count keeps results independent of
  the number of cores (same seed, same threads, same CPU -> the same model, bit for bit).
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from typing import Any, ClassVar, Self

import numpy as np
import torch
from sklearn.base import BaseEstimator

from moe.errors import ModelFileError, MoEError, NotFittedError
from moe.fast import Predictor
from moe.networks import ScaledMLP
from moe.persistence import package_versions, read_model, write_model
from moe.scaling import Standardizer
from moe.training import EpochReport, ProgressFn, TqdmProgress, Trainer
from moe.validation import (
    Constraint,
    check_params,
    int_at_least,
    is_int,
    is_real,
    one_of,
    positive_real,
)

#: Learning-rate schedules of ``lr_schedule``.
LR_SCHEDULES = ("constant", "cosine")

#: Estimator classes by name, for :func:`load_model` (filled by ``__init_subclass__``).
_KINDS: dict[str, type[NetworkEstimator]] = {}


def _json_value(value: Any) -> Any:
    return value.to_dict() if hasattr(value, "to_dict") else value


def _chain(*callbacks: ProgressFn) -> ProgressFn:
    def call_all(report: EpochReport) -> None:
        for callback in callbacks:
            callback(report)

    return call_all


class NetworkEstimator(BaseEstimator, ABC):
    """Base of :class:`~moe.SNN` and :class:`~moe.MoE`; not used directly."""

    #: Constraints checked at ``fit``; subclasses add their own.
    _parameter_constraints: ClassVar[dict[str, Constraint]] = {
        "max_epochs": int_at_least(1),
        "batch_size": Constraint(
            lambda v: v == "auto" or (is_int(v) and v >= 1),
            "'auto' or an int in the range [1, inf)",
        ),
        "lr": positive_real(),
        "lr_schedule": one_of(LR_SCHEDULES),
        "patience": int_at_least(1),
        "tol": Constraint(lambda v: is_real(v) and 0 <= v < 1, "a float in the range [0, 1)"),
        "validation_fraction": Constraint(
            lambda v: is_real(v) and 0 < v < 1, "a float in the range (0, 1)"
        ),
        "n_threads": int_at_least(1),
        "random_state": Constraint(
            lambda v: v is None or (is_int(v) and v >= 0), "None or an int in the range [0, inf)"
        ),
        "verbose": Constraint(lambda v: isinstance(v, bool), "a bool"),
    }
    #: Fitted attributes stored in model.json (JSON values, or objects with ``to_dict``) by
    #: ``save``.
    _json_attributes: ClassVar[tuple[str, ...]] = ()
    #: Those of ``_json_attributes`` that models saved by earlier versions lack (None on load).
    _optional_json_attributes: ClassVar[tuple[str, ...]] = ()
    #: Parameters holding width tuples (JSON turns them into lists; ``load`` turns them back).
    _tuple_params: ClassVar[tuple[str, ...]] = ()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _KINDS[cls.__name__] = cls

    def _check_params(self) -> None:
        check_params(type(self).__name__, self.get_params(), self._parameter_constraints)

    def _trainer(self, progress: ProgressFn | None) -> Trainer:
        """The trainer for this fit; ``verbose`` adds a tqdm bar next to ``progress``."""
        if self.verbose:
            progress = TqdmProgress() if progress is None else _chain(TqdmProgress(), progress)
        return Trainer(
            self.max_epochs,
            self.batch_size,
            self.lr,
            self.patience,
            self.tol,
            self.n_threads,
            progress,
            self.lr_schedule,
        )

    def _seeds(self, n: int) -> list[int]:
        """Set ``seed_`` (drawn from the OS if ``random_state`` is None) and derive ``n``
        independent 32-bit seeds from it, one per randomised step."""
        seed = self.random_state
        self.seed_ = int(np.random.SeedSequence().entropy) if seed is None else int(seed)
        return self._child_seeds(n)

    def _child_seeds(self, n: int) -> list[int]:
        """The first ``n`` seeds derived from ``seed_`` (the i-th does not depend on ``n``)."""
        children = np.random.SeedSequence(self.seed_).spawn(n)
        return [int(child.generate_state(1)[0]) for child in children]

    def _check_fitted(self, method: str) -> None:
        if not hasattr(self, "n_features_in_"):
            raise NotFittedError(
                f"This {type(self).__name__} instance is not fitted yet. Call 'fit' with "
                f"appropriate arguments before using '{method}'."
            )

    # --- one-query prediction (derived state: rebuilt by fit, load and unpickling) -------

    #: Attributes derived from the fitted networks and never saved or pickled.
    _DERIVED: ClassVar[tuple[str, ...]] = ("_one",)

    @abstractmethod
    def _fast_predictor(self, checked: bool) -> Predictor:
        """A one-query closure over the frozen networks (see :func:`moe.fast.build_predictor`)."""

    def _build_fast(self) -> None:
        """Build the checked one-query closure behind ``predict_one``."""
        self._one = self._fast_predictor(checked=True)

    def predict_one(self, p: Any) -> np.ndarray:
        """Predict for one query ``p`` of shape ``(n_features,)``; returns ``(n_outputs,)``.

        Equals ``predict(p[None])[0]`` up to floating-point rounding, at a fraction of its
        cost (see :mod:`moe.fast`; about 3 us for the pendulum MoE). ``p`` is checked (shape,
        finite; float64 arrays take the cheapest path). Calls are serialised by a lock; for
        the last fraction of a microsecond, use :meth:`fast_predictor` (no checks).
        """
        try:
            one = self._one
        except AttributeError:
            self._check_fitted("predict_one")
            raise
        return one(p)

    def fast_predictor(self) -> Predictor:
        """The fastest one-query path: a closure ``f(p) -> (n_outputs,)`` without any checks.

        ``f(p)`` equals ``predict_one(p)`` (and ``predict(p[None])[0]`` up to floating-point
        rounding) but skips the input checks and the lock, like ``mujoco.rollout``'s
        ``skip_checks``: ``p`` must be a finite float64 NumPy array of shape
        ``(n_features,)``, else the result is undefined (NumPy may raise, or not). Every call
        of this method returns a closure with its own preallocated buffers, which must not be
        called from two threads at once (use one closure per thread). It reflects the model
        as fitted now; call this method again after a new ``fit``.

        >>> f = model.fast_predictor()  # doctest: +SKIP
        >>> z = f(np.array([0.1, -0.3]))  # doctest: +SKIP
        """
        self._check_fitted("fast_predictor")
        return self._fast_predictor(checked=False)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(super().__getstate__())
        for name in self._DERIVED:
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        if hasattr(self, "n_features_in_"):
            self._build_fast()

    @abstractmethod
    def _networks(self) -> dict[str, ScaledMLP]:
        """The fitted networks by name (their arrays are stored under that prefix)."""

    def _arrays(self) -> dict[str, np.ndarray]:
        """Fitted array attributes beyond the networks."""
        return {}

    @abstractmethod
    def _restore(self, networks: dict[str, ScaledMLP], arrays: dict[str, np.ndarray]) -> None:
        """Set the fitted state from loaded networks and arrays (JSON attributes already set)."""

    def save(
        self,
        directory: str | os.PathLike,
        *,
        metadata: dict[str, Any] | None = None,
        overwrite: bool = False,
    ) -> None:
        """Save the fitted estimator to ``directory`` (format: :mod:`moe.persistence`).

        Stored: hyper-parameters (incl. the training settings), architecture, weights, scalers,
        ``seed_``, history and other fitted attributes, package versions, and ``metadata``,
        which also becomes ``metadata_`` (here and on the loaded estimator).

        Args:
            directory: Target directory; written under a temporary name, then renamed.
            metadata: JSON-serialisable dict stored verbatim (e.g. the dataset manifest hash).
            overwrite: Replace an existing saved model at ``directory``.

        Raises:
            ModelFileError: ``directory`` exists (and not ``overwrite``), or is not a model.
            MoEError: ``metadata`` is not JSON-serialisable.
        """
        self._check_fitted("save")
        arrays, architecture = {}, {}
        for name, module in self._networks().items():
            architecture[name] = list(module.sizes)
            for key, value in module.net.state_dict().items():
                arrays[f"{name}/net/{key}"] = value.numpy()
            arrays[f"{name}/in_mean"] = module.in_scaler.mean
            arrays[f"{name}/in_scale"] = module.in_scaler.scale
            if module.out_scaler is not None:
                arrays[f"{name}/out_mean"] = module.out_scaler.mean
                arrays[f"{name}/out_scale"] = module.out_scaler.scale
        arrays.update(self._arrays())
        document = {
            "kind": type(self).__name__,
            "params": self.get_params(),
            "architecture": architecture,
            "attributes": {
                name: _json_value(getattr(self, name)) for name in self._json_attributes
            },
            "versions": package_versions(),
            "metadata": dict(metadata or {}),
        }
        try:
            write_model(directory, document, arrays, overwrite=overwrite)
        except TypeError as exc:
            raise MoEError(
                f"cannot save: metadata or a parameter is not JSON-serialisable ({exc})"
            ) from None
        self.metadata_ = document["metadata"]

    @classmethod
    def load(cls, directory: str | os.PathLike) -> Self:
        """Load an estimator saved by :meth:`save`; it predicts bit for bit as the saved one.

        The ``metadata`` it was saved with is in ``metadata_``.

        Raises:
            ModelFileError: Missing, truncated or corrupted files, or a model of another kind.
        """
        model = load_model(directory)
        if not isinstance(model, cls):
            kind = type(model).__name__
            raise ModelFileError(
                f"{directory} holds a saved {kind}, not a {cls.__name__}; load it with "
                f"{kind}.load (or moe.load_model for either kind)"
            )
        return model

    @classmethod
    def _from_document(cls, document: dict[str, Any], arrays: dict[str, np.ndarray]) -> Self:
        params = {
            k: tuple(v) if k in cls._tuple_params and isinstance(v, list) else v
            for k, v in document["params"].items()
        }
        model = cls(**params)
        attributes = document["attributes"]
        for name in cls._json_attributes:
            if name in attributes or name not in cls._optional_json_attributes:
                setattr(model, name, attributes[name])
            else:
                setattr(model, name, None)
        model.metadata_ = document["metadata"]
        networks = {}
        for name, sizes in document["architecture"].items():
            out_scaler = None
            if f"{name}/out_mean" in arrays:
                out_scaler = Standardizer(arrays[f"{name}/out_mean"], arrays[f"{name}/out_scale"])
            in_scaler = Standardizer(arrays[f"{name}/in_mean"], arrays[f"{name}/in_scale"])
            module = ScaledMLP(sizes, in_scaler, out_scaler)
            prefix = f"{name}/net/"
            module.net.load_state_dict(
                {
                    key.removeprefix(prefix): torch.from_numpy(value)
                    for key, value in arrays.items()
                    if key.startswith(prefix)
                }
            )
            networks[name] = module.eval()
        model._restore(networks, arrays)
        return model


def load_model(directory: str | os.PathLike) -> NetworkEstimator:
    """Load a saved :class:`~moe.SNN` or :class:`~moe.MoE`, whichever ``directory`` holds.

    Raises:
        ModelFileError: Missing, truncated, corrupted or inconsistent files.
    """
    document, arrays = read_model(directory)
    kind = document.get("kind")
    if kind not in _KINDS:
        raise ModelFileError(
            f"{directory} holds an unknown model kind {kind!r} (known: {', '.join(_KINDS)})"
        )
    try:
        return _KINDS[kind]._from_document(document, arrays)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ModelFileError(
            f"{directory}: model.json does not match weights.bin ({type(exc).__name__}: {exc})"
        ) from None
