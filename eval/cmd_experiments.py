"""``trajmoe run``, ``robustness``, ``evaluate``, ``reproduce``, ``publish`` and ``view``."""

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

RRD_MAGIC = b"RRF"  # the first bytes of every Rerun recording file (then a version)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run an experiment from a config file (any system)",
        description="Datasets -> the config's models -> validation rollouts (and the oracle's) "
        "-> a table (.md/.json), figures and an .rrd, for the system the config names. Stages "
        "are cached in --out: a second run (or one after a kill) reuses what is done. The "
        "config layout is in eval/config.py; eval/configs/*.toml are examples.",
    )
    p.add_argument("config", type=Path, help="experiment config (TOML)")
    p.add_argument("--out", type=Path, help="output directory [runs/<config name>]")
    p.add_argument("--workers", type=args_.positive_int, help="processes/threads [the config's]")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "robustness",
        help="how an experiment's models fare when the physics differs from the planner's",
        description="The robustness study of an experiment config's [robustness] table: the "
        "oracle and the config's models, from its validation states, tracked by TVLQR planned "
        "with the nominal model in physics perturbed one family at a time (masses, actuator "
        "strength, latency, observation noise, pushes, ...), in the splits nominal (the "
        "experiment's own rollouts), in-range and extreme. Writes robustness.md/.json, "
        "robustness_curves.png and an .rrd of failures into OUT/robustness; the datasets, "
        "models and rollouts are cached in OUT as `trajmoe run` caches them.",
    )
    p.add_argument("config", help="experiment config (TOML path, or a shipped config's name)")
    p.add_argument("--out", type=Path, help="the experiment's output directory "
                   "[runs/<config name>]")
    p.add_argument("--workers", type=args_.positive_int, help="processes/threads [the config's]")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_robustness)

    p = sub.add_parser(
        "evaluate",
        help="validation error and rollout success of a trained model",
        description="Predict trajectories for the validation states, track each in MuJoCo with "
        "TVLQR, and report the validation error (Huber δ=1 in raw units, and MSE), the rollout "
        "success count and the oracle's (the exact OCP solutions tracked the same way). Writes "
        "evaluation.json/.md (and the rollouts, reused by a second run) next to the model "
        "unless --out is given.",
    )
    p.add_argument("--model", required=True, type=Path, help="model directory (`trajmoe train`)")
    p.add_argument("--data", required=True, type=Path, help="validation dataset directory")
    p.add_argument("--out", type=Path, help="directory for evaluation.json/.md [the model's]")
    p.add_argument("--rrd", type=Path, help="also log every failure and some successes here")
    p.add_argument("--workers", type=args_.positive_int, default=2,
                   help="simulation threads [2]")
    p.add_argument("--control-rate", type=args_.positive_float,
                   help="Hz [the system's tracking settings]")
    p.add_argument("--settle-time", type=args_.nonnegative_float,
                   help="s after tf [the system's tracking settings]")
    p.add_argument("--physics", metavar="SPEC",
                   help="simulate this variant of the dataset's system instead, e.g. "
                   "'NAME[mass_scale=1.25,damping_scale=2]' (the controller keeps planning "
                   "with the nominal model) [the system itself]")
    p.add_argument("--latency", type=args_.nonnegative_int, metavar="STEPS",
                   help="control latency in physics steps [the system's tracking settings, 0]")
    p.add_argument("--obs-noise", type=args_.float_list, metavar="STD[,STD...]",
                   help="std of the noise on the state the feedback sees, one for all states "
                   "or one per state [none]")
    p.add_argument("--noise-seed", type=args_.seed, help="seed of that noise [0]")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_evaluate)

    from eval.reproduce import experiment_names

    p = sub.add_parser(
        "reproduce",
        help="run one of the paper's experiments end to end",
        description="Runs the shipped experiment config eval/configs/<experiment>.toml, as "
        "`trajmoe run` does (the paper's Table I -> table1.md/json, figures, .rrd; the second "
        "system's result -> its table); rl is the PPO baseline of eval/configs/rl.toml. Stages "
        "are cached in --out: a second run (or one after a kill) reuses what is done.",
    )
    p.add_argument("experiment", choices=experiment_names())
    p.add_argument("--out", type=Path, help="output directory [runs/<experiment>]")
    p.add_argument("--n", type=int, help="training samples (validation n // 12) of a system "
                   "that samples a box [the config's]")
    p.add_argument("--workers", type=args_.positive_int,
                   help="processes/threads [the config's, 2]")
    p.add_argument("--moe", type=Path, metavar="DIR",
                   help="rl only: the MoE whose success is shown beside PPO's [the rl config's "
                   "moe_model, if there]")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser(
        "publish",
        help="copy a run's report and figures into the docs as a results page",
        description="Copy the report of the experiment run in RUN (`trajmoe run` or "
        "`trajmoe reproduce` wrote it, with the date, commit, command, machine and wall time "
        "that made it) to TO/NAME.md, its figures, table JSON and stages.json to TO/NAME/, "
        "the figure links rewritten. The page is the run's own words and numbers.",
    )
    p.add_argument("run", type=Path, help="the run's output directory (a --out of run/reproduce)")
    p.add_argument("--to", type=Path, default=Path("docs") / "results",
                   help="results folder [docs/results]")
    p.add_argument("--name", help="page name [the run directory's name]")
    p.set_defaults(func=cmd_publish)

    p = sub.add_parser(
        "view",
        help="open a .rrd file in the Rerun viewer",
        description="Open FILE (a Rerun .rrd recording) in the Rerun viewer (`rerun FILE`). "
        "Without a display, prints how to view it elsewhere.",
    )
    p.add_argument("file", type=Path)
    p.set_defaults(func=cmd_view)


