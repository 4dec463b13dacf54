"""clustering="auto" on real data of every shipped system and example: seeded subsets of their
training sets (tests/data/auto/*.npz, written by tests/data/auto/make.py), so that a change
tuned on one system cannot silently break another. Each row is what auto found when the
fixture was written: its group count and a floor under its adjusted Rand index against the
system's expert labels (the measured value less 0.02)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score
from sklearn.metrics.cluster import contingency_matrix

from moe.clustering import find_continuous_groups

FIXTURES = Path(__file__).parent / "data" / "auto"

#: system -> (groups, ARI floor). Where the groups are more than the classes, each group still
#: lies inside one class (a purity the test checks too): a class split where its own map jumps
#: (the pendulum's middle class into its two halves) or where the merging stopped early.
EXPECTED = {
    "pendulum": (4, 0.79),
    "cartpole": (4, 0.54),
    "reacher": (3, 0.98),
    "acrobot": (3, 0.88),
    "quadrotor": (6, 0.93),
    "vehicle": (6, 0.95),
}

#: Share of the samples in their group's majority class, at least.
PURITY = 0.97


@pytest.mark.parametrize("system", sorted(EXPECTED))
def test_auto_on_real_data(system):
    data = np.load(FIXTURES / f"{system}.npz")
    labels, report = find_continuous_groups(data["P"].astype(np.float64),
                                            data["Z"].astype(np.float64))
    groups, floor = EXPECTED[system]
    reference = data["labels"]
    assert report.n_groups == groups, report.summary(labels, reference)
    assert adjusted_rand_score(reference, labels) >= floor, report.summary(labels, reference)
    table = contingency_matrix(labels, reference)
    assert table.max(axis=1).sum() / len(labels) >= PURITY, report.summary(labels, reference)


def test_every_shipped_system_has_a_fixture():
    assert sorted(p.stem for p in FIXTURES.glob("*.npz")) == sorted(EXPECTED)
