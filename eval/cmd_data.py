"""``trajmoe generate`` and ``trajmoe dataset info``."""

from __future__ import annotations

import json
import math

from eval import args as args_
from optimal_control.errors import TrajmoeError
from optimal_control.system import FILL_MODES


def register(sub) -> None:
    g = sub.add_parser(
        "generate",
        help="solve the OCPs of a system's training or validation set into a dataset directory",
        description="Solve the OCP of every sample (all cold starts, then neighbour sweeps until "
        "no sample improves) and store the globally best trajectories. Rerun the same command "
        "after an interruption to resume.",
    )
    g.add_argument("system", help="registered system name, or path/to/file.py[:factory]")
    g.add_argument("--out", required=True, metavar="DIR", help="dataset directory")
    g.add_argument("--split", default="train", choices=("train", "validation"))
    g.add_argument("--n", type=int, default=None,
                   help="number of samples (default: the system's full split)")
    g.add_argument("--seed", type=args_.seed, default=0, help="seed of the samples [0]")
    g.add_argument("--workers", type=int, default=None,
                   help="parallel worker processes (local, default 1) or Ray CPUs (default: all "
                   "of the cluster)")
    g.add_argument("--backend", default="local", choices=("local", "ray"))
    g.add_argument("--address", default=None,
                   help="Ray cluster address (with --backend ray; default: start a local one)")
    g.add_argument("--neighbours", type=int, default=8,
                   help="neighbours each sample is re-solved from in a sweep (default 8)")
    g.add_argument("--max-sweeps", type=int, default=None,
                   help="at most this many neighbour sweeps (default: the system's, 6 unless it "
                   "says)")
    g.add_argument("--cold-fraction", type=float, default=None,
                   help="share of samples solved from every cold start (default: all when "
                   "n <= the system's cold_samples, 10000 unless it says, else a seeded subset "
                   "of that many); the rest start warm from the nearest of them")
    g.add_argument("--fill-neighbours", type=int, default=8, metavar="K",
                   help="nearest solved samples each sample outside the cold subset is first "
                   "solved warm from (default 8)")
    g.add_argument("--per-class", type=int, default=None, metavar="M",
                   help="in the fill and the sweeps, re-solve from at most M neighbours of each "
                   "expert class, nearest first (0: all; default: the system's per_class, or 2, "
                   "when a cold subset is used, else 0)")
    g.add_argument("--fill", default=None, choices=FILL_MODES,
                   help="how the samples outside the cold subset get their first solution: from "
                   "the nearest cold-solved samples (nearest), or in waves outward from them, "
                   "each from its nearest samples solved before (waves; default: the system's)")
    g.add_argument("--recheck", type=args_.class_list, default=None, metavar="C1,C2|none",
                   help="rugged expert classes: once the sweeps stop, their samples are solved "
                   "cold from the starts of those classes they have not had, then the sweeps go "
                   "on (default: the system's; none: no recheck)")
    g.add_argument("--smooth", type=args_.class_list, default=None, metavar="C1,C2|none",
                   help="expert classes whose samples the sweeps re-solve only from neighbours of "
                   "other classes (one local minimum per class; default: the system's)")
    g.add_argument("--no-codegen", action="store_true",
                   help="do not compile the NLP functions with gcc (slower)")
    g.add_argument("--no-preflight", action="store_true",
                   help="skip the preflight: before a new run of 100 samples or more, 5 of its "
                   "states are solved and their exact solutions tracked in MuJoCo (TVLQR, then "
                   "re-solving), and the run stops with a diagnosis when they cannot be tracked")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=cmd_generate)

    d = sub.add_parser("dataset", help="inspect datasets")
    dsub = d.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    info = dsub.add_parser("info", help="counts, failures, class shares, tf statistics")
    info.add_argument("dir", metavar="DIR")
    info.add_argument("--json", action="store_true", help="print machine-readable JSON")
    info.add_argument("--no-verify", action="store_true", help="skip checksum verification")
    info.add_argument("--audit", type=int, default=0, metavar="K",
                      help="also check global optimality on K seeded random samples (every cold "
                      "start and a warm re-solve from each of the 8 nearest neighbours)")
    info.add_argument("--workers", type=int, default=1,
                      help="worker processes of the audit [1]")
    info.set_defaults(func=cmd_info)


def generator_settings(args):
    """The GeneratorSettings of ``trajmoe generate``'s search flags."""
    from optimal_control.generate import GeneratorSettings

    return GeneratorSettings(
        neighbours=args.neighbours, max_sweeps=args.max_sweeps,
        cold_fraction=args.cold_fraction, fill_neighbours=args.fill_neighbours,
        per_class=args.per_class, fill=args.fill, recheck=args.recheck, smooth=args.smooth,
        jit=not args.no_codegen)


