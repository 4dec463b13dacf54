"""One experiment, top to bottom: datasets -> models -> validation rollouts -> tables, figures,
an .rrd.

Every stage is cached under the output directory, so a second run (or a run after a kill) reuses
what is done: datasets resume shard by shard, a model directory that loads is not retrained, and
rollout results are stored per model.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import tomllib
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from optimal_control.errors import TrajmoeError
from optimal_control.registry import get_system
from optimal_control.system import System


# -- configuration -------------------------------------------------------------------------
@dataclass
class ModelSpec:
    id: str
    model: str  # "snn" | "moe"
    params: dict[str, Any]
    paper: dict[str, Any] = field(default_factory=dict)
    authors_code: dict[str, Any] = field(default_factory=dict)


@dataclass
class ExperimentConfig:
    system: str
    seed: int
    workers: int
    validation_n: int | None
    train_n: int | None
    control_rate: float
    settle_time: float
    successes_logged: int
    failures_logged: int
    models: list[ModelSpec]
    source: str = ""

    @classmethod
    def load(cls, name_or_path: str, **overrides) -> ExperimentConfig:
        """A config by name (``eval/configs/<name>.toml``) or path; ``overrides`` (not None)
        replace its fields, as the CLI's flags do."""
        path = Path(name_or_path)
        if not path.suffix:
            path = Path(str(files("eval.configs") / f"{name_or_path}.toml"))
        if not path.is_file():
            raise TrajmoeError(f"no experiment config {name_or_path!r} (looked for {path})")
        try:
            raw = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise TrajmoeError(f"config {path} is not valid TOML: {exc}") from None
        defaults = raw.get("defaults", {})
        models = []
        for m in raw.get("models", []):
            m = dict(m)
            kind = m.pop("model")
            mid = m.pop("id")
            paper = m.pop("paper", {})
            authors_code = m.pop("authors_code", {})
            params = {**defaults.get(kind, {}), **m}
            models.append(ModelSpec(mid, kind, params, paper, authors_code))
        cfg = cls(
            system=raw["system"],
            seed=int(raw.get("seed", 0)),
            workers=int(raw.get("workers", 2)),
            validation_n=raw.get("data", {}).get("validation_n"),
            train_n=raw.get("data", {}).get("train_n"),
            control_rate=float(raw.get("tracking", {}).get("control_rate", 50.0)),
            settle_time=float(raw.get("tracking", {}).get("settle_time", 2.0)),
            successes_logged=int(raw.get("rerun", {}).get("successes_logged", 5)),
            failures_logged=int(raw.get("rerun", {}).get("failures_logged", 100)),
            models=models,
            source=str(path),
        )
        return dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


# -- metrics -------------------------------------------------------------------------------
def huber(pred: np.ndarray, target: np.ndarray, delta: float = 1.0) -> float:
    """Huber loss in raw units, averaged over dimensions and samples (the authors' metric)."""
    d = np.abs(np.asarray(pred) - np.asarray(target))
    return float(np.mean(np.where(d < delta, 0.5 * d**2, delta * (d - 0.5 * delta))))


def mse(pred: np.ndarray, target: np.ndarray) -> float:
    return float(np.mean((np.asarray(pred) - np.asarray(target)) ** 2))


# -- stages ----------------------------------------------------------------------------------
LABELINGS = ("expert", "expert+cusp")


def custom_labels(spec: ModelSpec, train, mask: np.ndarray) -> np.ndarray | None:
    """The labels a ``custom`` MoE trains on: the System's expert labels, or with
    ``labels = "expert+cusp"`` each class split by whether v changes sign along the trajectory
    (a second discontinuity inside the vehicle's classes). A split part with fewer than 2 samples
    stays in its class; labels are renumbered 0..k-1 in order."""
    if spec.model != "moe" or spec.params.get("clustering", "custom") != "custom":
        return None
    labels = np.asarray(train.labels[mask], dtype=np.int64)
    kind = spec.params.get("labels", "expert")
    if kind not in LABELINGS:
        raise TrajmoeError(f"model {spec.id!r}: labels must be one of {LABELINGS}, got {kind!r}")
    if kind == "expert+cusp":
        split = labels * 2 + np.asarray(train.meta["cusp"][mask], dtype=np.int64)
        counts = np.bincount(split, minlength=2 * (labels.max() + 1))
        labels = np.where(counts[split] >= 2, split, labels * 2)
    return np.unique(labels, return_inverse=True)[1].astype(np.int64)


