"""Per-dimension standardisation of network inputs and outputs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: A dimension whose standard deviation is below this is left unscaled (scale 1): it is
#: (nearly) constant, and dividing by a tiny spread would blow its noise up.
MIN_STD = 1e-3


@dataclass(frozen=True)
class Standardizer:
    """Affine map ``x -> (x - mean) / scale`` per column.

    Attributes:
        mean: Column means, shape ``(n_columns,)``, float64.
        scale: Column standard deviations (1 where below ``MIN_STD``), shape ``(n_columns,)``.
    """

    mean: np.ndarray
    scale: np.ndarray

    @classmethod
    def fit(cls, X: np.ndarray) -> Standardizer:
        """Fit to ``X`` of shape ``(n_samples, n_columns)``."""
        mean = X.mean(axis=0)
        std = X.std(axis=0)
        return cls(mean=mean, scale=np.where(std < MIN_STD, 1.0, std))

    def transform(self, X: np.ndarray) -> np.ndarray:
        """Standardise ``X`` of shape ``(n, n_columns)``."""
        return (X - self.mean) / self.scale
