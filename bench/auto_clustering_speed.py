"""Time of clustering="auto" at the vehicle's scale: 120,009 samples, P of dimension 4, Z of 149.

A synthetic smooth map with three sign jumps (two planes and a cylinder, so 8 true groups) stands
in for the vehicle's data (generating that is a cluster-sized job). Prints the wall time, the
groups found and their agreement with the true ones, and the time against the paper's
clustering of the same data told its number of groups (pca-kmeans with k = 8), timed in the same
run:

    python bench/auto_clustering_speed.py
"""

from __future__ import annotations

import os
import time

import numpy as np

from moe.clustering import cluster_trajectories, find_continuous_groups


def synthetic_vehicle(n: int = 120_009, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P uniform in the vehicle's training box, Z a smooth map with three jumps, true groups."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-10, -10, -np.pi, -3.1]), np.array([10, 10, np.pi, 3.1])
    P = rng.uniform(lo, hi, size=(n, 4))
    U = (P - lo) / (hi - lo) * 2 - 1
    t = np.linspace(0, 1, 149)
    smooth = np.sin(U @ rng.normal(size=(4, 149))) + 0.5 * np.cos(2 * U @ rng.normal(size=(4, 149)))
    s1 = U[:, 2] > 0
    s2 = U[:, 3] - 0.3 * U[:, 0] > 0
    s3 = U[:, 0] ** 2 + U[:, 1] ** 2 < 0.5
    Z = smooth + (3.0 * s1[:, None] - 2.0 * s2[:, None] + 2.5 * s3[:, None]) * t
    return P, Z, (4 * s1 + 2 * s2 + s3).astype(np.int64)


def main() -> None:
    P, Z, true = synthetic_vehicle()
    t0 = time.perf_counter()
    labels, report = find_continuous_groups(P, Z)
    seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    cluster_trajectories(Z, "pca-kmeans", int(true.max()) + 1, seed=0)
    baseline = time.perf_counter() - t0
    print(f"{len(P)} samples, P {P.shape[1]}-D, Z {Z.shape[1]}-D: auto {seconds:.1f} s wall on "
          f"{os.cpu_count()} cores (load average {os.getloadavg()[0]:.1f}); pca-kmeans with "
          f"k = {int(true.max()) + 1}: {baseline:.1f} s, ratio {seconds / baseline:.1f}x")
    print(report.summary(labels, true, reference_name="true"))


if __name__ == "__main__":
    main()