def build_model(spec: ModelSpec, system: System, seed: int, n_experts: int | None = None):
    from moe import SNN, MoE

    p = dict(spec.params)
    p.pop("labels", None)
    if spec.model == "snn":
        return SNN(hidden=tuple(p.pop("hidden", (300,))), random_state=seed, **p)
    if spec.model == "moe":
        clustering = p.pop("clustering", "custom")
        k = int(p.pop("k", n_experts or system.n_experts))
        for key in ("classifier_hidden", "regressor_hidden"):
            if isinstance(p.get(key), list):
                p[key] = tuple(p[key])
        return MoE(k, clustering=clustering, random_state=seed, **p)
    raise TrajmoeError(f"model {spec.id!r}: unknown kind {spec.model!r} (use 'snn' or 'moe')")


def fit_or_load(spec: ModelSpec, system: System, train, model_dir: Path, seed: int,
                progress=None, overwrite: bool = False, cached_only: bool = False):
    """The model of ``spec`` trained on ``train``: loaded from ``model_dir`` when a model trained
    on the same dataset with the same settings is there, else fitted and saved (or, with
    ``cached_only``, LookupError)."""
    from moe import SNN, ModelFileError, MoE

    cls = SNN if spec.model == "snn" else MoE
    mask = train.converged
    labels = custom_labels(spec, train, mask)
    key = _spec_key(spec, seed, labels)
    stale = model_dir.exists()
    if stale and not overwrite:
        try:
            model = cls.load(model_dir)
            if (model.metadata_.get("dataset") == train.manifest_hash
                    and model.metadata_.get("spec") == key):
                return model, 0.0
        except ModelFileError:
            pass  # stale or broken: retrain below
    if cached_only:
        raise LookupError(spec.id)
    model = build_model(spec, system, seed,
                        None if labels is None else int(labels.max()) + 1)
    t0 = time.perf_counter()
    if spec.model == "moe":
        model.fit(train.P[mask], train.Z[mask], labels=labels, progress=progress)
    else:
        model.fit(train.P[mask], train.Z[mask], progress=progress)
    seconds = time.perf_counter() - t0
    model.save(model_dir, overwrite=stale, metadata={
        "dataset": train.manifest_hash, "dataset_dir": str(train.directory), "model_id": spec.id,
        "spec": key, "system": system.name, "fit_seconds": seconds})
    return model, seconds


def _fit_in_worker(spec: ModelSpec, train_dir: str, model_dir: str,
                   seed: int) -> tuple[str, float]:
    from optimal_control.dataset import load_dataset

    train = load_dataset(train_dir)
    _, seconds = fit_or_load(spec, train.system, train, Path(model_dir), seed)
    return spec.id, seconds