def cmd_run(args) -> int:
    from eval.config import ExperimentConfig
    from eval.experiment import check_config, run_experiment
    from optimal_control.registry import get_system

    # the whole config is checked (keys, system, labelings) before --out is made
    cfg = ExperimentConfig.load(args.config, workers=args.workers)
    check_config(cfg, get_system(cfg.system))
    out = args_.writable_dir(args.out or Path("runs") / args.config.stem, "--out")
    run_experiment(cfg, out, quiet=args.quiet)
    return 0


def cmd_robustness(args) -> int:
    from eval.config import ExperimentConfig
    from eval.experiment import check_config
    from eval.robustness import run_robustness, study_families
    from optimal_control.registry import get_system

    cfg = ExperimentConfig.load(args.config, workers=args.workers)
    system = get_system(cfg.system)
    check_config(cfg, system)
    study_families(cfg, system)  # every family checked before --out is made
    out = args_.writable_dir(args.out or Path("runs") / Path(args.config).stem, "--out")
    run_robustness(cfg, out, quiet=args.quiet)
    return 0


def cmd_reproduce(args) -> int:
    from eval import reproduce
    from eval.rl.settings import DEFAULT_CONFIG as RL

    if args.n is not None and args.n < 1:
        raise TrajmoeError(f"--n must be >= 1, got {args.n}")
    out = args.out or Path("runs") / args.experiment
    if args.experiment == RL and args.n is not None:
        raise TrajmoeError("--n does not apply to `reproduce rl` (its budgets are per region; "
                           "see `trajmoe ppo train --help`)")
    if args.experiment != RL and args.moe is not None:
        raise TrajmoeError("--moe applies to `reproduce rl` only")
    if args.moe is not None and not (args.moe / "model.json").is_file():
        raise TrajmoeError(f"--moe {args.moe}: no saved model there (no model.json)")
    if args.experiment == RL:
        from eval.rl import reproduce_rl_config

        args_.writable_dir(out, "--out")
        reproduce_rl_config(RL, out, moe_dir=args.moe, workers=args.workers, quiet=args.quiet)
        return 0
    if args.n is not None:  # refused before --out is made
        reproduce.check_n(args.experiment)
    args_.writable_dir(out, "--out")
    reproduce.reproduce(args.experiment, out, n=args.n, workers=args.workers, quiet=args.quiet)
    return 0


