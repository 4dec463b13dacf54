"""Checks at the public entry points; messages name the argument, what was found, what is needed."""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from moe.errors import MoEError


def is_int(value: Any) -> bool:
    """True for Python and NumPy integers, False for ``bool``."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    """True for finite real numbers (not ``bool``)."""
    return (
        isinstance(value, numbers.Real) and not isinstance(value, bool) and bool(np.isfinite(value))
    )


@dataclass(frozen=True)
class Constraint:
    """A parameter constraint: a test and the requirement it stands for (used in messages)."""

    test: Callable[[Any], bool]
    requirement: str


def int_at_least(low: int) -> Constraint:
    """An int in ``[low, inf)``."""
    return Constraint(lambda v: is_int(v) and v >= low, f"an int in the range [{low}, inf)")


def positive_real() -> Constraint:
    """A finite float in ``(0, inf)``."""
    return Constraint(lambda v: is_real(v) and v > 0, "a float in the range (0, inf)")


def one_of(options: Sequence[str]) -> Constraint:
    """One of the given strings."""
    return Constraint(lambda v: isinstance(v, str) and v in options, f"a str among {list(options)}")


def is_widths(value: Any) -> bool:
    """True for a sequence of hidden-layer widths (ints >= 1), possibly empty."""
    return (
        isinstance(value, Sequence)
        and not isinstance(value, str)
        and all(is_int(w) and w >= 1 for w in value)
    )


WIDTHS = Constraint(is_widths, "a tuple of positive ints (hidden-layer widths)")


def check_params(owner: str, params: dict[str, Any], constraints: dict[str, Constraint]) -> None:
    """Check every constrained parameter, in scikit-learn's wording.

    Example message: "The 'lr' parameter of SNN must be a float in the range (0, inf). Got 0
    instead."

    Raises:
        MoEError: The first parameter that violates its constraint.
    """
    for name, constraint in constraints.items():
        value = params[name]
        if not constraint.test(value):
            raise MoEError(
                f"The {name!r} parameter of {owner} must be {constraint.requirement}. "
                f"Got {value!r} instead."
            )


def check_matrix(name: str, X: Any, *, columns: str = "n_features") -> np.ndarray:
    """Return ``X`` as a finite float64 array of shape ``(n_samples, <columns>)``.

    Args:
        name: Argument name used in messages (``"P"``, ``"Z"``).
        X: Array-like to check.
        columns: Name of the second dimension in messages.

    Raises:
        MoEError: Not 2-D, not numeric, or containing NaN or infinity.
    """
    try:
        arr = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MoEError(f"{name} must be a numeric array; could not convert it ({exc})") from None
    if arr.ndim != 2:
        raise MoEError(
            f"{name} must be a 2-D array of shape (n_samples, {columns}), got shape {arr.shape}"
        )
    if not np.isfinite(arr).all():
        row, col = np.argwhere(~np.isfinite(arr))[0]
        raise MoEError(
            f"{name} contains NaN or infinity (first at row {row}, column {col}); "
            "remove or repair those samples"
        )
    return arr


def check_training_pair(P: Any, Z: Any) -> tuple[np.ndarray, np.ndarray]:
    """Check ``P`` (n_samples, n_features) and ``Z`` (n_samples, n_outputs) for ``fit``."""
    P = check_matrix("P", P)
    Z = check_matrix("Z", Z, columns="n_outputs")
    if len(P) != len(Z):
        raise MoEError(
            f"P and Z must have the same number of samples; got {len(P)} rows in P "
            f"and {len(Z)} rows in Z"
        )
    if len(P) < 2:
        raise MoEError(
            f"fit needs at least 2 samples (some are held out for early stopping); got {len(P)}"
        )
    return P, Z


def check_query(owner: str, P: Any, n_features: int) -> np.ndarray:
    """Check ``P`` of shape ``(n_queries, n_features)`` for prediction."""
    P = check_matrix("P", P)
    if P.shape[1] != n_features:
        raise MoEError(
            f"P has {P.shape[1]} features per sample, but this {owner} was fitted with {n_features}"
        )
    return P


def check_labels(labels: Any, n_samples: int, n_experts: int) -> np.ndarray:
    """Return ``labels`` as int64 of shape ``(n_samples,)`` with values in ``[0, n_experts)``."""
    arr = np.asarray(labels)
    if arr.ndim != 1 or len(arr) != n_samples:
        raise MoEError(
            f"labels must be a 1-D array of shape (n_samples,) = ({n_samples},), "
            f"got shape {arr.shape}"
        )
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.bool_)):
        if not (np.issubdtype(arr.dtype, np.floating) and np.all(arr == np.round(arr))):
            raise MoEError(f"labels must be integers, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    bad = np.unique(arr[(arr < 0) | (arr >= n_experts)])
    if bad.size:
        shown = ", ".join(str(v) for v in bad[:5])
        raise MoEError(
            f"labels must be in [0, {n_experts}) for n_experts={n_experts}; found {shown}. "
            "Relabel the clusters or raise n_experts"
        )
    return arr
