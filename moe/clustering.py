"""Clusterings of the training trajectories that define the experts (paper §III)."""

from __future__ import annotations

import numpy as np
from sklearn.cluster import KMeans, MiniBatchKMeans
from sklearn.decomposition import PCA

from moe.scaling import Standardizer

#: Fraction of the variance of the standardised trajectories that "pca-kmeans" keeps.
PCA_VARIANCE = 0.9

#: Above this many samples "pca-kmeans" uses MiniBatchKMeans.
MINIBATCH_ABOVE = 10_000

#: k-means restarts; the best (lowest inertia) is kept.
N_INIT = 3


def cluster_trajectories(Z: np.ndarray, method: str, n_clusters: int, seed: int) -> np.ndarray:
    """Cluster trajectories with k-means on standardised Z.

    Args:
        Z: Trajectories, shape ``(n_samples, n_outputs)``.
        method: ``"kmeans"``: k-means on the standardised trajectories. ``"pca-kmeans"``: PCA
            keeping ``PCA_VARIANCE`` of their variance first, and MiniBatchKMeans above
            ``MINIBATCH_ABOVE`` samples.
        n_clusters: Number of clusters (experts).
        seed: Seed of the k-means initialisations (and the randomised parts of PCA).

    Returns:
        Cluster index of every sample, shape ``(n_samples,)``, int64.
    """
    X = Standardizer.fit(Z).transform(Z)
    if method == "kmeans":
        km = KMeans(n_clusters=n_clusters, n_init=N_INIT, random_state=seed)
        return km.fit_predict(X).astype(np.int64)
    X = PCA(n_components=PCA_VARIANCE, svd_solver="full", random_state=seed).fit_transform(X)
    if len(X) > MINIBATCH_ABOVE:
        km = MiniBatchKMeans(n_clusters=n_clusters, n_init=N_INIT, random_state=seed)
    else:
        km = KMeans(n_clusters=n_clusters, n_init=N_INIT, random_state=seed)
    return km.fit_predict(X).astype(np.int64)
