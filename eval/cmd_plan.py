"""``trajmoe plan``: optimal trajectories from states, a model's guesses polished by the solver."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from eval import args as args_
from optimal_control.errors import TrajmoeError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plan",
        help="the optimal trajectory from each state: a model's guesses polished by the solver",
        description="For each state, the trajectories of the model's k most probable experts "
        "(--candidates; an SNN gives one) warm start the system's compiled NLP (--solver); the "
        "best converged solution is kept, with its cost, goal, iterations, latency and which "
        "candidate won. When none converges the system's cold starts run, and the result says "
        "so. With --data, the states are a dataset's and each plan's cost is compared with "
        "the dataset's (its global optimum).",
    )
    p.add_argument("--model", required=True, type=Path, help="model directory (`trajmoe train`)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="a dataset: plan from its states")
    src.add_argument("--states", type=Path, metavar="FILE.npy", help="states, shape (n, nx)")
    p.add_argument("--candidates", type=int, default=1, metavar="K",
                   help="experts whose guesses warm start the solver, 1 .. the model's [1]")
    p.add_argument("--min-probability", type=float, default=0.0, metavar="P",
                   help="skip the candidates after the first whose gate probability is below P "
                   "[0: polish every candidate]")
    p.add_argument("--solver", choices=("ipopt", "fatrop"), default="ipopt",
                   help="the NLP solver: IPOPT, or FATROP (stage-wise Riccati) [ipopt]")
    p.add_argument("--memory", type=Path, metavar="DIR",
                   help="a training set of the model's system: each guess is polished from the "
                   "multipliers of a nearby training optimum (each computed once, first, on the "
                   "--workers; IPOPT only)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes polishing the plans (the model is queried once) [1]")
    p.add_argument("--out", type=Path, metavar="FILE.npz",
                   help="write the plans (z, cost, converged, goal, candidate, expert, "
                   "iterations, seconds, cold) here")
    p.add_argument("--no-codegen", action="store_true",
                   help="CasADi's interpreted functions instead of the NLP compiled by gcc")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_plan)


def cmd_plan(args) -> int:
    from moe import ModelFileError, load_model
    from optimal_control.planner import Planner
    from optimal_control.registry import get_system

    try:
        model = load_model(args.model)
    except ModelFileError as exc:
        raise TrajmoeError(str(exc)) from None
    reference = None
    if args.data is not None:
        from optimal_control.dataset import load_dataset

        ds = load_dataset(args.data)
        system, states = ds.system, ds.P
        reference = np.where(ds.converged, ds.cost, np.nan)
    else:
        name = model.metadata_.get("system")
        if name is None:
            raise TrajmoeError(f"{args.model}: the model does not record its system; pass "
                               "--data instead of --states")
        system = get_system(name)
        try:
            states = np.load(args.states, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise TrajmoeError(f"--states {args.states}: not a readable .npy file ({exc})") \
                from None
    if args.out is not None:
        args_.writable_file(args.out, "--out")
    if args.workers < 1:
        raise TrajmoeError(f"--workers must be >= 1, got {args.workers}")
    memory = None
    if args.memory is not None:
        from optimal_control.dataset import load_dataset
        from optimal_control.planner import MultiplierMemory

        memory = MultiplierMemory.from_dataset(load_dataset(args.memory),
                                               codegen=not args.no_codegen)
    planner = Planner(system, model, candidates=args.candidates,
                      min_probability=args.min_probability, solver=args.solver,
                      codegen=not args.no_codegen, memory=memory)
    states = planner.check_states(states)
    from tqdm import tqdm

    if memory is not None:
        with tqdm(total=len(memory.needed(states)), desc="multiplier memory",
                  unit="solution") as bar:
            memory.fill(states, workers=args.workers, progress=lambda k: bar.update(k - bar.n))
    bar = tqdm(total=len(states), desc="planning", unit="state")
    try:
        plans = planner.plan_batch(states, workers=args.workers,
                                   progress=lambda k: bar.update(k - bar.n))
    finally:
        bar.close()
    cost = np.array([p.cost for p in plans])
    seconds = np.array([p.seconds for p in plans])
    summary = {
        "system": system.name, "model": str(args.model), "candidates": args.candidates,
        "solver": args.solver, "workers": args.workers,
        "memory": None if args.memory is None else str(args.memory),
        "n": len(plans), "converged": int(sum(p.converged for p in plans)),
        "cold_fallbacks": int(sum(p.cold for p in plans)),
        "median_ms": float(np.median(seconds) * 1e3) if len(plans) else None,
        "p95_ms": float(np.percentile(seconds, 95) * 1e3) if len(plans) else None,
        "median_iterations": float(np.median([p.total_iterations for p in plans]))
        if len(plans) else None,
    }
    if reference is not None:
        known = np.isfinite(reference)
        within = cost[known] <= reference[known] + 1e-3 * np.abs(reference[known])
        summary.update(reference_n=int(known.sum()), within_0_1_percent=int(within.sum()))
    if args.out is not None:
        from optimal_control.files import atomic_path

        fields = ("cost", "converged", "goal", "candidate", "expert", "iterations",
                  "total_iterations", "seconds", "cold")
        with atomic_path(args.out) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, states=states, z=np.array([p.z for p in plans]),
                     **{f: np.array([getattr(p, f) for p in plans]) for f in fields})
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        lines = [f"{summary['converged']}/{summary['n']} planned ({summary['cold_fallbacks']} "
                 f"by the cold starts), median {summary['median_ms']:.1f} ms, p95 "
                 f"{summary['p95_ms']:.1f} ms, median {summary['median_iterations']:.0f} "
                 f"{'FATROP' if args.solver == 'fatrop' else 'IPOPT'} iterations"]
        if reference is not None:
            lines.append(f"within 0.1 % of the dataset's cost: {summary['within_0_1_percent']}"
                         f" of {summary['reference_n']}")
        if args.out is not None:
            lines.append(f"wrote {args.out}")
        print("\n".join(lines))
    return 0
