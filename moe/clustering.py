"""Clusterings of the training trajectories that define the experts (paper §III)."""

from __future__ import annotations

import dataclasses
import heapq
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from sklearn.cluster import KMeans, MiniBatchKMeans
from sklearn.decomposition import PCA
from sklearn.metrics import adjusted_rand_score
from sklearn.metrics.cluster import contingency_matrix
from sklearn.neighbors import NearestNeighbors

from moe.errors import MoEError
from moe.scaling import Standardizer
from moe.validation import check_matrix, is_int, is_real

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


# --- clustering="auto": the groups inside which Z varies continuously with P -------------
#
# A jump of the parameter -> solution map shows on a neighbour graph of the samples as edges
# whose solution distance is large for their parameter distance: across a jump of size J,
# ||dZ|| / ||dP|| grows like J / h with the sample spacing h, while inside a continuous part it
# stays near the local slope. So: build a k-nearest-neighbour graph on standardised P, rate
# every edge by that ratio (standardised Z) relative to the typical ratio nearby, and call it a
# jump when it is far above. The samples that touch a jump edge form a band along every jump;
# the connected components of the graph WITHOUT that band are the groups (removing nodes, not
# only jump edges, keeps a group from leaking through the one edge across a jump that happens
# to look continuous, e.g. a long edge where the jump is small), and each band sample then
# joins the group of its most continuous neighbour. Groups too small to train an expert are
# merged into the neighbouring group they join most continuously. No random numbers are used.

#: Neighbours of each sample in the graph (standardised P).
N_NEIGHBORS = 10

#: An edge is a jump when its normalised ratio is this many times the median normalised ratio
#: of all edges (inside a continuous part the ratio stays within ~2-3 times its local typical
#: value: the slope depends on the edge's direction; across a jump it grows like J / h).
JUMP_FACTOR = 4.0

#: A group holding fewer samples than this share of the data is merged into a neighbour group.
MIN_GROUP_FRACTION = 0.01

#: Edges whose solution distances are computed at once (memory: this many x n_outputs floats).
EDGE_CHUNK = 65_536

#: Quantiles of the normalised edge ratio shown in the report.
REPORT_QUANTILES = (0.5, 0.9, 0.99, 0.999)


