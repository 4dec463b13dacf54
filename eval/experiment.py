"""One experiment, top to bottom: datasets -> models -> validation rollouts -> a table,
figures and an .rrd, for any system and any config (``trajmoe run CONFIG.toml``).

Every stage is cached under the output directory, so a second run (or a run after a kill) reuses
what is done: datasets resume shard by shard, a model directory that loads is not retrained, and
rollout results are stored per model.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eval.config import ORACLE, ExperimentConfig, ModelSpec
from eval.evaluation import Evaluation, Oracle, Planned, evaluate, huber, logged_rollouts, mse
from optimal_control.errors import TrajmoeError
from optimal_control.registry import get_system
from optimal_control.system import System

__all__ = ["ExperimentConfig", "ModelSpec", "huber", "mse", "run_experiment", "fit_or_load"]


# -- stages ----------------------------------------------------------------------------------
def check_config(cfg: ExperimentConfig, system: System) -> None:
    """What the config asks of the system exists (before any work): every custom MoE's
    ``labels`` is a labeling of the system, every [rl] region a region of its RL task."""
    if cfg.rl is not None:
        from eval.rl.training import require_rl
        from tracking.gym_env import region_bounds

        require_rl()
        for region in cfg.rl.regions:
            region_bounds(system, region)
    for spec in cfg.models:
        if spec.labeling is not None and spec.labeling not in system.labeling_names:
            raise TrajmoeError(
                f"{cfg.source}: model {spec.id!r}: system {system.name!r} has no labeling "
                f"{spec.labeling!r} (known: {', '.join(system.labeling_names)})")


def custom_labels(spec: ModelSpec, system: System, train, mask: np.ndarray) -> np.ndarray | None:
    """The labels a ``custom`` MoE trains on: ``system.labels`` of the converged training
    solutions under the row's labeling (``labels``, default the expert labels; already
    renumbered 0..k-1 in order); None for the other rows."""
    if spec.labeling is None:
        return None
    return system.labels(train.Z[mask], spec.labeling)


def build_model(spec: ModelSpec, system: System, seed: int, n_experts: int | None = None):
    """The unfitted estimator of ``spec`` (parameters the row does not set: the estimator's
    defaults; a MoE's ``k``: the number of classes of its labels, else the system's)."""
    from moe import SNN, MoE

    p = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.params.items()}
    p.pop("labels", None)
    if spec.model == "snn":
        return SNN(random_state=seed, **p)
    k = int(p.pop("k", n_experts or system.n_experts))
    return MoE(k, random_state=seed, **p)


def fit_or_load(spec: ModelSpec, system: System, train, model_dir: Path, seed: int,
                progress=None, overwrite: bool = False, cached_only: bool = False):
    """The model of ``spec`` trained on ``train``: loaded from ``model_dir`` when a model trained
    on the same dataset with the same settings is there, else fitted and saved (or, with
    ``cached_only``, LookupError)."""
    from moe import SNN, ModelFileError, MoE

    cls = SNN if spec.model == "snn" else MoE
    mask = train.converged
    labels = custom_labels(spec, system, train, mask)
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
            quiet: bool = False) -> int:
    """Fit the config's models that are not cached yet, ``cfg.workers`` at a time (each model
    trains on one thread with its own seed, so the result does not depend on the workers);
    returns how many were fitted."""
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
        return 0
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
    return len(todo)


def _spec_key(spec: ModelSpec, seed: int, labels: np.ndarray | None) -> dict:
    """What a cached model must have been trained with: kind, parameters, seed and, for a custom
    MoE, the labels (a system may redefine its classes under an unchanged dataset)."""
    params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in spec.params.items()
              if k != "verbose"}
    key = {"model": spec.model, "params": params, "seed": seed}
    if labels is not None:
        key["labels_sha256"] = hashlib.sha256(np.ascontiguousarray(labels).tobytes()).hexdigest()
    return key


# -- the experiment ------------------------------------------------------------------------
@dataclass
class ExperimentResult:
    rows: list[dict]
    out: Path
    files: dict[str, str]
    seconds: float
    errors: dict[str, np.ndarray] = field(default_factory=dict)  # final-state error per model
    gate_confidence: dict[str, float] = field(default_factory=dict)  # MoE: mean top probability
    # custom MoE on the expert labels: whether the gate picked the state's own class, and the
    # mean absolute error of the prediction against the exact solution, per validation state
    own_class: dict[str, np.ndarray] = field(default_factory=dict)
    abs_error: dict[str, np.ndarray] = field(default_factory=dict)


def _stage(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"[trajmoe] {msg}", file=sys.stderr, flush=True)


def _cpu_seconds() -> float:
    """CPU time of this process (all its threads) and of its ended worker processes."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class StageClock:
    """Wall and CPU seconds of each stage of a run, in order (``rows``). A stage reused from an
    earlier run shows only the time it took to load it."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.rows: list[dict] = []

    @contextmanager
    def __call__(self, stage: str, message: str | None = None):
        """Time the block as ``stage``; yields its row, to which the block may add fields."""
        _stage(message or stage, self.quiet)
        row = {"stage": stage}
        self.rows.append(row)
        wall, cpu = time.perf_counter(), _cpu_seconds()
        try:
            yield row
        finally:
            row.update(wall_s=round(time.perf_counter() - wall, 1),
                       cpu_s=round(_cpu_seconds() - cpu, 1))


def ppo_row(cfg: ExperimentConfig, system: System, region: str, val, tracker, out: Path,
            quiet: bool) -> tuple[Evaluation, dict, object, dict]:
    """PPO trained (or resumed) on ``region`` and run from the validation states (region
    ``full``) or the region's seeded states, through ``evaluate``: ``(evaluation, table row,
    the policy, the key of its rollouts)``."""
    from eval.rl import Policy, train
    from tracking.gym_env import TaskSpec, region_states

    run = out / "rl" / region
    tr = train(region, out=run, system=cfg.system, steps=cfg.rl.steps, seed=cfg.seed,
               n_envs=cfg.rl.n_envs, progress=not quiet)
    policy = Policy(run)
    states = val.P if region == "full" else region_states(system, region, len(val), cfg.seed)
    identity = {k: policy.config.get(k) for k in ("system", "system_parts", "rl_task", "region",
                                                  "seed", "hyperparams")}
    key = {"ppo": identity, "timesteps": policy.timesteps,
           "states": "validation" if region == "full" else region}
    ev = evaluate(policy, states, tracker, task=TaskSpec.make(system), workers=cfg.workers,
                  cache=out / "rollouts" / f"ppo-{region}.npz", key=key)
    return ev, {
        "id": f"ppo-{region}", "validation_error": None, "mse": None,
        "success": ev.n_success, "n": ev.n, "paper_validation_error": None,
        "paper_success": None, "paper_n": None, "reasons": ev.rollouts.counts(),
        "fit_seconds": float(tr.config.get("wall_time", tr.wall_time)),
        "timesteps": tr.timesteps, "classifier_accuracy": None,
    }, policy, key


def experiment_datasets(cfg: ExperimentConfig, system: System, out: Path, clock: StageClock,
                        quiet: bool):
    """``(train, validation, reused)``: the experiment's datasets in ``out/data``, generated
    or resumed (each stage timed by ``clock``); ``reused`` names those an earlier run made."""
    from optimal_control.generate import generate

    reused = [what for what, d in (("training set", "train"), ("validation set", "validation"))
              if (out / "data" / d / "manifest.json").is_file()]
    # each dataset's row also gets what making it took (perhaps in an earlier run)
    with clock("training set", f"{system.name}: datasets in {out / 'data'}") as row:
        train = generate(cfg.system, str(out / "data" / "train"), split="train",
                         n=cfg.data.train_n, seed=cfg.seed, workers=cfg.workers,
                         settings=cfg.data.generator("train"), progress=not quiet)
        row["generated_wall_s"] = train.manifest.get("wall_time_s")
    with clock("validation set") as row:
        val = generate(cfg.system, str(out / "data" / "validation"), split="validation",
                       n=cfg.data.validation_n, seed=cfg.seed, workers=cfg.workers,
                       settings=cfg.data.generator("validation"), progress=not quiet)
        row["generated_wall_s"] = val.manifest.get("wall_time_s")
    return train, val, reused


def experiment_rollouts(cfg: ExperimentConfig, out: Path, val, tracker, name: str, source,
                        states: np.ndarray, key: dict, *, quiet: bool = False) -> Evaluation:
    """The rollouts of ``source`` (``name``: the oracle or a model row) from ``states`` in the
    experiment's tracker, cached in ``out/rollouts/<name>.npz``: what the experiment's table
    counts (a robustness study's nominal split reads the same cache)."""
    from tqdm import tqdm

    bar = tqdm(total=len(states), desc=f"rollouts {name}", unit="rollout", disable=quiet,
               leave=False)
    planning = None
    if isinstance(source, Planned):
        planning = tqdm(total=len(states), desc=f"planning {name}", unit="state",
                        disable=quiet, leave=False)

    def tick(k, bar=bar):
        bar.update(k - bar.n)

    try:
        return evaluate(source, states, tracker, exact=val.Z, exact_mask=val.converged,
                        cache=out / "rollouts" / f"{name}.npz",
                        key={"validation": val.manifest_hash, **key},
                        workers=cfg.workers, progress=tick,
                        planning_progress=None if planning is None
                        else lambda k: tick(k, planning))
    finally:
        bar.close()
        if planning is not None:
            planning.close()


def planned_source(spec, system: System, models: dict, exact: np.ndarray, train) -> Planned:
    """The ``[[planners]]`` row ``spec`` over its fitted model in ``models`` (with a
    multiplier memory of the ``train`` dataset when the row asks), or over the ``exact``
    solutions for an ``"oracle"`` row."""
    from optimal_control.planner import MultiplierMemory, Planner

    if spec.model == ORACLE:
        return Planned(Planner(system, None, solver=spec.solver), spec.replan_every,
                       plans=exact)
    memory = MultiplierMemory.from_dataset(train) if spec.memory else None
    return Planned(Planner(system, models[spec.model], candidates=spec.candidates,
                           min_probability=spec.min_probability, solver=spec.solver,
                           replan_iterations=spec.replan_iterations, memory=memory),
                   spec.replan_every)


def planner_key(spec, models: dict) -> dict:
    """What a ``[[planners]]`` row's rollouts depend on beside the planner's settings."""
    return {"model": ORACLE if spec.model == ORACLE else models[spec.model].metadata_}


#: missed oracle rollouts diagnosed in a report (re-run recorded)
DIAGNOSED_MISSES = 20


def oracle_misses(system: System, tracker, P, Z, res, workers: int) -> list[str]:
    """Markdown lines on why the oracle missed where it did (none when it did not): the first
    ``DIAGNOSED_MISSES`` missed rollouts re-run recorded and diagnosed
    (``tracking.physics_check.diagnose``)."""
    from tracking.physics_check import diagnose, diagnosis_lines

    missed = np.flatnonzero(~res.success)
    if not len(missed):
        return []
    pick = missed[:DIAGNOSED_MISSES]
    rec = tracker.rollout_batch(P[pick], Z[pick], workers=workers, record=True)
    lines = diagnosis_lines(system, diagnose(system, P[pick], Z[pick], rec))
    return ["## Why the oracle missed", "",
            f"The oracle missed {len(missed)} of {len(res)} rollouts; the first {len(pick)}, "
            "re-run and diagnosed (`tracking.physics_check.diagnose`):", "",
            *[f"- {line.strip()}" for line in lines]]


def planner_row(spec, ev: Evaluation, oracle_success: int) -> dict:
    """The table row of a ``[[planners]]`` row's evaluation, with what its planning cost."""
    res = ev.rollouts
    return {
        "id": spec.id, "validation_error": ev.validation_error, "mse": ev.mse,
        "success": ev.n_success, "n": ev.n, "oracle_success": oracle_success,
        "paper_validation_error": None, "paper_success": None, "paper_n": None,
        "reasons": res.counts(), "fit_seconds": None, "classifier_accuracy": None,
        "planner": {"model": spec.model, "candidates": spec.candidates,
                    "min_probability": spec.min_probability,
                    "replan_every": spec.replan_every, "solver": spec.solver,
                    "memory": spec.memory,
                    "re_solves_per_rollout": float(np.mean(res.replans)),
                    "plan_seconds_per_rollout": float(np.mean(res.plan_seconds)),
                    "plan_ms_per_control_step": float(
                        1e3 * res.plan_seconds.sum() / max(int(res.steps.sum()), 1))},
    }


def _add_strict(row: dict, res, strict: float | None) -> None:
    """The row's success at the report's stricter tolerance, when it has one."""
    if strict is not None:
        row.update(strict_tolerance=strict, success_strict=int(np.sum(res.error < strict)))


def run_experiment(cfg: ExperimentConfig, out: Path, *, quiet: bool = False,
                   command: str | None = None) -> ExperimentResult:
    """Datasets -> the config's models -> validation rollouts (and the oracle's) -> the table
    (``<report name>.md/.json``), figures and an .rrd of every failure plus a sample of
    successes. Stages already done are reused. The report opens with the date, the commit, the
    ``command`` (default: this process's command line), the machine and the wall time."""

    from eval import provenance
    from eval.report import (
        experiment_notes,
        figure_lines,
        format_table,
        planner_lines,
        stage_table,
        write_stages,
        write_table,
    )
    from tracking import log_rollouts

    t_start, started = time.perf_counter(), provenance.utc_now()
    system = get_system(cfg.system)
    check_config(cfg, system)
    tracker = cfg.tracker(system)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    clock = StageClock(quiet)
    train, val, reused = experiment_datasets(cfg, system, out, clock, quiet)
    conv = val.converged

    def rollouts(name: str, source, states, key: dict) -> Evaluation:
        return experiment_rollouts(cfg, out, val, tracker, name, source, states, key,
                                   quiet=quiet)

    with clock("rollouts oracle",
               f"oracle: tracking the {int(conv.sum())} exact solutions"):
        oracle = rollouts("oracle", Oracle(val.Z[conv]), val.P[conv], {"model": "oracle"})
    with clock(f"training ({len(cfg.models)} models, {cfg.workers} at a time)"):
        trained = fit_all(cfg, system, train, out / "models", quiet=quiet)
    if trained < len(cfg.models):
        reused.append(f"{len(cfg.models) - trained} of {len(cfg.models)} models")
    rows, results, models, own_class, abs_error = [], {}, {}, {}, {}
    strict = cfg.report.strict_tolerance
    for spec in cfg.models:
        model, _ = fit_or_load(spec, system, train, out / "models" / spec.id, cfg.seed)
        with clock(f"rollouts {spec.id}", f"model {spec.id}"):
            ev = rollouts(spec.id, model, val.P, {"model": model.metadata_})
        results[spec.id], models[spec.id] = ev.rollouts, model
        rows.append({
            "id": spec.id,
            "validation_error": ev.validation_error,
            "mse": ev.mse,
            "success": ev.n_success,
            "n": ev.n,
            "oracle_success": oracle.n_success,
            "paper_validation_error": spec.paper.get("validation_error"),
            "paper_success": spec.paper.get("success"),
            "paper_n": spec.paper.get("n"),
            "authors_code_success_rate": spec.authors_code.get("success_rate"),
            "reasons": ev.rollouts.counts(),
            "fit_seconds": model.metadata_.get("fit_seconds"),
            "classifier_accuracy": getattr(model, "classifier_accuracy_", None),
        })
        _add_strict(rows[-1], ev.rollouts, strict)
        if spec.labeling == "expert" and model.n_experts_ == system.n_experts:
            own_class[spec.id] = model.predict_expert(val.P) == system.classes(val.Z)
            abs_error[spec.id] = np.abs(ev.predictions - val.Z).mean(axis=1)

    trackers = {}  # the sources tracked by another tracker than the experiment's (replanning)
    for spec in cfg.planners:
        source = planned_source(spec, system, models, val.Z, train)
        what = ("the exact solutions" if spec.model == ORACLE
                else f"polishing {spec.model}'s guesses")
        with clock(f"rollouts {spec.id}", f"planner {spec.id} ({what}" + (
                f", re-solving every {spec.replan_every:g} s)" if spec.replan_every else ")")):
            ev = rollouts(spec.id, source, val.P, planner_key(spec, models))
        results[spec.id] = ev.rollouts
        trackers[spec.id] = source.tracker(tracker)
        rows.append(planner_row(spec, ev, oracle.n_success))
        _add_strict(rows[-1], ev.rollouts, strict)

    if cfg.rl is not None:
        for region in cfg.rl.regions:
            with clock(f"ppo {region} (training and rollouts)"):
                ev, row, _, _ = ppo_row(cfg, system, region, val, tracker, out, quiet)
            results[row["id"]] = ev.rollouts
            rows.append({**row, "oracle_success": oracle.n_success if region == "full"
                         else None})

    from eval import figures

    with clock("figures and Rerun log"):
        files = figures.system_figures(cfg, system, train, models, out, val=val)
        files["success"] = str(figures.success_bars(rows, out / "success.png",
                                                    title=f"{system.name}: rollout success"))
        files["final_errors"] = str(figures.final_state_errors(
            {"oracle": oracle.rollouts.error, **{k: r.error for k, r in results.items()}},
            system.success_tolerance, out / "final_state_error.png"))
        tracked = {k: r for k, r in results.items() if r.Z.shape[1]}  # a policy: no reference
        logged = logged_rollouts(tracked, failures=cfg.rerun.failures_logged,
                                 successes=cfg.rerun.successes_logged, seed=cfg.seed,
                                 trackers={k: trackers.get(k, tracker) for k in tracked}
                                 if trackers else None, workers=cfg.workers)
        if logged is not None:
            files["rrd"] = log_rollouts(out / f"{system.name}_rollouts.rrd", system, logged[0],
                                        labels=logged[1], tracker=tracker, workers=cfg.workers)
    confidence = {mid: float(m.predict_proba(val.P).max(axis=1).mean())
                  for mid, m in models.items() if hasattr(m, "predict_proba")}
    result = ExperimentResult(rows=rows, out=out, files=files, seconds=0.0,
                              errors={k: r.error for k, r in results.items()},
                              gate_confidence=confidence, own_class=own_class,
                              abs_error=abs_error)
    notes = experiment_notes(cfg, system, train, models, result)
    if cfg.planners:
        notes += ["", *planner_lines(rows)]
    if not oracle.rollouts.success.all():
        with clock("diagnosis of the oracle's misses"):
            notes += ["", *oracle_misses(system, tracker, val.P[conv], val.Z[conv],
                                         oracle.rollouts, cfg.workers)]
    notes += ["", *figure_lines(files, out)]
    result.seconds = time.perf_counter() - t_start
    notes += ["", *stage_table(clock.rows, result.seconds, fits=rows)]
    record = provenance.run_record(started=started, wall_s=result.seconds, command=command,
                                   reused=reused)
    name = cfg.report.name or system.name
    js, md = write_table(rows, out, name, notes=notes, tolerance=system.success_tolerance,
                         title=cfg.report.title or f"{system.name}: rollout success",
                         header=provenance.header_lines(record))
    record["report"] = md.name  # what `trajmoe publish` copies
    result.files.update(table_json=str(js), table_md=str(md),
                        stages=str(write_stages(clock.rows, result.seconds, out, run=record)))
    if not quiet:
        print(format_table(rows))
        print(f"\nwrote {md}, {js} and figures/.rrd in {out} ({result.seconds:.0f} s)")
    return result
