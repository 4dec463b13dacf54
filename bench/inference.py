"""Prediction speed: one MoE query against a warm-started IPOPT solve of the same OCP.

For each system (pendulum; vehicle when a complete dataset is found) in one run:

- a MoE (custom clustering, the design's sizes) trained on the system's dataset with a small
  epoch budget (latency does not depend on how well it is trained);
- MoE latency on single queries: ``fast_predictor()`` (the unchecked one-query closure),
  ``predict_one`` (checked) and ``predict`` on a (1, d) array, over seeded validation initial
  states (after a warm-up): wall and thread CPU time per query, timed in blocks of 20 queries
  (one clock read per block: a thread_time read costs ~0.25 us, a tenth of a query), p50/p90
  over the blocks;
- MoE batch throughput: ``predict`` on (1000, d) batches, queries/s;
- IPOPT warm-started solves of the same OCP (``optimal_control.ocp.Transcription``, the NLP built
  once, compiled C code when available): for each validation state, the nearest converged
  dataset sample (in the sampling box's scaled coordinates) is re-solved from its stored solution
  to obtain its multipliers, then the validation state is solved from that solution, primal +
  duals (``Transcription.solve(x0, goal, z, lam_x, lam_g)``), with the neighbour's goal. Only the
  second solve is timed. p50/p90 wall time, iterations, convergence; its throughput (solves/s on
  one core = 1 / mean time).

Prints a side-by-side table and the ratios (target: one MoE query, the fast path, >= 1000x
faster than the warm-started solve), in thread CPU time, on which the target is judged (robust
to a loaded machine), and in wall time. Torch, MUMPS and the MoE run on one thread each.

    python bench/inference.py [--systems pendulum vehicle] [--pairs 50] [--queries 2000]
                              [--batch 1000] [--max-epochs 100] [--no-codegen] [--generate N]
                              [--generate-vehicle N] [--data DIR] [--cache DIR]

Datasets: the ones ``trajmoe reproduce SYSTEM`` writes, ``runs/{system}/data/train``, else
``runs/{system}/data/validation``, in the repository (complete ones only, i.e. with a manifest
that verifies; ``--data DIR`` looks in ``DIR/{system}/data/...`` instead); else the pendulum
generates a small one (``--generate`` samples, default 300, kept in ``runs/bench``); the vehicle
is skipped with a note unless ``--generate-vehicle N`` is given.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

# run as a script from anywhere: the repository's packages first
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

RUNS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "runs")
SIZES = {  # classifier hidden, regressor hidden (DESIGN.md, Learning)
    "pendulum": ((50,), (20,)),
    "vehicle": ((500,), "scaled:500"),
}


def find_dataset(name: str, runs: str, generate_n: int | None, cache: str):
    """(Dataset, where it came from) or (None, why not)."""
    from optimal_control.dataset import DatasetError, load_dataset

    notes = []
    for split in ("train", "validation"):
        d = os.path.join(runs, name, "data", split)
        if not os.path.exists(os.path.join(d, "manifest.json")):
            notes.append(f"{d} incomplete or missing")
            continue
        try:
            return load_dataset(d), d
        except DatasetError as exc:
            notes.append(str(exc))
    if not generate_n:
        return None, "; ".join(notes)
    from optimal_control.generate import generate

    out = os.path.join(cache, f"{name}-train-n{generate_n}")
    print(f"[{name}] no dataset ({'; '.join(notes)}); generating {generate_n} samples "
          f"into {out}", flush=True)
    return generate(name, out, n=generate_n, workers=1, progress=False), out + " (generated)"


def train_moe(system, ds, max_epochs: int):
    from moe import MoE

    P, Z = ds.training_arrays()
    labels = ds.labels[ds.converged]
    clf, reg = SIZES.get(system.name, ((50,), (20,)))
    model = MoE(system.n_experts, clustering="custom", classifier_hidden=clf,
                regressor_hidden=reg, max_epochs=max_epochs, n_threads=1, random_state=0)
    t = time.perf_counter()
    model.fit(P, Z, labels)
    return model, time.perf_counter() - t, len(P)


def _block_times(f, Q: np.ndarray, block: int, arg=lambda q: q) -> tuple[np.ndarray, np.ndarray]:
    """Per-query wall and thread-CPU time of ``f`` over consecutive blocks of ``block`` queries.

    A block is timed as a whole and divided by its size: a clock read (thread_time is a
    ~0.25 us system call) is then not part of a ~2 us query's time."""
    args = [arg(q) for q in Q]
    starts = range(0, len(args) - block + 1, block)
    wall, cpu = np.empty(len(starts)), np.empty(len(starts))
    for i, s in enumerate(starts):
        chunk = args[s : s + block]
        c, t = time.thread_time(), time.perf_counter()
        for a in chunk:
            f(a)
        wall[i], cpu[i] = (time.perf_counter() - t) / block, (time.thread_time() - c) / block
    return wall, cpu