@dataclass(frozen=True)
class GroupReport:
    """What ``clustering="auto"`` found (:func:`find_continuous_groups`).

    Attributes:
        sizes: Samples in each group, group 0 first.
        n_neighbors: Neighbours per sample in the graph.
        n_edges: Edges of the graph (each sample's edges to its neighbours; a pair that are
            each other's neighbours counts twice).
        n_jump_edges: Edges rated a jump.
        threshold: Normalised ratio above which an edge is a jump.
        ratio_quantiles: Normalised ratio at the quantiles ``REPORT_QUANTILES`` (keys "50%", ...).
        n_boundary: Samples touching a jump edge (joined to a group after the components).
        n_components: Groups before the small ones were merged.
        n_merged: Samples of the small groups merged into a neighbour group.
        min_group_size: Groups below this size were merged.
        seconds: Wall time of the clustering.
    """

    sizes: list[int]
    n_neighbors: int
    n_edges: int
    n_jump_edges: int
    threshold: float
    ratio_quantiles: dict[str, float]
    n_boundary: int
    n_components: int
    n_merged: int
    min_group_size: int
    seconds: float

    @property
    def n_groups(self) -> int:
        """Number of groups found (the MoE's number of experts)."""
        return len(self.sizes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable fields (inverse: ``GroupReport(**d)``)."""
        return dataclasses.asdict(self)

    def summary(
        self,
        labels: np.ndarray | None = None,
        reference: np.ndarray | None = None,
        reference_name: str = "reference",
    ) -> str:
        """Markdown: the groups, the jump statistics and, given the found ``labels`` and
        ``reference`` labels of the same samples, their contingency table (rows: groups)."""
        quantiles = ", ".join(f"{q} {v:.3g}" for q, v in self.ratio_quantiles.items())
        lines = [
            f"clustering='auto': {self.n_groups} groups of sizes {self.sizes} "
            f"({sum(self.sizes)} samples, {self.seconds:.2f} s)",
            "",
            f"- graph: {self.n_neighbors} neighbours per sample, {self.n_edges} edges; "
            f"{self.n_jump_edges} jump edges ({self.n_jump_edges / max(self.n_edges, 1):.1%}) "
            f"above the normalised ratio {self.threshold:.3g}",
            f"- normalised ratio quantiles: {quantiles}",
            f"- {self.n_boundary} samples touch a jump; {self.n_components} components, "
            f"{self.n_merged} samples of groups under {self.min_group_size} merged into "
            "neighbours",
        ]
        if labels is not None and reference is not None:
            table = contingency_matrix(labels, reference)
            classes = np.unique(reference)
            lines += ["", "| group | size | " + " | ".join(
                f"{reference_name} {c}" for c in classes) + " |",
                "|---" * (len(classes) + 2) + "|"]
            for g, row in enumerate(table):
                lines.append(f"| {g} | {row.sum()} | " + " | ".join(map(str, row)) + " |")
            lines += ["", f"adjusted Rand index against {reference_name}: "
                      f"{adjusted_rand_score(reference, labels):.4f}"]
        return "\n".join(lines)


def find_continuous_groups(
    P: np.ndarray,
    Z: np.ndarray,
    *,
    n_neighbors: int = N_NEIGHBORS,
    min_group_fraction: float = MIN_GROUP_FRACTION,
) -> tuple[np.ndarray, GroupReport]:
    """Split the samples into groups inside which ``Z`` varies continuously with ``P``.

    See the comment above for the method. Deterministic (no random numbers).

    Args:
        P: Parameters, shape ``(n_samples, n_features)``, finite.
        Z: Solutions, shape ``(n_samples, n_outputs)``, finite.
        n_neighbors: Neighbours per sample in the graph.
        min_group_fraction: Groups below this share of the samples are merged into neighbours.

    Returns:
        The group of every sample (int64, ``0 .. k-1``, group 0 the first sample's) and the
        :class:`GroupReport`.
    """
    t0 = time.perf_counter()
    P = check_matrix("P", P)
    Z = check_matrix("Z", Z, columns="n_outputs")
    n = len(P)
    if len(Z) != n:
        raise MoEError(f"P and Z must have the same number of samples; got {n} and {len(Z)}")
    if n < 2:
        raise MoEError(f"clustering='auto' needs at least 2 samples, got {n}")
    if not (is_int(n_neighbors) and n_neighbors >= 1):
        raise MoEError(f"n_neighbors must be an int >= 1, got {n_neighbors!r}")
    if not (is_real(min_group_fraction) and 0 <= min_group_fraction < 1):
        raise MoEError(f"min_group_fraction must be in [0, 1), got {min_group_fraction!r}")
    k = min(n_neighbors, n - 1)
    Xp = Standardizer.fit(P).transform(P)
    Xz = Standardizer.fit(Z).transform(Z)
    dist, idx = NearestNeighbors(n_neighbors=k + 1).fit(Xp).kneighbors(Xp)
    # the first neighbour is usually the sample itself, but not among duplicates: drop, per
    # row, the sample itself if listed, else the farthest neighbour
    own = idx == np.arange(n)[:, None]
    drop = np.where(own.any(axis=1), own.argmax(axis=1), k)
    keep = np.ones_like(own)
    keep[np.arange(n), drop] = False
    dist, idx = dist[keep].reshape(n, k), idx[keep].reshape(n, k)
    src, dst = np.repeat(np.arange(n), k), idx.ravel()
    dz = np.empty(len(src))
    for start in range(0, len(src), EDGE_CHUNK):
        part = slice(start, start + EDGE_CHUNK)
        dz[part] = np.linalg.norm(Xz[src[part]] - Xz[dst[part]], axis=1)
    # duplicated parameters with different solutions get a huge ratio (a jump), equal ones 0
    ratio = dz / np.maximum(dist.ravel(), 1e-12)
    scale = _local_scale(ratio.reshape(n, k), idx)
    floor = 1e-12 * max(float(np.median(ratio)), 1e-300)
    rho = ratio / np.maximum(np.minimum(scale[src], scale[dst]), floor)
    log_rho = np.log(np.maximum(rho, 1e-300))
    log_threshold = float(np.median(log_rho)) + np.log(JUMP_FACTOR)
    jump = log_rho > log_threshold
    boundary = np.zeros(n, dtype=bool)
    boundary[src[jump]] = boundary[dst[jump]] = True
    inner = ~boundary[src] & ~boundary[dst]
    labels = np.where(boundary, -1, _components(n, src[inner], dst[inner]))
    labels = _join_boundary(labels, src, dst, rho)
    n_components = int(labels.max()) + 1
    min_size = max(2, int(np.ceil(min_group_fraction * n)))
    labels, n_merged = _merge_small(labels, src, dst, rho, min_size)
    # number the groups in order of their first sample, so that equal input gives equal labels
    _, first = np.unique(labels, return_index=True)
    order = np.argsort(np.argsort(first))
    labels = order[np.unique(labels, return_inverse=True)[1]].astype(np.int64)
    report = GroupReport(
        sizes=[int(c) for c in np.bincount(labels)],
        n_neighbors=k,
        n_edges=len(rho),
        n_jump_edges=int(jump.sum()),
        threshold=float(np.exp(log_threshold)),
        ratio_quantiles={
            f"{100 * q:g}%": float(v)
            for q, v in zip(REPORT_QUANTILES, np.quantile(rho, REPORT_QUANTILES), strict=True)
        },
        n_boundary=int(boundary.sum()),
        n_components=n_components,
        n_merged=n_merged,
        min_group_size=min_size,
        seconds=time.perf_counter() - t0,
    )
    return labels, report


def _local_scale(ratio: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Typical edge ratio near each sample, from its edge ratios ``(n, k)`` and neighbours.

    The median of the sample's edges, then the lowest such median within two hops of it:
    next to a jump many of a sample's edges cross it and inflate its median, and where two
    groups interleave over a band (on the vehicle, the two arrival directions near the goal)
    so do those of all its neighbours; two hops reach samples off the band.
    """
    scale = np.median(ratio, axis=1)
    for _ in range(2):
        scale = np.minimum(scale, scale[idx].min(axis=1))
    return scale


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected components of the undirected graph on ``n`` nodes with edges ``a - b``."""
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _join_boundary(labels: np.ndarray, src: np.ndarray, dst: np.ndarray,
                   rho: np.ndarray) -> np.ndarray:
    """Give the unlabelled (-1) samples labels by growing the labelled groups over the edges in
    order of increasing ratio (seeded region growing): a sample joins the group it reaches
    through the most continuous edge, possibly via other unlabelled samples, not merely the
    group that happens to be adjacent first. What no group reaches forms its own components."""
    n = len(labels)
    a, b, w = np.concatenate([src, dst]), np.concatenate([dst, src]), np.concatenate([rho, rho])
    order = np.argsort(a, kind="stable")
    b, w = b[order], w[order]
    starts = np.concatenate([[0], np.cumsum(np.bincount(a, minlength=n))])
    labels = labels.copy()
    seeds = (labels[a[order]] >= 0) & (labels[b] < 0)
    heap = list(zip(w[seeds].tolist(), b[seeds].tolist(), labels[a[order]][seeds].tolist(),
                    strict=True))
    heapq.heapify(heap)
    while heap:
        _, i, group = heapq.heappop(heap)
        if labels[i] >= 0:
            continue
        labels[i] = group
        nb, nw = b[starts[i]:starts[i + 1]], w[starts[i]:starts[i + 1]]
        for j, wj in zip(nb.tolist(), nw.tolist(), strict=True):
            if labels[j] < 0:
                heapq.heappush(heap, (wj, j, group))
    rest = labels < 0
    if rest.any():
        a = np.concatenate([src, dst])
        both = rest[a] & rest[np.concatenate([dst, src])]
        pairs = _components(n, a[both], np.concatenate([dst, src])[both])
        labels[rest] = labels.max() + 1 + pairs[rest]
    return np.unique(labels, return_inverse=True)[1]


def _merge_small(labels: np.ndarray, src: np.ndarray, dst: np.ndarray, rho: np.ndarray,
                 min_size: int) -> tuple[np.ndarray, int]:
    """Merge every group under ``min_size`` samples into the group its lowest-ratio edge
    leads to, until none is left (or the small ones have no edge out). Returns the labels and
    the number of samples merged."""
    a, b, w = np.concatenate([src, dst]), np.concatenate([dst, src]), np.concatenate([rho, rho])
    merged = 0
    while True:
        sizes = np.bincount(labels)
        small = sizes < min_size
        out = (labels[a] != labels[b]) & small[labels[a]]
        if len(sizes) == 1 or not out.any():
            return labels, merged
        ga, gb = labels[a[out]], labels[b[out]]
        order = np.lexsort((w[out], ga))
        ga, gb = ga[order], gb[order]
        first = np.r_[True, ga[1:] != ga[:-1]]
        merged += int(sizes[ga[first]].sum())
        target = np.arange(len(sizes))
        target[ga[first]] = gb[first]
        joined = _components(len(sizes), np.arange(len(sizes)), target)
        labels = joined[labels]
