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
# Over-split, then merge what is continuous.
#
# 1. Regions: k-means on the standardised parameters and solutions (PCA-reduced) cuts the
#    samples into many more cells than there are classes (two sides of a jump lie far apart
#    in the solutions, so k-means rarely puts them in one cell). Each cell is cut into its
#    connected parts on a k-nearest-neighbour graph of P, without the samples touching an
#    edge that alone reads as a jump (||dZ|| / ||dP|| far above the typical ratio near its
#    ends: what single edges show where neighbours are dense).
# 2. A continuity test on every border between two regions: at anchor points spread along it
#    (midpoints of the edges crossing it), a linear map P -> Z is fitted to each side's
#    nearest samples and both are evaluated at the anchor. Where the map is continuous the
#    two values differ by about the fits' own leave-one-out error, across a jump by the jump:
#    the statistic, that difference over that error, stays O(1) for continuous maps however
#    far apart the neighbours are (a test of single edges needs neighbours much closer than
#    the classes are wide, which 6-D parameters do not give).
# 3. Merging, the most continuous pair of groups first, over the median statistic of all the
#    anchors on their border (so one pair of regions that looks continuous by chance cannot
#    join two groups that the rest of their border separates), until it reaches
#    JUMP_THRESHOLD or jumps by a factor GAP_FACTOR over every merge before it. Groups too
#    small to train an expert join the neighbour group they are most continuous with.
# 4. A vote: every sample near a group border takes the majority group of its VOTE_NEIGHBORS
#    nearest neighbours in [P, Z], which moves samples of a cell that reached across a jump
#    back to their side (docs/learning.md gives what 10 and 20 neighbours leave).

#: Neighbours of each sample in the graph (standardised P).
N_NEIGHBORS = 10

#: Regions of the over-split: one per this many samples per parameter (plus one), clipped
#: to [MIN_REGIONS, MAX_REGIONS] (well above the number of classes of any shipped system).
SAMPLES_PER_REGION = 10
MIN_REGIONS = 8
MAX_REGIONS = 64

#: Inside the over-split, an edge whose normalised ratio is this many times the median of all
#: edges is a jump already (the edge test alone, where neighbours are dense enough).
EDGE_JUMP_FACTOR = 4.0

#: Principal components of the standardised solutions used for the regions and the fits.
SOLUTION_COMPONENTS = 30

#: A region under (n_features + 1) times this many samples joins a neighbouring region.
MIN_REGION_PER_FEATURE = 2

#: Anchor points per pair of regions, and samples of each side in a fit (per feature + 2).
ANCHORS = 16
FIT_SAMPLES_PER_FEATURE = 5

#: Pairs of regions sharing fewer neighbour edges are not tested.
MIN_BORDER_EDGES = 3

#: Two groups merge while the median continuity statistic of their border is under this.
JUMP_THRESHOLD = 3.0

#: Merging also stops at a gap in the rising statistics of the merges: at one of at least
#: GAP_FLOOR that is GAP_FACTOR times every merge before it.
GAP_FLOOR = 1.5
GAP_FACTOR = 1.6

#: Neighbours in [P, Z] that each sample near a group border polls in the final vote, and
#: the vote's sweeps at most.
VOTE_NEIGHBORS = 20
VOTE_SWEEPS = 5

#: A group holding fewer samples than this share of the data is merged into a neighbour group.
MIN_GROUP_FRACTION = 0.01

#: Edges whose solution distances are computed at once (memory: this many x components).
EDGE_CHUNK = 65_536

#: Ridge on the (standardised) slopes of the local linear fits, times the samples in the fit.
RIDGE = 1e-3


