"""MoE training time at the vehicle's size, and single-query prediction latency.

Training: a synthetic problem of the vehicle's shape (120,009 samples, 4 parameters, 149
outputs, 6 clusters with a jump between them) fitted with the vehicle's sizes (classifier
(4, 500, 6); regressors one hidden layer of max(int(share * 500), 20) units) and the default
budget. Prints each stage's epochs and seconds per epoch, the total wall and CPU time, and the
worst case (every stage running its full ``max_epochs``). Target: <= 10 min on 2 cores.

Latency: ``predict_one`` on single queries (p50/p90), ``predict`` on a (1, 4) array, and batch
throughput, beside the same networks evaluated by torch under ``inference_mode``.

    python bench/moe_speed.py [--n 120009] [--threads 1] [--max-epochs 1000] [--snn]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict

# run as a script from anywhere: the repository's packages first
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from moe import SNN, EpochReport, MoE  # noqa: E402

LOW = np.array([-10.0, -10.0, -np.pi, -3.1])
HIGH = -LOW


def vehicle_like(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P (n, 4) in the vehicle's box; Z (n, 149) smooth within 6 clusters, jumping between."""
    rng = np.random.default_rng(seed)
    P = rng.uniform(LOW, HIGH, size=(n, 4))
    heading = np.digitize(P[:, 2] + 0.1 * P[:, 0], [-1.0, 1.0])  # 3 classes
    backward = (P[:, 3] + 0.2 * P[:, 1] < 0).astype(int)  # 2 classes
    labels = heading * 2 + backward
    W1 = rng.normal(size=(6, 4, 32)) / np.array([10, 10, np.pi, 3])[:, None]
    W2 = rng.normal(size=(6, 32, 149)) / 6
    offsets = rng.normal(scale=3.0, size=(6, 149))
    Z = np.empty((n, 149))
    for c in range(6):
        rows = labels == c
        Z[rows] = offsets[c] + np.tanh(P[rows] @ W1[c]) @ W2[c]
    return P, Z, labels


class StageTimer:
    """Progress callback recording epochs and wall time per stage."""

    def __init__(self) -> None:
        self.epochs: dict[str, int] = defaultdict(int)
        self.seconds: dict[str, float] = defaultdict(float)
        self.max_epochs = 0
        self._last = time.perf_counter()

    def __call__(self, report: EpochReport) -> None:
        now = time.perf_counter()
        self.seconds[report.stage] += now - self._last
        self.epochs[report.stage] = report.epoch
        self.max_epochs = report.max_epochs
        self._last = now
        if report.done:
            acc = "" if report.val_accuracy is None else f" acc {report.val_accuracy:.4f}"
            print(
                f"  {report.stage:16s} {report.epoch:5d} epochs (best {report.best_epoch:4d}) "
                f"{self.seconds[report.stage] / report.epoch * 1e3:7.1f} ms/epoch "
                f"val {report.val_loss:.4g}{acc}",
                flush=True,
            )


def time_fit(model, *args) -> None:
    timer = StageTimer()
    wall, cpu = time.perf_counter(), time.process_time()
    model.fit(*args, progress=timer)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    worst = sum(timer.seconds[s] / timer.epochs[s] * timer.max_epochs for s in timer.epochs)
    print(
        f"  fit: {wall:.1f} s wall, {cpu:.1f} s CPU; worst case (all stages to max_epochs) "
        f"{worst:.0f} s",
        flush=True,
    )


def latency(model: MoE, P: np.ndarray) -> None:
    queries = P[:10_000]
    for q in queries[:200]:
        model.predict_one(q)
    times = np.empty(len(queries))
    for i, q in enumerate(queries):
        t = time.perf_counter()
        model.predict_one(q)
        times[i] = time.perf_counter() - t
    print(
        f"  predict_one: p50 {np.median(times) * 1e6:.1f} us, "
        f"p90 {np.percentile(times, 90) * 1e6:.1f} us"
    )
    t = time.perf_counter()
    for q in queries[:2000]:
        model.predict(q[None])
    print(f"  predict (1, d): {(time.perf_counter() - t) / 2000 * 1e6:.1f} us per call")
    t = time.perf_counter()
    model.predict(queries)
    print(f"  predict (10000, d): {(time.perf_counter() - t) * 1e3:.1f} ms")
    x = torch.as_tensor(queries[:1], dtype=torch.float32)
    with torch.inference_mode():
        t = time.perf_counter()
        for _ in range(2000):
            e = int(model.classifier_(x).argmax())
            model.regressors_[e](x)
    torch_s = (time.perf_counter() - t) / 2000
    print(f"  torch inference_mode, same networks, one query: {torch_s * 1e6:.1f} us")
    print(f"  RATIO one query, torch inference_mode / predict_one p50: "
          f"{torch_s / np.median(times):.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=120_009)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--max-epochs", type=int, default=1000)
    parser.add_argument("--snn", action="store_true", help="also time the SNN (4, 200, 200, 149)")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)  # also for the torch-inference comparison
    P, Z, labels = vehicle_like(args.n)
    print(
        f"data: P {P.shape}, Z {Z.shape}, cluster sizes {np.bincount(labels).tolist()}; "
        f"{os.cpu_count()} CPUs, n_threads={args.threads}",
        flush=True,
    )
    model = MoE(
        6,
        classifier_hidden=(500,),
        regressor_hidden="scaled:500",
        max_epochs=args.max_epochs,
        n_threads=args.threads,
        random_state=0,
    )
    print("MoE custom, 6 experts:", flush=True)
    time_fit(model, P, Z, labels)
    print(
        f"  regressor widths {[r.sizes[1] for r in model.regressors_]}, "
        f"classifier held-out accuracy {model.classifier_accuracy_:.4f}"
    )
    latency(model, P)
    if args.snn:
        print("SNN (4, 200, 200, 149):", flush=True)
        time_fit(
            SNN((200, 200), max_epochs=args.max_epochs, n_threads=args.threads, random_state=0),
            P,
            Z,
        )


if __name__ == "__main__":
    main()
