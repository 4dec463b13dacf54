"""Learning problem-to-solution maps, arrays to arrays: a single network and a mixture of experts.

>>> from moe import MoE
>>> model = MoE(3, clustering="custom", random_state=0).fit(P, Z, labels)  # doctest: +SKIP
>>> model.predict(P[:5]).shape  # doctest: +SKIP
(5, 75)

This package imports none of the other trajmoe packages.
"""

from moe.base import load_model
from moe.errors import ModelFileError, MoEError, NotFittedError
from moe.mixture import MoE, regressor_widths
from moe.snn import SNN
from moe.training import EpochReport, TqdmProgress

__all__ = [
    "MoE",
    "SNN",
    "load_model",
    "regressor_widths",
    "EpochReport",
    "TqdmProgress",
    "MoEError",
    "ModelFileError",
    "NotFittedError",
]