@dataclass(frozen=True)
class GroupReport:
    """What ``clustering="auto"`` found (:func:`find_continuous_groups`).

    Attributes:
        sizes: Samples in each group, group 0 first.
        n_neighbors: Neighbours per sample in the graph.
        n_regions: Regions of the over-split (after small ones joined their neighbours).
        n_pairs: Pairs of regions tested for continuity across their border.
        threshold: Statistic under which two groups merge (``JUMP_THRESHOLD``).
        merges: Every merge, in order: the two groups' sizes, the border's median statistic
            and its number of neighbour edges (``{"sizes", "statistic", "edges"}``).
        kept_apart: The borders between the final groups: ``{"groups", "statistic",
            "edges"}``, the statistic above the threshold (a jump).
        n_small_merged: Samples of groups under ``min_group_size`` merged into neighbours.
        min_group_size: Groups below this size were merged.
        seconds: Wall time of the clustering.
    """

    sizes: list[int]
    n_neighbors: int
    n_regions: int
    n_pairs: int
    threshold: float
    merges: list[dict[str, Any]]
    kept_apart: list[dict[str, Any]]
    n_small_merged: int
    min_group_size: int
    seconds: float

    @property
    def n_groups(self) -> int:
        """Number of groups found (the MoE's number of experts)."""
        return len(self.sizes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable fields (inverse: :meth:`from_dict`)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GroupReport | None:
        """The report of ``to_dict``, or None for one written by an earlier method of "auto"."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**d) if set(d) == names else None

    def summary(
        self,
        labels: np.ndarray | None = None,
        reference: np.ndarray | None = None,
        reference_name: str = "reference",
    ) -> str:
        """Markdown: the groups, the merge decisions and, given the found ``labels`` and
        ``reference`` labels of the same samples, their contingency table (rows: groups)."""
        lines = [
            f"clustering='auto': {self.n_groups} groups of sizes {self.sizes} "
            f"({sum(self.sizes)} samples, {self.seconds:.2f} s)",
            "",
            f"- over-split: {self.n_regions} regions, {self.n_pairs} bordering pairs tested "
            f"({self.n_neighbors} neighbours per sample); groups merge while their border's "
            f"continuity statistic is under {self.threshold:g}",
            f"- {len(self.merges)} merges; {self.n_small_merged} samples of groups under "
            f"{self.min_group_size} merged into neighbours",
        ]
        if self.kept_apart:
            lines += ["", "Borders kept apart (jumps):", "",
                      "| groups | statistic | border edges |", "|---|---|---|"]
            lines += [f"| {a} - {b} | {k['statistic']:.3g} | {k['edges']} |"
                      for k in self.kept_apart for a, b in [k["groups"]]]
        if self.merges:
            stats = np.array([m["statistic"] for m in self.merges])
            lines += ["", f"Merges: statistic {stats.min():.3g} to {stats.max():.3g} "
                      f"(median {np.median(stats):.3g}); the last five: " + "; ".join(
                          f"{m['sizes'][0]} + {m['sizes'][1]} at {m['statistic']:.3g}"
                          for m in self.merges[-5:])]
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


@dataclass(frozen=True)
class _Graph:
    """The samples' standardised parameters and reduced solutions, their neighbour edges
    (``src[e] -> dst[e]``) and each edge's normalised ratio ``rho`` (see :func:`_graph`)."""

    Xp: np.ndarray
    Xq: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    rho: np.ndarray


def _graph(P: np.ndarray, Z: np.ndarray, n_neighbors: int) -> _Graph:
    """The neighbour graph on standardised P. Each edge is rated by ||dZ|| / ||dP|| over the
    typical ratio near its ends (:func:`_local_scale`): across a jump of size J that grows like
    J / h with the sample spacing h, inside a continuous part it stays near 1."""
    n = len(P)
    k = min(n_neighbors, n - 1)
    Xp = Standardizer.fit(P).transform(P)
    Xz = Standardizer.fit(Z).transform(Z)
    q = min(SOLUTION_COMPONENTS, Xz.shape[1], n)
    Xq = Xz if q == Xz.shape[1] else PCA(q, svd_solver="full").fit_transform(Xz)
    dist, idx = NearestNeighbors(n_neighbors=k + 1).fit(Xp).kneighbors(Xp)
    # the first neighbour is usually the sample itself, but not among duplicates: drop, per
    # row, the sample itself if listed, else the farthest neighbour
    own = idx == np.arange(n)[:, None]
    drop = np.where(own.any(axis=1), own.argmax(axis=1), k)
    keep = np.ones_like(own)
    keep[np.arange(n), drop] = False
    dist, idx = dist[keep].reshape(n, k), idx[keep].reshape(n, k)
    src, dst = np.repeat(np.arange(n), k), idx.ravel()
    # duplicated parameters with different solutions get a huge ratio (a jump), equal ones 0
    ratio = _edge_norms(Xz, src, dst) / np.maximum(dist.ravel(), 1e-12)
    scale = _local_scale(ratio.reshape(n, k), idx)
    floor = 1e-12 * max(float(np.median(ratio)), 1e-300)
    rho = ratio / np.maximum(np.minimum(scale[src], scale[dst]), floor)
    return _Graph(Xp, Xq, src, dst, rho)


def _local_scale(ratio: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Typical edge ratio near each sample, from its edge ratios ``(n, k)`` and neighbours:
    the median of the sample's edges, then the lowest such median within two hops of it
    (next to a jump many of a sample's edges cross it and inflate its median, and where two
    groups interleave over a band so do those of all its neighbours)."""
    scale = np.median(ratio, axis=1)
    for _ in range(2):
        scale = np.minimum(scale, scale[idx].min(axis=1))
    return scale


def over_split(P: np.ndarray, Z: np.ndarray, *, n_neighbors: int = N_NEIGHBORS,
               random_state: int = 0) -> np.ndarray:
    """The regions ``clustering="auto"`` starts from (before any merge), shape ``(n,)``."""
    return _regions(_graph(check_matrix("P", P), check_matrix("Z", Z), n_neighbors),
                    random_state)


def _regions(g: _Graph, random_state: int) -> np.ndarray:
    """The over-split: k-means clusters on [P, Z] (each block with the same total variance),
    cut where single edges already show a jump (samples touching an edge whose normalised
    ratio is EDGE_JUMP_FACTOR times the median are set aside), split into connected parts on
    the graph; the set-aside samples join the part of their most continuous edge, and parts
    too small to fit join their neighbour nearest in Z."""
    n, d = g.Xp.shape
    n_regions = int(np.clip(n // (SAMPLES_PER_REGION * (d + 1)), MIN_REGIONS, MAX_REGIONS))
    n_regions = min(n_regions, n)
    features = _features(g)
    km = KMeans(n_clusters=n_regions, n_init=N_INIT, random_state=random_state)
    cluster = km.fit_predict(features)
    log_rho = np.log(np.maximum(g.rho, 1e-300))
    jump = log_rho > float(np.median(log_rho)) + np.log(EDGE_JUMP_FACTOR)
    band = np.zeros(n, dtype=bool)
    band[g.src[jump]] = band[g.dst[jump]] = True
    inner = (cluster[g.src] == cluster[g.dst]) & ~band[g.src] & ~band[g.dst]
    region = np.where(band, -1, _components(n, g.src[inner], g.dst[inner]))
    region = _join_band(region, g.src, g.dst, g.rho)
    min_size = MIN_REGION_PER_FEATURE * (d + 1)
    dz = _edge_norms(g.Xq, g.src, g.dst)
    while True:
        sizes = np.bincount(region)
        small = sizes[region] < min_size
        out = small[g.src] & ~small[g.dst]
        if not out.any():
            return np.unique(region, return_inverse=True)[1]
        frm, to = region[g.src[out]], region[g.dst[out]]
        order = np.lexsort((dz[out], frm))
        frm, to = frm[order], to[order]
        first = np.r_[True, frm[1:] != frm[:-1]]
        target = np.arange(len(sizes))
        target[frm[first]] = to[first]
        region = target[region]


def _features(g: _Graph) -> np.ndarray:
    """[P, Z] with the parameters weighted to the solutions' total variance."""
    total = g.Xq.var(axis=0).sum()
    weight = np.sqrt(total / g.Xp.shape[1]) if total > 0 else 1.0
    return np.column_stack([weight * g.Xp, g.Xq])


def _join_band(labels: np.ndarray, src: np.ndarray, dst: np.ndarray,
               rho: np.ndarray) -> np.ndarray:
    """Give the unlabelled (-1) samples labels by growing the labelled parts over the edges in
    order of increasing ratio (seeded region growing): a sample joins the part it reaches
    through the most continuous edge, possibly via other unlabelled samples. What no part
    reaches forms its own components."""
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
        _, i, part = heapq.heappop(heap)
        if labels[i] >= 0:
            continue
        labels[i] = part
        nb, nw = b[starts[i]:starts[i + 1]], w[starts[i]:starts[i + 1]]
        for j, wj in zip(nb.tolist(), nw.tolist(), strict=True):
            if labels[j] < 0:
                heapq.heappush(heap, (wj, j, part))
    rest = labels < 0
    if rest.any():
        both = rest[src] & rest[dst]
        pairs = _components(n, src[both], dst[both])
        labels[rest] = labels.max() + 1 + pairs[rest]
    return np.unique(labels, return_inverse=True)[1]


def _edge_norms(X: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    out = np.empty(len(src))
    for start in range(0, len(src), EDGE_CHUNK):
        part = slice(start, start + EDGE_CHUNK)
        out[part] = np.linalg.norm(X[src[part]] - X[dst[part]], axis=1)
    return out


def _local_fit(P: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Ridge-linear fit Z ~ P: (centre, coefficients incl. intercept, leave-one-out RMS error
    norm). The ridge keeps slopes finite where a side is one sample wide in some direction."""
    centre, spread = P.mean(axis=0), P.std(axis=0) + 1e-9
    X = np.column_stack([np.ones(len(P)), (P - centre) / spread])
    penalty = RIDGE * len(P) * np.diag(np.r_[0.0, np.ones(X.shape[1] - 1)])
    inv = np.linalg.inv(X.T @ X + penalty)
    W = inv @ X.T @ Z
    leverage = np.einsum("ij,jk,ik->i", X, inv, X)
    loo = (Z - X @ W) / np.maximum(1 - leverage, 0.05)[:, None]
    return np.r_[centre, spread], W, float(np.sqrt(np.mean(np.sum(loo**2, axis=1))))


def _evaluate(fit: tuple[np.ndarray, np.ndarray, float], p: np.ndarray) -> np.ndarray:
    scale, W, _ = fit
    d = len(p)
    return np.r_[1.0, (p - scale[:d]) / scale[d:]] @ W


def _spread_points(X: np.ndarray, m: int) -> np.ndarray:
    """Indices of ``m`` rows of ``X`` spread out (farthest-point order from the most central)."""
    chosen = [int(np.argmin(np.linalg.norm(X - X.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(X - X[chosen[0]], axis=1)
    while len(chosen) < min(m, len(X)):
        j = int(np.argmax(dist))
        chosen.append(j)
        dist = np.minimum(dist, np.linalg.norm(X - X[j], axis=1))
    return np.array(chosen)


def _border_statistics(g: _Graph, region: np.ndarray) -> list[tuple[int, int, int, np.ndarray]]:
    """(region a, region b, border edges, the continuity statistic at each anchor) of every
    tested pair."""
    n_regions = int(region.max()) + 1
    d = g.Xp.shape[1]
    members = [np.flatnonzero(region == r) for r in range(n_regions)]
    fit_n = FIT_SAMPLES_PER_FEATURE * (d + 2)
    trees = [NearestNeighbors(n_neighbors=min(fit_n, len(m))).fit(g.Xp[m]) for m in members]
    ra, rb = region[g.src], region[g.dst]
    cross = ra != rb
    lo, hi = np.minimum(ra, rb)[cross], np.maximum(ra, rb)[cross]
    mid = 0.5 * (g.Xp[g.src[cross]] + g.Xp[g.dst[cross]])
    key = lo * n_regions + hi
    order = np.argsort(key, kind="stable")
    key, mid = key[order], mid[order]
    keys, starts = np.unique(key, return_index=True)
    starts = np.r_[starts, len(key)]
    out = []
    for t, pair in enumerate(keys.tolist()):
        a, b = divmod(pair, n_regions)
        border = mid[starts[t]:starts[t + 1]]
        if len(border) < MIN_BORDER_EDGES:
            continue
        anchors = border[_spread_points(border, ANCHORS)]
        near = [trees[r].kneighbors(anchors, return_distance=False) for r in (a, b)]
        ratios = []
        for i, p in enumerate(anchors):
            fa, fb = (_local_fit(g.Xp[members[r][rows[i]]], g.Xq[members[r][rows[i]]])
                      for r, rows in zip((a, b), near, strict=True))
            error = np.hypot(fa[2], fb[2])
            gap = float(np.linalg.norm(_evaluate(fa, p) - _evaluate(fb, p)))
            ratios.append(gap / error if error > 0 else (0.0 if gap == 0 else np.inf))
        out.append((a, b, len(border), np.array(ratios)))
    return out


def _border_median(pairs: list[tuple[np.ndarray, int]]) -> tuple[float, int]:
    """Weighted median continuity statistic over the anchors of a group border's region pairs
    (each pair's anchors share its number of edges), and the border's edges."""
    stats = np.concatenate([ratios for ratios, _ in pairs])
    weights = np.concatenate([np.full(len(ratios), edges / len(ratios)) for ratios, edges in pairs])
    order = np.argsort(stats, kind="stable")
    cum = np.cumsum(weights[order])
    return float(stats[order][np.searchsorted(cum, 0.5 * cum[-1])]), sum(e for _, e in pairs)


def _merge(n_regions: int, tests: list[tuple[int, int, int, np.ndarray]], sizes: np.ndarray,
           threshold: float) -> tuple[np.ndarray, list[dict]]:
    """Agglomerate regions into groups (see the comment above): the group of every region
    and the merges in order."""
    group = np.arange(n_regions)
    merges = []
    while True:
        summary = _group_borders(group, np.arange(n_regions), tests)
        best = min(summary, key=lambda k: (summary[k][0], k), default=None)
        if best is None or summary[best][0] >= threshold:
            return group, merges
        highest = max((m["statistic"] for m in merges), default=0.0)
        if summary[best][0] >= GAP_FLOOR and summary[best][0] > GAP_FACTOR * highest:
            return group, merges
        x, y = best
        merges.append({"sizes": [int(sizes[group == x].sum()), int(sizes[group == y].sum())],
                       "statistic": summary[best][0], "edges": summary[best][1]})
        group[group == y] = x


def find_continuous_groups(
    P: np.ndarray,
    Z: np.ndarray,
    *,
    n_neighbors: int = N_NEIGHBORS,
    threshold: float = JUMP_THRESHOLD,
    min_group_fraction: float = MIN_GROUP_FRACTION,
    random_state: int = 0,
) -> tuple[np.ndarray, GroupReport]:
    """Split the samples into groups inside which ``Z`` varies continuously with ``P``.

    See the comment above for the method.

    Args:
        P: Parameters, shape ``(n_samples, n_features)``, finite.
        Z: Solutions, shape ``(n_samples, n_outputs)``, finite.
        n_neighbors: Neighbours per sample in the graph.
        threshold: Two groups merge while their border's continuity statistic is under this.
        min_group_fraction: Groups below this share of the samples are merged into neighbours.
        random_state: Seed of the over-split's k-means.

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
    if not (is_real(threshold) and threshold > 0):
        raise MoEError(f"threshold must be a number > 0, got {threshold!r}")
    if not (is_real(min_group_fraction) and 0 <= min_group_fraction < 1):
        raise MoEError(f"min_group_fraction must be in [0, 1), got {min_group_fraction!r}")
    g = _graph(P, Z, n_neighbors)
    region = _regions(g, random_state)
    n_regions = int(region.max()) + 1
    sizes = np.bincount(region)
    tests = _border_statistics(g, region)
    group, merges = _merge(n_regions, tests, sizes, float(threshold))
    labels = np.unique(group[region], return_inverse=True)[1]
    min_size = max(2, int(np.ceil(min_group_fraction * n)))
    labels, n_small = _merge_small(labels, region, tests, min_size)
    kept_apart = _final_borders(labels, region, tests)
    labels = _vote(labels, _features(g), g.src, g.dst)
    # number the groups in order of their first sample, so that equal input gives equal labels
    # (the borders kept apart renumbered alike)
    values, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    renumbered = np.argsort(np.argsort(first))
    labels = renumbered[inverse].astype(np.int64)
    number = dict(zip(values.tolist(), renumbered.tolist(), strict=True))
    kept_apart = sorted(({**k, "groups": sorted(number[g] for g in k["groups"])}
                         for k in kept_apart if all(g in number for g in k["groups"])),
                        key=lambda k: k["groups"])
    report = GroupReport(
        sizes=[int(c) for c in np.bincount(labels)],
        n_neighbors=min(n_neighbors, n - 1),
        n_regions=n_regions,
        n_pairs=len(tests),
        threshold=float(threshold),
        merges=merges,
        kept_apart=kept_apart,
        n_small_merged=n_small,
        min_group_size=min_size,
        seconds=time.perf_counter() - t0,
    )
    return labels, report


def _group_borders(labels: np.ndarray, region: np.ndarray,
                   tests: list[tuple[int, int, int, np.ndarray]]) -> dict[tuple[int, int],
                                                                      tuple[float, int]]:
    """(statistic, edges) of the border between every two bordering groups of ``labels`` (the
    group of every sample of ``region``, constant over each region)."""
    of_region = np.zeros(int(region.max()) + 1, dtype=np.int64)
    of_region[region] = labels
    borders: dict[tuple[int, int], list[tuple[np.ndarray, int]]] = {}
    for a, b, edges, ratios in tests:
        ga, gb = int(of_region[a]), int(of_region[b])
        if ga != gb:
            borders.setdefault((min(ga, gb), max(ga, gb)), []).append((ratios, edges))
    return {k: _border_median(v) for k, v in sorted(borders.items())}


def _final_borders(labels: np.ndarray, region: np.ndarray,
                   tests: list[tuple[int, int, int, np.ndarray]]) -> list[dict[str, Any]]:
    return [{"groups": list(k), "statistic": s, "edges": e}
            for k, (s, e) in _group_borders(labels, region, tests).items()]


def _merge_small(labels: np.ndarray, region: np.ndarray,
                 tests: list[tuple[int, int, int, np.ndarray]],
                 min_size: int) -> tuple[np.ndarray, int]:
    """Merge every group under ``min_size`` samples into the bordering group with the lowest
    statistic, smallest first, until none is left (or a small one borders no group). Returns
    the labels and the number of samples merged."""
    merged = 0
    while True:
        sizes = np.bincount(labels)
        borders = _group_borders(labels, region, tests)
        options = sorted((sizes[small], stat, small, other)
                         for (a, b), (stat, _) in borders.items()
                         for small, other in ((a, b), (b, a)) if sizes[small] < min_size)
        if len(sizes) == 1 or not options:
            return labels, merged
        _, _, small, other = options[0]
        merged += int(sizes[small])
        labels = np.unique(np.where(labels == small, other, labels), return_inverse=True)[1]


def _vote(labels: np.ndarray, features: np.ndarray, src: np.ndarray,
          dst: np.ndarray) -> np.ndarray:
    """Relabel the samples near a group border (within one edge of an edge between groups)
    by the majority of their nearest neighbours in the over-split's features [P, Z] (their own
    label breaking ties), until nothing changes (at most VOTE_SWEEPS times): a region's border
    follows k-means' cells, not the jump, and where a cell reaches across a jump its samples
    have their nearest neighbours in [P, Z] on their own side."""
    n = len(labels)
    near = np.zeros(n, dtype=bool)
    cross = labels[src] != labels[dst]
    near[src[cross]] = near[dst[cross]] = True
    near[src[near[dst]]] = near[dst[near[src]]] = True
    voters = np.flatnonzero(near)
    if len(voters) == 0:
        return labels
    nn = NearestNeighbors(n_neighbors=min(VOTE_NEIGHBORS, n - 1) + 1).fit(features)
    _, idx = nn.kneighbors(features[voters])
    rows = np.repeat(np.arange(len(voters)), idx.shape[1] - 1)
    for _ in range(VOTE_SWEEPS):
        counts = np.zeros((len(voters), int(labels.max()) + 1))
        np.add.at(counts, (rows, labels[idx[:, 1:]].ravel()), 1.0)
        counts[np.arange(len(voters)), labels[voters]] += 0.5
        new = counts.argmax(axis=1)
        if np.array_equal(new, labels[voters]):
            break
        labels = labels.copy()
        labels[voters] = new
    return labels


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected components of the undirected graph on ``n`` nodes with edges ``a - b``."""
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    return connected_components(graph, directed=False)[1]
