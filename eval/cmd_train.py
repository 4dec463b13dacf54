"""``trajmoe train``: fit an SNN or a MoE on a dataset and save it."""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

from eval import args as args_
from optimal_control.errors import TrajmoeError

CLUSTERINGS = ("custom", "auto", "kmeans", "pca-kmeans", "random")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="fit an SNN or a mixture of experts on a dataset",
        description="Fit a model on the converged samples of a dataset (`trajmoe generate`) and "
        "save it with its scalers, settings, seed and the dataset's hash. Network sizes default "
        "to those of the system's shipped experiment config (eval/configs/<system>.toml: its "
        "first row of the kind), else to the estimator's defaults; the sizes used are "
        "printed.",
    )
    p.add_argument("--data", required=True, type=Path, help="training dataset directory")
    p.add_argument("--out", required=True, type=Path, help="model directory to write")
    p.add_argument("--model", choices=("snn", "moe"), default="moe", help="[moe]")
    p.add_argument("--clustering", choices=CLUSTERINGS,
                   help="how experts are formed; custom = the system's expert labels, auto = "
                   "the groups inside which the solutions vary continuously, found from the data "
                   "(prints what it found) [custom for a system with expert classes: its own "
                   "labels or several goals; else auto]")
    p.add_argument("--k", type=int,
                   help="number of experts [the system's n_experts; auto finds its own]")
    p.add_argument("--retrain", choices=("none", "argmax", "softmax"), default="none",
                   help="retraining after individual training [none]")
    p.add_argument("--eps", type=args_.positive_float, default=1.0,
                   help="softmax temperature [1.0]")
    p.add_argument("--hidden", type=str, help="SNN hidden widths, e.g. 300 or 200,200")
    p.add_argument("--classifier-hidden", type=str, help="classifier hidden widths, e.g. 50")
    p.add_argument("--regressor-hidden", type=str,
                   help="regressor hidden widths, e.g. 20, or the authors' rules scaled:H "
                   "(one layer) and scaled2:W (two layers; see moe.regressor_widths)")
    p.add_argument("--max-epochs", type=args_.positive_int, help="epoch budget of each stage")
    p.add_argument("--seed", type=args_.seed, default=0, help="[0]")
    p.add_argument("--overwrite", action="store_true", help="replace an existing model")
    p.set_defaults(func=cmd_train)


def _widths(text: str | None, flag: str):
    if text is None:
        return None
    if flag == "--regressor-hidden" and re.fullmatch(r"scaled2?:[1-9][0-9]*", text):
        return text
    try:
        return tuple(int(t) for t in text.split(","))
    except ValueError:
        rules = ", or scaled:H / scaled2:W" if flag == "--regressor-hidden" else ""
        raise TrajmoeError(f"{flag} must be comma-separated ints{rules}, got {text!r}") from None


SIZE_FLAGS = {"snn": (("hidden", "--hidden"),),
              "moe": (("classifier_hidden", "--classifier-hidden"),
                      ("regressor_hidden", "--regressor-hidden"))}


def _check_flags_fit_the_model(args) -> None:
    other = "moe" if args.model == "snn" else "snn"
    for key, flag in SIZE_FLAGS[other]:
        if getattr(args, key) is not None:
            takes = " and ".join(f for _, f in SIZE_FLAGS[args.model])
            raise TrajmoeError(f"{flag} sets a size of --model {other}; --model {args.model} "
                               f"takes {takes}")
    if args.model == "snn" and args.k is not None:
        raise TrajmoeError("--k (number of experts) applies to --model moe only")


def default_sizes(system, kind: str) -> tuple[dict, str]:
    """(network sizes, where they come from): the first ``kind`` row of the system's shipped
    experiment config (eval/configs/<system>.toml), else the estimator's defaults."""
    from eval.config import ExperimentConfig, config_path
    from moe import SNN, MoE

    keys = [k for k, _ in SIZE_FLAGS[kind]]
    try:
        path = config_path(system.name)
    except TrajmoeError:
        path = None
    if path is not None:
        cfg = ExperimentConfig.load(path)
        row = next((m.params for m in cfg.models if m.model == kind), None)
        if row is not None:
            est = (SNN() if kind == "snn" else MoE()).get_params()
            return {k: row.get(k, est[k]) for k in keys}, str(path)
    est = (SNN() if kind == "snn" else MoE()).get_params()
    return {k: est[k] for k in keys}, "the estimator's defaults"


def _show(v) -> str:
    return v if isinstance(v, str) else "(" + ", ".join(map(str, v)) + ")"


def cmd_train(args) -> int:
    import sys

    from eval.config import ModelSpec
    from eval.experiment import fit_or_load
    from moe import MoEError
    from optimal_control.dataset import load_dataset

    _check_flags_fit_the_model(args)
    if args.out.exists() and not args.overwrite:
        raise TrajmoeError(f"{args.out} exists; pass --overwrite to replace it")
    if args.out.exists() and not (args.out / "model.json").is_file():
        raise TrajmoeError(f"--out {args.out} is not a model directory; --overwrite only "
                           "replaces a model")
    args_.writable_dir(args.out.parent, "the directory of --out")
    if args.k is not None and args.k < 1:
        raise TrajmoeError(f"--k must be >= 1, got {args.k}")
    if args.k is not None and args.clustering == "auto":
        raise TrajmoeError("--k is not used with --clustering auto, which finds the number of "
                           "experts from the data; drop --k or choose another clustering")
    widths = {key: _widths(getattr(args, key), flag) for key, flag in SIZE_FLAGS[args.model]}
    train = load_dataset(args.data)
    system = train.system
    if args.clustering is None:
        args.clustering = system.default_clustering
        if args.k is not None and args.clustering == "auto":
            raise TrajmoeError(f"system {system.name!r} has no expert classes, so --clustering "
                               "defaults to auto, which finds the number of experts itself; drop "
                               "--k or choose --clustering kmeans")
    params, source = default_sizes(system, args.model)
    given = {k: v for k, v in widths.items() if v is not None}
    params.update(given)
    if args.model == "moe":
        params.update(clustering=args.clustering, k=args.k or system.n_experts,
                      retrain=args.retrain, eps=args.eps)
    if args.max_epochs is not None:
        params["max_epochs"] = args.max_epochs
    shown = ", ".join(f"{k} {_show(params[k])}" for k, _ in SIZE_FLAGS[args.model])
    origin = "flags" if len(given) == len(widths) else \
        (f"{source}" if not given else f"flags and {source}")
    print(f"{args.model} sizes: {shown} (from {origin})", file=sys.stderr, flush=True)
    params["verbose"] = True
    spec = ModelSpec(id=args.out.name, model=args.model, params=params)
    t0 = time.perf_counter()
    try:
        model, _ = fit_or_load(spec, system, train, args.out, args.seed, overwrite=args.overwrite)
    except MoEError as exc:
        raise TrajmoeError(str(exc)) from None
    summary = {"model": str(args.out), "kind": args.model, "samples": int(train.converged.sum()),
               "seconds": round(time.perf_counter() - t0, 1),
               **{k: params[k] for k, _ in SIZE_FLAGS[args.model]}}
    if args.model == "moe":
        summary["experts"] = model.n_experts_
        summary["classifier_held_out_accuracy"] = model.classifier_accuracy_
        if model.clustering_report_ is not None:
            print(model.clustering_report_.summary(
                model.labels_, train.labels[train.converged], reference_name="label"))
    print(json.dumps(summary))
    return 0
