"""How much a row's success depends on the model's seed, and why its rollouts fail.

On an experiment's datasets (``trajmoe run`` / ``reproduce`` output: data/train,
data/validation), each of the config's ``--models`` rows is refitted with every ``--seeds``
seed (the config's own seed first: the baseline each other seed is compared with) and tracked
from the validation states by the config's tracker. Per row and seed: the successes, the
failures by reason, the failed states; with ``--experts``, for each failed state of a MoE, the
class of the state's exact solution, the gate's three highest probabilities and the outcome of
every expert's own prediction tracked from it (and the class each expert's group holds most).

    python bench/model_seeds.py eval/configs/quadrotor.toml --run runs/quadrotor \\
        --models moe-auto,moe-custom --seeds 0,1,2 [--experts] [--out seeds.json]

Models are cached in ``RUN/seeds/<row>-s<seed>`` and rollouts in ``RUN/seeds/rollouts`` (the
config's seed: the run's own), so a second call costs only what is new.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from sklearn.metrics.cluster import contingency_matrix

from eval.config import ExperimentConfig
from eval.evaluation import evaluate
from eval.experiment import fit_or_load
from optimal_control.dataset import load_dataset
from optimal_control.registry import get_system


def group_classes(model, system, train) -> np.ndarray | None:
    """The class most of each expert's training samples belong to (None: not a MoE)."""
    labels = getattr(model, "labels_", None)
    if labels is None:
        return None
    classes = system.classes(train.Z[train.converged])
    return np.unique(classes)[contingency_matrix(labels, classes).argmax(axis=1)]


def expert_outcomes(model, system, tracker, val, states: np.ndarray, owner,
                    workers: int) -> list[dict]:
    """Every expert's prediction tracked from each of ``states`` (one batch of rollouts)."""
    k = model.n_experts_
    order, Z = model.predict_top(val.P[states], k)
    proba = model.predict_proba(val.P[states])
    truth = system.classes(val.Z[states])
    res = tracker.rollout_batch(np.repeat(val.P[states], k, axis=0), Z.reshape(-1, Z.shape[-1]),
                                workers=workers)
    reason = res.reason.reshape(len(states), k)
    return [{
        "state": int(i), "class": int(truth[j]), "gate": int(order[j, 0]),
        "gate_probabilities": np.round(np.sort(proba[j])[::-1][:3], 3).tolist(),
        "experts": {int(e): {"class": int(owner[e]), "outcome": str(reason[j, c])}
                    for c, e in sorted(enumerate(order[j]), key=lambda ce: ce[1])},
    } for j, i in enumerate(states)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="experiment config (TOML) the run was made with")
    parser.add_argument("--run", required=True, type=Path, help="the run's output directory")
    parser.add_argument("--models", required=True, help="row ids, comma-separated")
    parser.add_argument("--seeds", default="0,1,2", help="model seeds, comma-separated [0,1,2]")
    parser.add_argument("--experts", action="store_true",
                        help="track every expert's prediction from each failed state")
    parser.add_argument("--workers", type=int, default=2, help="rollout workers [2]")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args()
    cfg = ExperimentConfig.load(args.config)
    system = get_system(cfg.system)
    tracker = cfg.tracker(system)
    train = load_dataset(args.run / "data" / "train", system=system)
    val = load_dataset(args.run / "data" / "validation", system=system)
    specs = {s.id: s for s in cfg.models}
    unknown = [m for m in args.models.split(",") if m not in specs]
    if unknown:
        parser.exit(2, f"model_seeds.py: no row {', '.join(unknown)} in {args.config}\n")
    seeds = [int(s) for s in args.seeds.split(",")]
    seeds = [cfg.seed] + [s for s in seeds if s != cfg.seed]
    results = {}
    for mid in args.models.split(","):
        for seed in seeds:
            t0 = time.perf_counter()
            own = seed == cfg.seed  # the run's own model and rollouts
            folder = args.run / "models" / mid if own else args.run / "seeds" / f"{mid}-s{seed}"
            model, _ = fit_or_load(specs[mid], system, train, folder, seed)
            cache = (args.run / "rollouts" / f"{mid}.npz" if own
                     else args.run / "seeds" / "rollouts" / f"{mid}-s{seed}.npz")
            ev = evaluate(model, val.P, tracker, exact=val.Z, exact_mask=val.converged,
                          cache=cache,
                          key={"validation": val.manifest_hash, "model": model.metadata_},
                          workers=args.workers)
            failed = np.flatnonzero(~ev.rollouts.success)
            row = {"row": mid, "seed": seed, "success": int(ev.n_success), "n": ev.n,
                   "reasons": {k: v for k, v in ev.rollouts.counts().items() if k != "ok"},
                   "failed_states": failed.tolist(),
                   "groups": getattr(model, "n_experts_", None),
                   "seconds": round(time.perf_counter() - t0, 1)}
            owner = group_classes(model, system, train) if args.experts else None
            if owner is not None and len(failed):
                row["failures"] = expert_outcomes(model, system, tracker, val, failed, owner,
                                                  args.workers)
            results[f"{mid}-s{seed}"] = row
            base = results[f"{mid}-s{cfg.seed}"]["success"]
            print(f"{mid} seed {seed}: {row['success']}/{row['n']} ({row['success'] - base:+d} "
                  f"against seed {cfg.seed}), {row['reasons'] or 'no failures'}, "
                  f"failed states {row['failed_states']}", flush=True)
            for f in row.get("failures", []):
                experts = ", ".join(f"{e} ({x['class']}): {x['outcome']}"
                                    for e, x in f["experts"].items())
                print(f"  state {f['state']} (class {f['class']}): gate picks {f['gate']} "
                      f"(p {f['gate_probabilities']}); experts {experts}", flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
