"""The global optimum online: how often each way of starting the solver reaches the dataset's
optimum, and how fast, side by side in one run.

On validation states whose global optimum the experiment's dataset holds (the generator's
multi-start with neighbour sweeps: the reference cost), every method solves the system's
compiled NLP (IPOPT unless the row names FATROP) and keeps its best converged solution:

- multi-start online: every cold start of the system (each goal, each guess), the best kept:
  what a user without a model runs; its median latency is the baseline of the ratios;
- one cold start: the system's first goal and guess;
- nearest neighbours (Tang & Hauser's NNOC): the solutions of the 1 and the k nearest training
  states (standardised; scikit-learn) as warm starts;
- SNN and MoE top-1, MoE top-k (k = its experts), and top-k without the candidates the gate
  gives less than ``--min-probability``: ``Planner`` (the model's guesses polished);
- the gate-filtered top-k row again with a ``MultiplierMemory`` of the training set
  (Lembono et al.'s memory of motion): each guess polished from the multipliers of the training
  solution nearest to it among the state's 10 nearest training states (IPOPT's monotone barrier,
  tolerance 1e-4: ``MULTIPLIER_POLISH_OPTIONS``). A dataset holds no multipliers, so the memory
  is filled ahead of the timed rows (each training solution that is a neighbour of a benchmark
  state polished from itself; its time per solution is printed), as the model's fit is;
- the MoE rows with FATROP polishing (``Planner(..., solver="fatrop")``); no FATROP
  multi-start, as one of its cold starts on the vehicle does not return
  (``optimal_control.fatrop``).

Per method: the states within 0.1 % of the reference cost, the median and p95 latency per state
(model query or neighbour search included; each method warmed up on the first state, untimed),
the median solver iterations (all of a state's solves), and the median latency against the
multi-start's.

    python bench/planner.py --run runs/pendulum [--n 200] [--moe moe-custom] [--snn snn]
                            [--out planner.json]

``--run``: an experiment's output directory (``trajmoe run`` / ``reproduce``: data/train,
data/validation, models/). One process, one thread of the solver: latencies are per state,
sequential, the methods taking turns on each state.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from moe import load_model  # noqa: E402
from optimal_control.dataset import load_dataset  # noqa: E402
from optimal_control.planner import MultiplierMemory, Planner  # noqa: E402
from optimal_control.system import nearest_goal_labels  # noqa: E402

WITHIN = 1e-3  # 0.1 % of the reference cost


def best_of(tr, x0, starts):
    """(cost, total iterations) of the best converged solve over ``starts`` [(goal, guess or
    z, cold?)]."""
    cost, iterations = np.inf, 0
    for goal, start, cold in starts:
        r = tr.solve_cold(x0, goal, start) if cold else tr.polish(x0, goal, start)
        iterations += r.iterations
        if r.converged:
            cost = min(cost, r.cost)
    return cost, iterations


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="an experiment's output directory")
    ap.add_argument("--n", type=int, default=200, help="validation states (the first n) [200]")
    ap.add_argument("--moe", default="moe-custom", help="MoE model id in RUN/models")
    ap.add_argument("--snn", default="snn", help="SNN model id in RUN/models (its row is left "
                    "out when there is none)")
    ap.add_argument("--neighbours", type=int, default=5, help="k of the k-NN warm start [5]")
    ap.add_argument("--min-probability", type=float, default=0.02,
                    help="the top-k row that skips candidates the gate gives less [0.02]")
    ap.add_argument("--out", type=Path, help="also write the table as JSON")
    args = ap.parse_args(argv)
    from sklearn.neighbors import NearestNeighbors
    from tqdm import tqdm

    train = load_dataset(args.run / "data" / "train")
    val = load_dataset(args.run / "data" / "validation")
    system = val.system
    rows = np.flatnonzero(val.converged)[: args.n]
    states, reference = val.P[rows], val.cost[rows]
    moe = load_model(args.run / "models" / args.moe)
    k_top = moe.n_experts_
    planners = {}
    if (args.run / "models" / args.snn).is_dir():
        planners["snn"] = Planner(system, load_model(args.run / "models" / args.snn))
    else:
        print(f"no SNN at {args.run / 'models' / args.snn}: its row is left out")
    filtered = f"{args.moe} top-{k_top}, p >= {args.min_probability:g}"
    planners.update({f"{args.moe} top-1": Planner(system, moe),
                f"{args.moe} top-{k_top}": Planner(system, moe, candidates=k_top),
                filtered: Planner(system, moe, candidates=k_top,
                                  min_probability=args.min_probability)})
    # the multiplier memory: the solutions of the benchmark states' nearest training states,
    # each polished from itself (IPOPT's multipliers at that optimum), ahead of the timed rows
    memory = MultiplierMemory.from_dataset(train)
    t0 = time.perf_counter()
    with tqdm(total=len(memory.needed(states)), desc="multiplier memory",
              unit="solution", leave=False) as bar:
        lent = memory.fill(states, progress=lambda k: bar.update(k - bar.n))
    print(f"multiplier memory: {lent} of {bar.n} training solutions, "
          f"{1e3 * (time.perf_counter() - t0) / max(bar.n, 1):.1f} ms each "
          "(ahead of the timed rows)")
    planners[f"{filtered}, multiplier memory"] = Planner(
        system, moe, candidates=k_top, min_probability=args.min_probability, memory=memory)
    planners.update({
        f"{args.moe} top-1 (FATROP)": Planner(system, moe, solver="fatrop"),
        f"{filtered} (FATROP)": Planner(system, moe, candidates=k_top,
                                        min_probability=args.min_probability, solver="fatrop")})
    tr = planners[f"{args.moe} top-1"].transcription
    conv = train.converged
    train_P, train_Z = train.P[conv], train.Z[conv]
    mean, std = train_P.mean(axis=0), train_P.std(axis=0) + 1e-12
    nn = NearestNeighbors(n_neighbors=args.neighbours).fit((train_P - mean) / std)
    goals, guesses = range(len(system.ocp.goals)), system.ocp.guesses

    def multi_start(x0):
        return best_of(tr, x0, [(g, guess, True) for g in goals for guess in guesses])

    def one_cold(x0):
        return best_of(tr, x0, [(0, guesses[0], True)])

    def neighbours(k):
        def run(x0):
            idx = nn.kneighbors(((x0 - mean) / std)[None], n_neighbors=k,
                                return_distance=False)[0]
            starts = [(int(nearest_goal_labels(system, train_Z[i][None])[0]), train_Z[i],
                       False) for i in idx]
            return best_of(tr, x0, starts)
        return run

    def planned(planner):
        def run(x0):
            p = planner.plan(x0)
            return p.cost, p.total_iterations
        return run

    methods = {"multi-start online": multi_start, "one cold start": one_cold,
               "1-NN warm start": neighbours(1),
               f"{args.neighbours}-NN warm start": neighbours(args.neighbours),
               **{name: planned(p) for name, p in planners.items()}}

    # the methods take turns on each state (each state's order rotated), so a drift of the
    # host's speed during the run weighs on every method alike, not on the ones timed last
    names = list(methods)
    cost, its, secs = (np.empty((len(names), len(states))) for _ in range(3))
    for method in methods.values():
        method(states[0])  # warm up (first calls of the model and the solver), not timed
    for i, x0 in enumerate(tqdm(states, desc="states", unit="state", leave=False)):
        for j in np.roll(np.arange(len(names)), -i):
            t0 = time.perf_counter()
            cost[j, i], its[j, i] = methods[names[j]](x0)
            secs[j, i] = time.perf_counter() - t0
    results = {}
    for j, name in enumerate(names):
        within = cost[j] <= reference + WITHIN * np.abs(reference)
        results[name] = {"within": int(within.sum()), "n": len(states),
                         "median_ms": float(np.median(secs[j]) * 1e3),
                         "p95_ms": float(np.percentile(secs[j], 95) * 1e3),
                         "median_iterations": float(np.median(its[j])),
                         "cheaper_than_reference": int(np.sum(
                             cost[j] < reference - WITHIN * np.abs(reference)))}
    base = results["multi-start online"]["median_ms"]
    print(f"{system.name}: {len(states)} validation states of {args.run}, reference: the "
          "dataset's cost (multi-start with neighbour sweeps)")
    head = (f"{'method':<56}{'within 0.1 %':>14}{'median ms':>11}{'p95 ms':>9}"
            f"{'median its':>12}{'latency / multi-start':>23}")
    print(head + "\n" + "-" * len(head))
    for name, r in results.items():
        r["latency_ratio"] = r["median_ms"] / base
        print(f"{name:<56}{r['within']:>7}/{r['n']:<6}{r['median_ms']:>11.2f}{r['p95_ms']:>9.1f}"
              f"{r['median_iterations']:>12.0f}{r['latency_ratio']:>23.3f}")
    if args.out is not None:
        args.out.write_text(json.dumps({"system": system.name, "run": str(args.run),
                                        "methods": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