def cmd_generate(args) -> int:
    from optimal_control.generate import generate

    ds = generate(
        args.system, args.out, split=args.split, n=args.n, seed=args.seed,
        workers=args.workers, backend=args.backend, address=args.address,
        settings=generator_settings(args), progress=not args.quiet,
        preflight=not args.no_preflight,
    )
    print(format_info(ds.info()))
    return 0


def cmd_info(args) -> int:
    from optimal_control.dataset import load_dataset

    ds = load_dataset(args.dir, verify=not args.no_verify)
    info = ds.info()
    if args.audit:
        import numpy as np

        from optimal_control.solve import audit

        if args.audit < 0:
            raise TrajmoeError(f"--audit must be >= 0, got {args.audit}")
        if args.workers < 1:
            raise TrajmoeError(f"--workers must be >= 1, got {args.workers}")
        rng = np.random.default_rng(0)
        idx = np.sort(rng.permutation(len(ds))[: args.audit])
        info["audit"] = audit(ds, idx, k=8, progress=not args.json, workers=args.workers)
    if args.json:
        print(json.dumps(info, indent=1, sort_keys=True, default=_jsonable))
    else:
        print(format_info(info))
    return 0


def _jsonable(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    raise TypeError(type(v).__name__)


def format_info(i: dict) -> str:
    lines = [
        f"dataset {i['directory']}: {i['system']} {i['split']} seed {i['seed']} "
        f"(settings {i['settings_hash']}, content {i['manifest_hash']})",
        f"  samples    {i['samples']}, converged {i['converged']} "
        f"({100 * i['converged_fraction']:.2f}%)",
    ]
    if i["failures_by_status"]:
        lines.append("  failures   " + ", ".join(f"{k}: {v}" for k, v in
                                                 sorted(i["failures_by_status"].items())))
    lines.append("  classes    " + "  ".join(
        f"{k}: {c} ({100 * s:.1f}%)" for k, (c, s) in
        enumerate(zip(i["class_counts"], i["class_shares"], strict=True))))
    if i.get("relabelled"):
        lines.append(f"  labels     {i['relabelled']} differ from those stored at generation "
                     "(the system's expert_labels changed since); the current ones are used")
    lines.append(f"  tf         {i['tf_mean']:.3f} ± {i['tf_std']:.3f} s "
                 f"(min {i['tf_min']:.3f}, max {i['tf_max']:.3f}); mean cost {i['cost_mean']:.4f}")
    sw = ", ".join(f"{s.get('sweep', s['phase'])}: {s['improved']} improved"
                   for s in i["sweeps"]) or "none"
    if i.get("cold_samples") is not None and i["cold_samples"] < i["samples"]:
        lines.append(f"  cold       all starts on a seeded subset of {i['cold_samples']} "
                     f"samples; "
                     f"{i['best_from_fill']} filled warm from their nearest")
    lines.append(f"  sweeps     {sw}; best found by a sweep: {i['best_from_sweep']}")
    if i.get("recheck"):
        r = i["recheck"]
        lines.append(f"  recheck    classes {', '.join(map(str, r['classes']))}: "
                     f"{r['solves_this_session']} cold solves (by the process that ran it), "
                     f"{r['improved']} samples improved; best found by it: "
                     f"{r['best_from_recheck']}")
    if i.get("warm_solves") is not None:
        limit = (f", at most {i['per_class']} neighbours per expert class" if i.get("per_class")
                 else "")
        lines.append(f"  solves     {i['cold_solves']} cold, {i['warm_solves']} warm{limit}")
    if i.get("nan_warnings"):
        lines.append(f"  NaN        {i['nan_warnings']} CasADi 'NaN detected' warnings of failed "
                     "evaluations (counted, not printed)")
    if i.get("inf_warnings"):
        lines.append(f"  Inf        {i['inf_warnings']} CasADi 'Inf detected' warnings of failed "
                     "evaluations (counted, not printed)")
    if "audit" in i:
        a = i["audit"]
        lines.append(f"  audit      {a['optimal']}/{a['checked']} samples globally optimal "
                     f"({100 * a['fraction']:.2f}%): no cold start nor warm re-solve from the 8 "
                     f"nearest neighbours is cheaper" + (f"; cheaper found at {a['cheaper'][:10]}"
                                                         if a["cheaper"] else ""))
    wt = i.get("wall_time_s")
    lines.append(f"  wall time  {wt:.1f} s" if isinstance(wt, (int, float)) else "  wall time  ?")
    return "\n".join(lines)


__all__ = ["register", "TrajmoeError"]