def cmd_evaluate(args) -> int:
    import dataclasses

    from eval.config import make_tracker
    from eval.evaluation import Oracle, evaluate, logged_rollouts
    from eval.report import write_table
    from moe import ModelFileError, load_model
    from optimal_control.dataset import load_dataset
    from tracking import log_rollouts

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
    flags = {"control_rate": args.control_rate, "settle_time": args.settle_time,
             "latency": args.latency, "obs_noise": args.obs_noise, "noise_seed": args.noise_seed}
    settings = dataclasses.replace(system.tracking,
                                   **{k: v for k, v in flags.items() if v is not None})
    physics = None if args.physics is None else _variant_model(args.physics, system)
    try:
        tracker = make_tracker(system, settings, model=physics)
    except ValueError as exc:  # e.g. one noise value per state expected
        raise TrajmoeError(str(exc)) from None
    conv = val.converged
    key = {"validation": val.manifest_hash}
    cache = out / "rollouts"
    ev = evaluate(model, val.P, tracker, exact=val.Z, exact_mask=conv, workers=args.workers,
                  cache=cache / "model.npz", key={**key, "model": model.metadata_})
    oracle = evaluate(Oracle(val.Z[conv]), val.P[conv], tracker, workers=args.workers,
                      cache=cache / "oracle.npz", key={**key, "model": "oracle"})
    row = {
        "id": args.model.name, "model": str(args.model), "data": str(args.data),
        "system": system.name, "validation_error": ev.validation_error, "mse": ev.mse,
        "success": ev.n_success, "n": ev.n, "oracle_success": oracle.n_success,
        "reasons": ev.rollouts.counts(), "tracker": tracker.settings(),
    }
    if args.rrd:  # before the reports, so a failure leaves nothing half-written
        logged = logged_rollouts({args.model.name: ev.rollouts}, failures=len(ev.rollouts),
                                 successes=5, seed=0)
        if logged is not None:
            log_rollouts(args.rrd, system, logged[0], labels=logged[1], tracker=tracker,
                         workers=args.workers)
    _, md = write_table([row], out, "evaluation", title=f"Evaluation of {args.model}",
                        tolerance=system.success_tolerance)
    if args.json:
        print(json.dumps(row, indent=2))
    else:
        print(md.read_text())
    return 0


def cmd_publish(args) -> int:
    from eval.publish import publish

    page = publish(args.run, args.to, args.name)
    print(f"wrote {page} (figures and data in {page.with_suffix('')})")
    return 0


def _variant_model(spec: str, system):
    """The compiled MuJoCo model of ``spec``, a variant of ``system`` (TrajmoeError else)."""
    from optimal_control.registry import get_system, split_spec

    base = get_system(split_spec(spec)[0])
    if base.name != system.name:
        raise TrajmoeError(f"--physics {spec!r} is a variant of {base.name!r}, but the data is "
                           f"of {system.name!r}; write {system.name}[edits]")
    return get_system(spec).model()


def cmd_view(args) -> int:
    if not args.file.is_file():
        raise TrajmoeError(f"no such file {args.file}")
    with open(args.file, "rb") as fh:
        magic = fh.read(len(RRD_MAGIC))
    if magic != RRD_MAGIC:
        raise TrajmoeError(f"{args.file} is not a Rerun recording (.rrd files start with "
                           f"{RRD_MAGIC!r}); pass an .rrd written by trajmoe")
    viewer = shutil.which("rerun")
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                       or sys.platform in ("darwin", "win32"))
    if viewer and has_display:
        return subprocess.call([viewer, str(args.file)])
    print(f"no display here to open the Rerun viewer. Copy {args.file} to a machine with a "
          f"display and run `rerun {args.file.name}` (pip install rerun-sdk==0.41.*), or serve "
          f"it to a browser: `rerun --web-viewer {args.file}`.")
    return 0