def moe_latency(model, Q: np.ndarray, batch: int, repeats: int = 20, block: int = 20) -> dict:
    fast = model.fast_predictor()
    Q = np.ascontiguousarray(Q, dtype=np.float64)
    calls = {
        "fast": (fast, lambda q: q),
        "one": (model.predict_one, lambda q: q),
        "arr": (model.predict, lambda q: q[None]),
    }
    for f, arg in calls.values():  # warm-up
        for q in Q[:200]:
            f(arg(q))
    out = {}
    for name, (f, arg) in calls.items():
        wall, cpu = _block_times(f, Q, block, arg)
        out[f"{name}_p50"] = float(np.median(wall))
        out[f"{name}_p90"] = float(np.percentile(wall, 90))
        out[f"{name}_cpu_p50"] = float(np.median(cpu))
    rng = np.random.default_rng(0)
    B = Q[rng.integers(0, len(Q), size=batch)]
    model.predict(B)
    t_b = np.empty(repeats)
    for r in range(repeats):
        t = time.perf_counter()
        model.predict(B)
        t_b[r] = time.perf_counter() - t
    out.update({"batch_s": float(np.median(t_b)), "batch_qps": float(batch / np.median(t_b)),
                "block": block})
    return out


def ipopt_warm(system, ds, Q: np.ndarray, codegen: bool) -> dict:
    from scipy.spatial import cKDTree

    from optimal_control.ocp import Transcription, compile_library

    lib = compile_library(system) if codegen else None
    tr = Transcription(system, library=lib)
    lo, hi = np.asarray(system.sampling.lower), np.asarray(system.sampling.upper)
    scale = np.where(hi > lo, hi - lo, 1.0)
    src = np.flatnonzero(ds.converged)
    tree = cKDTree((ds.P[src] - lo) / scale)
    _, nb = tree.query((Q - lo) / scale, k=1)
    times, cpu, iters, conv, dist = [], [], [], [], []
    prep_fail = 0
    for x0, j in zip(Q, src[np.atleast_1d(nb)], strict=True):
        goal = int(ds.goal[j])
        # the neighbour's multipliers: re-solve it from its stored optimum (not timed)
        base = tr.solve(ds.P[j], goal, ds.Z[j])
        if not base.converged:
            prep_fail += 1
            continue
        c, t = time.thread_time(), time.perf_counter()
        r = tr.solve(x0, goal, base.z, base.lam_x, base.lam_g)
        times.append(time.perf_counter() - t)
        cpu.append(time.thread_time() - c)
        iters.append(r.iterations)
        conv.append(r.converged)
        dist.append(float(np.linalg.norm((x0 - ds.P[j]) / scale)))
    times, iters, conv = np.asarray(times), np.asarray(iters), np.asarray(conv, bool)
    ok = times[conv] if conv.any() else times
    return {
        "codegen": tr.library is not None, "n": len(times), "converged": int(conv.sum()),
        "prep_fail": prep_fail,
        "p50": float(np.median(times)), "p90": float(np.percentile(times, 90)),
        "cpu_p50": float(np.median(cpu)),
        "p50_converged": float(np.median(ok)), "iters_p50": float(np.median(iters)),
        "qps": float(1.0 / times.mean()), "dist_p50": float(np.median(dist)),
    }


