"""Learning problem-to-solution maps, arrays to arrays: a single network and a mixture of experts.

>>> from moe import MoE
>>> model = MoE(3, clustering="custom", random_state=0).fit(P, Z, labels)  # doctest: +SKIP
>>> model.predict(P[:5]).shape  # doctest: +SKIP
(5, 75)

What a script uses: the estimators ``SNN`` and ``MoE`` (scikit-learn conventions: ``fit(P, Z)``,
``predict(P)``, ``save(directory)``) and ``load_model(directory)``; ``regressor_widths`` (each
expert's hidden widths from its share of the data); the clusterings behind
``MoE(clustering=...)``: ``cluster_trajectories`` (k-means on the trajectories) and
``find_continuous_groups`` (``auto``, with its ``GroupReport``); training progress
(``EpochReport``, ``TqdmProgress``); the errors (``MoEError``, ``ModelFileError``,
``NotFittedError``).

This package imports none of the other trajmoe packages.
"""

from moe.base import load_model
from moe.clustering import GroupReport, cluster_trajectories, find_continuous_groups
from moe.errors import ModelFileError, MoEError, NotFittedError
from moe.mixture import MoE, regressor_widths
from moe.snn import SNN
from moe.training import EpochReport, TqdmProgress

__all__ = [
    "MoE",
    "SNN",
    "load_model",
    "regressor_widths",
    "cluster_trajectories",
    "find_continuous_groups",
    "GroupReport",
    "EpochReport",
    "TqdmProgress",
    "MoEError",
    "ModelFileError",
    "NotFittedError",
]