def fit_all(cfg: ExperimentConfig, system: System, train, models_dir: Path, *,
            quiet: bool = False) -> None:
    """Fit the config's models that are not cached yet, ``cfg.workers`` at a time (each model
    trains on one thread with its own seed, so the result does not depend on the workers)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    todo = []
    for spec in cfg.models:
        try:
            fit_or_load(spec, system, train, models_dir / spec.id, cfg.seed, cached_only=True)
        except LookupError:
            todo.append(spec)
    if not todo:
        return
    bar = tqdm(total=len(todo), desc="training", unit="model", disable=quiet)
    if cfg.workers <= 1 or len(todo) == 1:
        for spec in todo:
            bar.set_postfix_str(spec.id)
            fit_or_load(spec, system, train, models_dir / spec.id, cfg.seed)
            bar.update()
    else:
        ctx = mp.get_context("spawn")  # torch and fork do not mix
        with ProcessPoolExecutor(cfg.workers, mp_context=ctx) as pool:
            futures = [pool.submit(_fit_in_worker, spec, str(train.directory),
                                   str(models_dir / spec.id), cfg.seed) for spec in todo]
            for fut in as_completed(futures):
                mid, seconds = fut.result()
                bar.set_postfix_str(f"{mid} {seconds:.0f} s")
                bar.update()
    bar.close()


def _spec_key(spec: ModelSpec, seed: int, labels: np.ndarray | None) -> dict:
    """What a cached model must have been trained with: kind, parameters, seed and, for a custom
    MoE, the labels (a system may redefine its classes under an unchanged dataset)."""
    params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in spec.params.items()
              if k != "verbose"}
    key = {"model": spec.model, "params": params, "seed": seed}
    if labels is not None:
        key["labels_sha256"] = hashlib.sha256(np.ascontiguousarray(labels).tobytes()).hexdigest()
    return key


def json_dump_atomic(obj, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


# -- rollouts, cached ----------------------------------------------------------------------
_RESULT_ARRAYS = ("final_state", "error", "success", "reason", "steps", "horizon", "x0", "Z",
                  "tf")


def save_rollouts(path: Path, res, key: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{k: np.asarray(getattr(res, k)) for k in _RESULT_ARRAYS},
             meta=np.asarray(json.dumps({"key": key, "system_name": res.system_name,
                                         "control_period": res.control_period,
                                         "settings": res.settings})))
    os.replace(tmp, path)


def load_rollouts(path: Path, key: dict):
    """Cached RolloutResults at ``path`` if computed with ``key``, else None."""
    from tracking import RolloutResults

    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            if meta["key"] != key:
                return None
            arrays = {k: f[k] for k in _RESULT_ARRAYS}
    except (OSError, ValueError, KeyError):
        return None  # unreadable cache: recompute
    return RolloutResults(system_name=meta["system_name"], control_period=meta["control_period"],
                          settings=meta["settings"], **arrays)


def cached_rollouts(path: Path, key: dict, run):
    res = load_rollouts(path, key)
    if res is None:
        res = run()
        save_rollouts(path, res, key)
    return res


# -- the experiment ------------------------------------------------------------------------
@dataclass
class ExperimentResult:
    rows: list[dict]
    out: Path
    files: dict[str, str]
    seconds: float
    errors: dict[str, np.ndarray] = field(default_factory=dict)  # final-state error per model
    gate_confidence: dict[str, float] = field(default_factory=dict)  # MoE: mean top probability


def _stage(msg: str, quiet: bool) -> None:
    if not quiet:
        import sys

        print(f"[trajmoe] {msg}", file=sys.stderr, flush=True)


def run_experiment(cfg: ExperimentConfig, out: Path, *, quiet: bool = False,
                   make_figures=None, notes=None) -> ExperimentResult:
    """Datasets -> the config's models -> validation rollouts -> ``<system>`` table, figures and
    an .rrd of every failure plus a sample of successes. Stages already done are reused."""
    from tqdm import tqdm

    from optimal_control.generate import generate
    from tracking import Tracker, log_rollouts

    t_start = time.perf_counter()
    system = get_system(cfg.system)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _stage(f"{system.name}: datasets in {out / 'data'}", quiet)
    train = generate(cfg.system, str(out / "data" / "train"), split="train", n=cfg.train_n,
                     seed=cfg.seed, workers=cfg.workers, progress=not quiet)
    val = generate(cfg.system, str(out / "data" / "validation"), split="validation",
                   n=cfg.validation_n, seed=cfg.seed, workers=cfg.workers, progress=not quiet)
    n_val = len(val)
    conv = val.converged
    tracker = Tracker(system, control_rate=cfg.control_rate, settle_time=cfg.settle_time)
    track_key = {"tracker": tracker.settings(), "validation": val.manifest_hash,
                 "success_tolerance": system.success_tolerance}

    def rollouts(name: str, X0, Z, key):
        bar = tqdm(total=len(X0), desc=f"rollouts {name}", unit="rollout", disable=quiet,
                   leave=False)
        done = [0]

        def tick(k):
            bar.update(k - done[0])
            done[0] = k

        try:
            return cached_rollouts(out / "rollouts" / f"{name}.npz", {**track_key, **key},
                                   lambda: tracker.rollout_batch(X0, Z, workers=cfg.workers,
                                                                 progress=tick))
        finally:
            bar.close()

    _stage(f"oracle: tracking the {int(conv.sum())} exact solutions", quiet)
    oracle = rollouts("oracle", val.P[conv], val.Z[conv], {"model": "oracle"})
    oracle_success = oracle.n_success
    fit_all(cfg, system, train, out / "models", quiet=quiet)
    rows, predictions, results, models = [], {}, {}, {}
    for spec in cfg.models:
        _stage(f"model {spec.id}", quiet)
        model, _ = fit_or_load(spec, system, train, out / "models" / spec.id, cfg.seed)
        Zhat = model.predict(val.P)
        res = rollouts(spec.id, val.P, Zhat, {"model": model.metadata_})
        predictions[spec.id], results[spec.id], models[spec.id] = Zhat, res, model
        rows.append({
            "id": spec.id,
            "validation_error": huber(Zhat[conv], val.Z[conv]),
            "mse": mse(Zhat[conv], val.Z[conv]),
            "success": res.n_success,
            "n": n_val,
            "oracle_success": oracle_success,
            "paper_validation_error": spec.paper.get("validation_error"),
            "paper_success": spec.paper.get("success"),
            "paper_n": spec.paper.get("n"),
            "reasons": res.counts(),
            "fit_seconds": model.metadata_.get("fit_seconds"),
            "classifier_accuracy": getattr(model, "classifier_accuracy_", None),
        })

    files: dict[str, str] = {}
    _stage("figures and Rerun log", quiet)
    if make_figures is not None:
        files.update(make_figures(system=system, train=train, val=val, models=models,
                                  results=results, out=out))
    from eval import figures

    files["success"] = str(figures.success_bars(rows, out / "success.png",
                                                title=f"{system.name}: rollout success"))
    files["final_errors"] = str(figures.final_state_errors(
        {"oracle": oracle.error, **{k: r.error for k, r in results.items()}},
        system.success_tolerance, out / "final_state_error.png"))
    # every failure and a sample of successes per model, one subtree per rollout
    sel_parts, labels = [], []
    rng = np.random.default_rng(cfg.seed)
    for mid, res in results.items():
        fail = np.flatnonzero(~res.success)
        if len(fail) > cfg.failures_logged:
            fail = rng.choice(fail, size=cfg.failures_logged, replace=False)
        ok = np.flatnonzero(res.success)
        ok = rng.choice(ok, size=min(cfg.successes_logged, len(ok)), replace=False) \
            if len(ok) else ok
        idx = np.sort(np.concatenate([fail, ok]))
        sel_parts.append(res.select(idx))
        labels += [f"{mid}/{i:04d}_{res.reason[i]}" for i in idx]
    if sel_parts:
        from tracking import RolloutResults

        combined = RolloutResults.concatenate(sel_parts)
        files["rrd"] = log_rollouts(out / f"{system.name}_rollouts.rrd", system, combined,
                                    labels=labels, tracker=tracker, workers=cfg.workers)
    seconds = time.perf_counter() - t_start
    confidence = {mid: float(m.predict_proba(val.P).max(axis=1).mean())
                  for mid, m in models.items() if hasattr(m, "predict_proba")}
    return ExperimentResult(rows=rows, out=out, files=files, seconds=seconds,
                            errors={k: r.error for k, r in results.items()},
                            gate_confidence=confidence)