def fmt_t(s: float) -> str:
    if s < 1e-3:
        return f"{s * 1e6:.1f} us"
    if s < 1:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="+", default=["pendulum", "vehicle"])
    ap.add_argument("--pairs", type=int, default=50, help="warm-started IPOPT solves [50]")
    ap.add_argument("--queries", type=int, default=2000, help="single MoE queries timed [2000]")
    ap.add_argument("--batch", type=int, default=1000, help="batch size for throughput [1000]")
    ap.add_argument("--max-epochs", type=int, default=100, help="MoE epoch budget [100]")
    ap.add_argument("--no-codegen", action="store_true",
                    help="IPOPT with CasADi's interpreted functions instead of compiled C")
    ap.add_argument("--generate", type=int, default=300,
                    help="samples to generate for the pendulum when no dataset exists [300]")
    ap.add_argument("--generate-vehicle", type=int, default=0,
                    help="samples to generate for the vehicle when no dataset exists [0: skip]")
    ap.add_argument("--data", default=RUNS,
                    help="where `trajmoe reproduce` wrote its runs [the repository's runs/]")
    ap.add_argument("--cache", default=os.path.join(RUNS, "bench"),
                    help="where generated datasets are kept [runs/bench]")
    args = ap.parse_args()

    import torch

    from optimal_control.registry import get_system

    torch.set_num_threads(1)
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; torch threads 1, "
          f"IPOPT/MUMPS 1 thread", flush=True)
    results, notes = {}, {}
    for name in args.systems:
        system = get_system(name)
        gen = args.generate if name == "pendulum" else (
            args.generate_vehicle if name == "vehicle" else args.generate)
        ds, where = find_dataset(name, args.data, gen, args.cache)
        if ds is None:
            flag = "--generate-vehicle" if name == "vehicle" else "--generate"
            notes[name] = (f"skipped: no complete dataset ({where}); make one with `trajmoe "
                           f"reproduce {name}`, or pass {flag} N")
            print(f"[{name}] {notes[name]}", flush=True)
            continue
        print(f"[{name}] dataset {where}: {int(ds.converged.sum())}/{len(ds)} converged",
              flush=True)
        model, fit_s, n_fit = train_moe(system, ds, args.max_epochs)
        print(f"[{name}] MoE ({system.n_experts} experts) trained on {n_fit} samples in "
              f"{fit_s:.1f} s (max_epochs {args.max_epochs})", flush=True)
        Qm = system.parameters("validation", n=args.queries, seed=0)
        m = moe_latency(model, Qm, args.batch)
        print(f"[{name}] MoE timed; IPOPT: {args.pairs} warm-started solves ...", flush=True)
        w = ipopt_warm(system, ds, system.parameters("validation", n=args.pairs, seed=0),
                       codegen=not args.no_codegen)
        results[name] = (m, w, n_fit)

    cols = list(args.systems)
    rows = []

    def row(label, f):
        rows.append((label, [f(*results[c]) if c in results else "-" for c in cols]))

    row("MoE trained on (samples)", lambda m, w, n: f"{n}")
    row("MoE fast_predictor()  p50 / p90",
        lambda m, w, n: f"{fmt_t(m['fast_p50'])} / {fmt_t(m['fast_p90'])}")
    row("MoE predict_one  p50 / p90",
        lambda m, w, n: f"{fmt_t(m['one_p50'])} / {fmt_t(m['one_p90'])}")
    row("MoE predict (1, d)  p50 / p90",
        lambda m, w, n: f"{fmt_t(m['arr_p50'])} / {fmt_t(m['arr_p90'])}")
    row("MoE fast / predict_one / predict (1, d)  CPU p50",
        lambda m, w, n: f"{fmt_t(m['fast_cpu_p50'])} / {fmt_t(m['one_cpu_p50'])} / "
                        f"{fmt_t(m['arr_cpu_p50'])}")
    row("IPOPT warm solve  p50 / p90",
        lambda m, w, n: f"{fmt_t(w['p50'])} / {fmt_t(w['p90'])}")
    row("IPOPT warm solve  CPU p50", lambda m, w, n: fmt_t(w["cpu_p50"]))
    row("  converged / iterations p50",
        lambda m, w, n: f"{w['converged']}/{w['n']} / {w['iters_p50']:.0f}")
    row("  compiled NLP (codegen)", lambda m, w, n: "yes" if w["codegen"] else "no")
    row("RATIO CPU time  IPOPT / fast_predictor()",
        lambda m, w, n: f"{w['cpu_p50'] / m['fast_cpu_p50']:,.0f}x")
    row("RATIO wall time  IPOPT / fast_predictor()",
        lambda m, w, n: f"{w['p50'] / m['fast_p50']:,.0f}x")
    row("RATIO CPU time  IPOPT / predict_one",
        lambda m, w, n: f"{w['cpu_p50'] / m['one_cpu_p50']:,.0f}x")
    row("RATIO wall time  IPOPT / predict_one",
        lambda m, w, n: f"{w['p50'] / m['one_p50']:,.0f}x")
    row("RATIO CPU time  IPOPT / predict (1, d)",
        lambda m, w, n: f"{w['cpu_p50'] / m['arr_cpu_p50']:,.0f}x")
    row(f"MoE batch of {args.batch}  time / queries/s",
        lambda m, w, n: f"{fmt_t(m['batch_s'])} / {m['batch_qps']:,.0f}")
    row("IPOPT warm solves/s (1 core)", lambda m, w, n: f"{w['qps']:,.1f}")
    row("RATIO throughput  MoE batch / IPOPT",
        lambda m, w, n: f"{m['batch_qps'] / w['qps']:,.0f}x")
    width = max(len(r[0]) for r in rows) + 2
    cw = max(18, *(len(v) + 2 for _, vals in rows for v in vals))
    print()
    print("".ljust(width) + "".join(c.rjust(cw) for c in cols))
    print("-" * (width + cw * len(cols)))
    for label, vals in rows:
        print(label.ljust(width) + "".join(v.rjust(cw) for v in vals))
    for c in cols:
        if c in results:
            m, w, _ = results[c]
            for label, key in (("fast_predictor()", "fast"), ("predict_one", "one")):
                cpu = w["cpu_p50"] / m[f"{key}_cpu_p50"]
                wall = w["p50"] / m[f"{key}_p50"]
                print(f"{c}: one MoE query ({label}, p50) is {cpu:,.0f}x faster than a "
                      f"warm-started IPOPT solve in CPU time ({wall:,.0f}x in wall time); "
                      f"target >= 1000x: {'met' if cpu >= 1000 else 'NOT met'} (judged on CPU "
                      "time, robust to a loaded machine)")
        else:
            print(f"{c}: {notes.get(c, 'skipped')}")


if __name__ == "__main__":
    main()
