"""``trajmoe evaluate``, ``trajmoe reproduce`` and ``trajmoe view``."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from eval import args as args_
from optimal_control.errors import TrajmoeError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="validation error and rollout success of a trained model",
        description="Predict trajectories for the validation states, track each in MuJoCo with "
        "TVLQR, and report the validation error (Huber δ=1 in raw units, and MSE), the rollout "
        "success count and the oracle's (the exact OCP solutions tracked the same way). Writes "
        "JSON and Markdown next to the model unless --out is given.",
    )
    p.add_argument("--model", required=True, type=Path, help="model directory (`trajmoe train`)")
    p.add_argument("--data", required=True, type=Path, help="validation dataset directory")
    p.add_argument("--out", type=Path, help="directory for evaluation.json/.md [the model's]")
    p.add_argument("--rrd", type=Path, help="also log every failure and some successes here")
    p.add_argument("--workers", type=args_.positive_int, default=2,
                   help="simulation threads [2]")
    p.add_argument("--control-rate", type=args_.positive_float, default=50.0, help="Hz [50]")
    p.add_argument("--settle-time", type=args_.nonnegative_float, default=2.0,
                   help="s after tf [2]")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser(
        "reproduce",
        help="run one of the paper's experiments end to end",
        description="pendulum: dataset -> the nine models of Table I -> 1000 validation "
        "rollouts each -> table1.md/json, figures, .rrd. vehicle: MoE custom, k-means 5/10/20 "
        "and SNN on the vehicle -> vehicle.md/json. Stages are cached in --out: a second run "
        "(or one after a kill) reuses what is done.",
    )
    p.add_argument("experiment", choices=("pendulum", "vehicle", "rl"))
    p.add_argument("--out", type=Path, help="output directory [runs/<experiment>]")
    p.add_argument("--n", type=int, help="vehicle only: training samples (default the full "
                   "120,009; validation n // 12)")
    p.add_argument("--workers", type=args_.positive_int,
                   help="processes/threads [the config's, 2]")
    p.add_argument("--moe", type=Path, metavar="DIR",
                   help="rl only: the vehicle MoE whose success is shown beside PPO's "
                   "[runs/vehicle/models/moe-custom, from `trajmoe reproduce vehicle`, if there]")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser(
        "view",
        help="open a .rrd file in the Rerun viewer",
        description="Open FILE in the Rerun viewer (`rerun FILE`). Without a display, prints "
        "how to view it elsewhere.",
    )
    p.add_argument("file", type=Path)
    p.set_defaults(func=cmd_view)


def cmd_reproduce(args) -> int:
    from eval import reproduce

    if args.n is not None and args.n < 1:
        raise TrajmoeError(f"--n must be >= 1, got {args.n}")
    if args.workers is not None and args.workers < 1:
        raise TrajmoeError(f"--workers must be >= 1, got {args.workers}")
    out = args.out or Path("runs") / args.experiment
    if args.experiment == "rl" and args.n is not None:
        raise TrajmoeError("--n does not apply to `reproduce rl` (its budgets are per region; "
                           "see `trajmoe ppo train --help`)")
    if args.experiment != "rl" and args.moe is not None:
        raise TrajmoeError("--moe applies to `reproduce rl` only")
    if args.moe is not None and not (args.moe / "model.json").is_file():
        raise TrajmoeError(f"--moe {args.moe}: no saved model there (no model.json)")
    args_.writable_dir(out, "--out")
    if args.experiment == "pendulum":
        if args.n is not None:
            raise TrajmoeError("--n applies to the vehicle only (Table I uses the 61 x 21 grid)")
        reproduce.reproduce_pendulum(out, workers=args.workers, quiet=args.quiet)
    elif args.experiment == "vehicle":
        reproduce.reproduce_vehicle(out, n=args.n, workers=args.workers, quiet=args.quiet)
    else:
        from eval.rl import reproduce_rl

        moe = args.moe
        default = Path("runs") / "vehicle" / "models" / "moe-custom"
        if moe is None and (default / "model.json").is_file():
            moe = default
        if moe is None and not args.quiet:
            print(f"no vehicle MoE at {default} (run `trajmoe reproduce vehicle` or pass "
                  "--moe DIR): the MoE column stays empty", flush=True)
        reproduce_rl(out, quiet=args.quiet, moe_dir=moe, workers=args.workers or 2)
    return 0


def cmd_evaluate(args) -> int:
    import numpy as np

    from eval.experiment import huber, json_dump_atomic, mse
    from moe import ModelFileError, load_model
    from optimal_control.dataset import load_dataset
    from tracking import Tracker, log_rollouts

    try:
        model = load_model(args.model)
    except ModelFileError as exc:
        raise TrajmoeError(str(exc)) from None
    val = load_dataset(args.data)
    system = val.system
    out = args_.writable_dir(args.out or args.model, "--out")
    if args.rrd is not None:
        args_.writable_file(args.rrd, "--rrd")
    if model.n_features_in_ != system.nx or model.n_outputs_ != system.trajectory_dim:
        raise TrajmoeError(
            f"model {args.model} maps {model.n_features_in_} -> {model.n_outputs_} but "
            f"{system.name} needs {system.nx} -> {system.trajectory_dim}")
    tracker = Tracker(system, control_rate=args.control_rate, settle_time=args.settle_time)
    conv = val.converged
    Zhat = model.predict(val.P)
    res = tracker.rollout_batch(val.P, Zhat, workers=args.workers)
    oracle = tracker.rollout_batch(val.P[conv], val.Z[conv], workers=args.workers)
    result = {
        "model": str(args.model), "data": str(args.data), "system": system.name,
        "validation_error": huber(Zhat[conv], val.Z[conv]), "mse": mse(Zhat[conv], val.Z[conv]),
        "success": res.n_success, "n": len(val), "oracle_success": oracle.n_success,
        "reasons": res.counts(), "tracker": tracker.settings(),
    }
    if args.rrd:  # before the reports, so a failure leaves nothing half-written
        fail = np.flatnonzero(~res.success)
        ok = np.flatnonzero(res.success)[:5]
        log_rollouts(args.rrd, system, res, ids=np.sort(np.concatenate([fail, ok])),
                     tracker=tracker, workers=args.workers)
    json_dump_atomic(result, out / "evaluation.json")
    md = (f"# Evaluation of {args.model}\n\n| metric | value |\n|---|---|\n"
          f"| validation error (Huber) | {result['validation_error']:.4f} |\n"
          f"| MSE | {result['mse']:.4f} |\n"
          f"| success | {result['success']}/{result['n']} |\n"
          f"| oracle success | {result['oracle_success']}/{result['n']} |\n")
    tmp = out / "evaluation.md.tmp"
    tmp.write_text(md)
    os.replace(tmp, out / "evaluation.md")
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(md)
    return 0


def cmd_view(args) -> int:
    if not args.file.is_file():
        raise TrajmoeError(f"no such file {args.file}")
    viewer = shutil.which("rerun")
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                       or sys.platform in ("darwin", "win32"))
    if viewer and has_display:
        return subprocess.call([viewer, str(args.file)])
    print(f"no display here to open the Rerun viewer. Copy {args.file} to a machine with a "
          f"display and run `rerun {args.file.name}` (pip install rerun-sdk==0.41.*), or serve "
          f"it to a browser: `rerun --web-viewer {args.file}`.")
    return 0
