"""A robustness study (``trajmoe robustness CONFIG.toml``): the experiment's models and oracle,
from its validation states, tracked in physics that differs from the planner's model.

Per family of the config's ``[robustness]`` table (``tracking.perturbations``), alone: the
nominal split (the experiment's own rollouts, read from its cache, so its counts are the
table's), then ``in_range`` and ``extreme``, each ``grid + draws`` values among which the
states are dealt. Every source tracks the same states under the same value. Outputs in
``<out>/robustness``: ``robustness.md/.json`` (success per model and split, per family, the
failures by reason, success per value), ``robustness_curves.png`` and an ``.rrd`` of a seeded
selection of failures, the perturbation in each entity path.
"""

from __future__ import annotations

import dataclasses
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eval.config import ExperimentConfig
from eval.evaluation import Oracle
from eval.experiment import (
    StageClock,
    check_config,
    experiment_datasets,
    experiment_rollouts,
    fit_all,
    fit_or_load,
    planned_source,
    planner_key,
    ppo_row,
)
from optimal_control.errors import TrajmoeError
from optimal_control.registry import get_system
from optimal_control.system import model_fingerprint
from tracking.perturbations import (
    SPLITS,
    Family,
    check_ranges,
    family,
    perturb,
    split_values,
    variant_of,
)

__all__ = ["Study", "run_robustness", "study_families", "study_plan"]


@dataclass(frozen=True)
class Study:
    """One family of a study with its checked ranges."""

    family: Family
    in_range: tuple[float, float]
    extreme: tuple[float, float]


def study_families(cfg: ExperimentConfig, system) -> list[Study]:
    """The families of ``cfg``'s ``[robustness]`` table with their ranges; TrajmoeError when
    the config has none, or a model edit would not change the system's compiled model."""
    if cfg.robustness is None:
        raise TrajmoeError(f"{cfg.source}: no [robustness] table (its keys: docs/configs.md)")
    nominal = model_fingerprint(system.model())
    out = []
    for name in cfg.robustness.families:
        given = cfg.robustness.ranges.get(name, {})
        try:
            fam = family(name, system)
            study = Study(fam, *check_ranges(fam, given.get("in_range", fam.in_range),
                                             given.get("extreme", fam.extreme)))
        except TrajmoeError as exc:
            raise TrajmoeError(f"{cfg.source}: [robustness] {exc}") from None
        far = study.extreme[1] if study.extreme[1] != fam.nominal else study.extreme[0]
        try:
            physics = variant_of(system, {name: far}) if fam.kind == "edit" else None
        except TrajmoeError as exc:
            raise TrajmoeError(f"{cfg.source}: [robustness] family {name!r}: {exc}") from None
        if physics is not None and model_fingerprint(physics.model()) == nominal:
            raise TrajmoeError(f"{cfg.source}: [robustness] family {name!r} changes nothing "
                               f"in {system.name}'s model ({fam.description}: none there)")
        out.append(study)
    return out


def run_robustness(cfg: ExperimentConfig, out: Path, *, quiet: bool = False,
                   command: str | None = None) -> dict:
    """The study of ``cfg`` in ``out/robustness`` (the experiment's datasets, models and
    nominal rollouts in ``out``, made or reused as ``trajmoe run`` does); returns the report
    (the JSON written)."""
    from tqdm import tqdm

    from eval import figures, provenance
    from eval.report import write_stages

    t_start, started = time.perf_counter(), provenance.utc_now()
    system = get_system(cfg.system)
    check_config(cfg, system)
    studies = study_families(cfg, system)
    rs = cfg.robustness
    planners = [p for p in cfg.planners if p.id in rs.models]
    specs = [s for s in cfg.models if not rs.models or s.id in rs.models
             or s.id in {p.model for p in planners}]
    tracker = cfg.tracker(system)
    out = Path(out)
    folder = out / "robustness"
    folder.mkdir(parents=True, exist_ok=True)
    clock = StageClock(quiet)
    train, val, reused = experiment_datasets(cfg, system, out, clock, quiet)
    with clock(f"training ({len(specs)} models, {cfg.workers} at a time)"):
        fitted = fit_all(dataclasses.replace(cfg, models=tuple(specs)), system, train,
                         out / "models", quiet=quiet)
    if fitted < len(specs):
        reused.append(f"{len(specs) - fitted} of {len(specs)} models")
    conv = val.converged
    with clock("nominal (the experiment's rollouts)"):
        nominal = {"oracle": experiment_rollouts(cfg, out, val, tracker, "oracle",
                                                 Oracle(val.Z[conv]), val.P[conv],
                                                 {"model": "oracle"}, quiet=quiet).rollouts}
        # each source's trajectories of every validation state, its key, and how it runs:
        # None (tracked), its Planned source (replanning) or (policy, task); the models the
        # planners polish
        predicted, models = {}, {}
        for spec in specs:
            model, _ = fit_or_load(spec, system, train, out / "models" / spec.id, cfg.seed)
            models[spec.id] = model
            if not rs.models or spec.id in rs.models:  # else only a planner's model
                ev = experiment_rollouts(cfg, out, val, tracker, spec.id, model, val.P,
                                         {"model": model.metadata_}, quiet=quiet)
                nominal[spec.id] = ev.rollouts
                predicted[spec.id] = (ev.predictions, model.metadata_, None)
        for spec in planners:
            source = planned_source(spec, system, models, val.Z, train)
            ev = experiment_rollouts(cfg, out, val, tracker, spec.id, source, val.P,
                                     planner_key(spec, models), quiet=quiet)
            nominal[spec.id] = ev.rollouts
            predicted[spec.id] = (ev.predictions, {**planner_key(spec, models),
                                                   **source.key()},
                                  None if spec.replan_every is None else source)
        if "ppo-full" in rs.models:
            from tracking.gym_env import TaskSpec

            ev, _, policy, key = ppo_row(cfg, system, "full", val, tracker, out, quiet)
            nominal["ppo-full"] = ev.rollouts
            predicted["ppo-full"] = (None, key, (policy, TaskSpec.make(system)))
    studied = np.arange(len(val))
    if rs.states is not None and rs.states < len(val):
        studied = np.sort(np.random.default_rng([cfg.seed, 25]).choice(
            len(val), size=rs.states, replace=False))
    conv_rows = np.flatnonzero(conv)
    nominal["oracle"] = nominal["oracle"].select(
        np.searchsorted(conv_rows, np.intersect1d(studied, conv_rows)))
    for mid in predicted:
        nominal[mid] = nominal[mid].select(studied)
    # per source: its trajectories of every validation state, the states it tracks, its key
    sources = {"oracle": (np.where(conv[:, None], val.Z, np.nan),
                          np.intersect1d(studied, conv_rows), "oracle", None)}
    for mid, (Z, key, how) in predicted.items():
        sources[mid] = (Z, studied, key, how)

    # what an obs_noise fraction multiplies: each state's spread along the exact solutions
    # (their knots; the initial states alone may hold no velocities)
    scale = np.std(system.unpack(val.Z[conv])[0].reshape(-1, system.nx), axis=0)
    plan = study_plan(studies, studied, grid=rs.grid, draws=rs.draws, seed=cfg.seed)
    total = sum(len(np.intersect1d(states, rows)) for *_, states in plan
                for _, rows, _, _ in sources.values())
    per_value = []
    recorded = {name: [] for name in sources}  # failures: (tracker, x0, Z, row, label)
    with clock(f"perturbed rollouts ({len(studies)} families x 2 splits)"):
        bar = tqdm(total=total, desc="perturbed rollouts", unit="rollout", disable=quiet)
        for st, split, k, value, states in plan:
            physics, tr = perturb(system, tracker, {st.family.name: value}, state_scale=scale)
            bar.set_postfix_str(f"{st.family.name}={value:.3g}")
            results = _perturbed_rollouts(
                tr, sources, states, val, cfg.workers, folder / "rollouts",
                f"{st.family.name}-{split}-{k}.npz",
                {"validation": val.manifest_hash, "perturbation": {st.family.name: value}},
                bar)
            for name, (idx, res, used) in results.items():
                per_value.append({
                    "source": name, "family": st.family.name, "split": split,
                    "value": value, "physics": physics.name, "tracker_effects": tr.effects(),
                    "n": len(res), "success": res.n_success, "reasons": res.counts()})
                # a policy's episodes follow no reference: nothing to replay in the .rrd
                for i in np.flatnonzero(~res.success) if res.Z.shape[1] else []:
                    recorded[name].append((used, res.x0[i], res.Z[i], int(idx[i]),
                                           f"{name}/{st.family.name}={value:.4g}/"
                                           f"{int(idx[i]):04d}_{res.reason[i]}"))
        bar.close()

    report = _summarise(cfg, system, studies, nominal, per_value, list(sources))
    report.update(states=len(studied), validation_n=len(val), studied=studied.tolist())
    with clock("figure and Rerun log"):
        files = {"curves": str(figures.robustness_curves(
            report, studies, folder / "robustness_curves.png", system.name))}
        rrd = _log_failures(folder / f"{system.name}_robustness_failures.rrd", system,
                            recorded, rs.failures_logged, cfg.seed, cfg.workers)
        if rrd is not None:
            files["rrd"] = rrd
    seconds = time.perf_counter() - t_start
    record = provenance.run_record(started=started, wall_s=seconds, command=command,
                                   reused=reused)
    record["report"] = "robustness.md"
    report.update(run=record, files={k: Path(v).name for k, v in files.items()})
    lines = _markdown(report, studies, system, clock.rows, seconds)
    _write(folder, report, lines)
    write_stages(clock.rows, seconds, folder, run=record)
    if not quiet:
        print("\n".join(lines[:lines.index("## Per family") - 1]))
        print(f"\nwrote {folder / 'robustness.md'}, robustness.json, figures and .rrd "
              f"({seconds:.0f} s)")
    return report


def study_plan(studies: list[Study], states: np.ndarray, *, grid: int, draws: int,
               seed: int) -> list[tuple[Study, str, int, float, np.ndarray]]:
    """``(study, split, k, value, states under it)`` of every value of every family and split:
    the split's values (``split_values``, seeded by the family's name) with ``states`` dealt
    among them (one seeded permutation), so each split holds every state once."""
    order = np.random.default_rng([seed, 24]).permutation(states)
    plan = []
    for st in studies:
        for split in SPLITS[1:]:
            rng = np.random.default_rng([seed, list(SPLITS).index(split),
                                         zlib.crc32(st.family.name.encode())])
            values = split_values(st.in_range, st.extreme, split, grid=grid, draws=draws,
                                  rng=rng)
            for k, value in enumerate(values):
                plan.append((st, split, k, float(value), np.sort(order[k::len(values)])))
    return plan


def _perturbed_rollouts(tracker, sources: dict, states: np.ndarray, val, workers: int,
                        folder: Path, file: str, key: dict, bar) -> dict:
    """``{source: (validation indices, RolloutResults, its tracker)}`` of every source from
    its share of ``states`` under ``tracker`` (a replanning source: ``tracker`` replanning; a
    policy: its episodes, pushed within the oracle's tf of each state): the cached ones read,
    the others in one batch per tracker (each rollout's noise and pushes drawn by its
    validation index, so every source meets the same ones), then cached per source
    (``folder/<source>/<file>``, keyed by ``key`` and the source's)."""
    from eval.evaluation import load_rollouts, save_rollouts, states_key

    def cache(name):
        return folder / name / file

    out, todo = {}, {}
    for name, (Z, rows, source_key, how) in sources.items():
        idx = np.intersect1d(states, rows)
        policy = isinstance(how, tuple)
        used = tracker if how is None or policy else how.tracker(tracker)
        full_key = {"tracker": used.settings(), "states": states_key(val.P[idx]),
                    "success_tolerance": tracker.system.success_tolerance, **key,
                    "model": source_key, "draws": "by validation index"}
        res = load_rollouts(cache(name), full_key)
        if res is None and policy:
            agent, task = how
            tf = sources["oracle"][0][idx, -1]  # NaN where the oracle has none: the budget
            res = used.rollout_policy(agent, val.P[idx], task, workers=workers, draw_ids=idx,
                                      tf=tf)
            save_rollouts(cache(name), res, full_key)
        if res is None:
            todo.setdefault(None if how is None else name, (used, []))[1].append(
                (name, idx, Z[idx], full_key))
        else:
            out[name] = (idx, res, used)
            bar.update(len(idx))
    for used, items in todo.values():
        idx_all = np.concatenate([t[1] for t in items])
        done = bar.n
        res = used.rollout_batch(val.P[idx_all], np.concatenate([t[2] for t in items]),
                                 workers=workers, draw_ids=idx_all,
                                 progress=lambda n, done=done: bar.update(done + n - bar.n))
        start = 0
        for name, idx, _, full_key in items:
            part = res.select(np.arange(start, start + len(idx)))
            start += len(idx)
            save_rollouts(cache(name), part, full_key)
            out[name] = (idx, part, used)
    return {name: out[name] for name in sources}


def _summarise(cfg, system, studies, nominal, per_value, names) -> dict:
    """The report's numbers: per source and split, per family and split, per value."""
    def add(counts: dict, more: dict):
        for k, v in more.items():
            counts[k] = counts.get(k, 0) + v

    splits = {name: {s: {"success": 0, "n": 0, "reasons": {}} for s in SPLITS} for name in names}
    families = {st.family.name: {name: {s: {"success": 0, "n": 0} for s in SPLITS[1:]}
                                 for name in names} for st in studies}
    for name in names:
        res = nominal[name]
        splits[name]["nominal"].update(success=res.n_success, n=len(res), reasons=res.counts())
    for row in per_value:
        cell = splits[row["source"]][row["split"]]
        cell["success"] += row["success"]
        cell["n"] += row["n"]
        add(cell["reasons"], row["reasons"])
        fam = families[row["family"]][row["source"]][row["split"]]
        fam["success"] += row["success"]
        fam["n"] += row["n"]
    return {
        "system": system.name, "tolerance": system.success_tolerance,
        "families": [{"name": st.family.name, "kind": st.family.kind, "unit": st.family.unit,
                      "description": st.family.description, "nominal": st.family.nominal,
                      "in_range": list(st.in_range), "extreme": list(st.extreme)}
                     for st in studies],
        "grid": cfg.robustness.grid, "draws": cfg.robustness.draws, "sources": names,
        "splits": splits, "per_family": families, "per_value": per_value,
    }


def _pct(success: int, n: int) -> str:
    return f"{success:,}/{n:,} ({100.0 * success / n:.1f} %)" if n else "—"


def _markdown(report: dict, studies, system, stages, seconds) -> list[str]:
    from eval import provenance
    from eval.report import stage_table

    names = report["sources"]
    lines = [f"# {system.name}: robustness under model mismatch", "",
             *provenance.header_lines(report["run"]), "",
             f"Success (final error < {report['tolerance']:g}) of each source tracked by TVLQR "
             "planned with the nominal model, in physics perturbed one family at a time, from "
             + (f"{report['states']:,} of the {report['validation_n']:,} validation states (a "
                "seeded subset). " if report["states"] < report["validation_n"] else
                f"the {report['states']:,} validation states. ") +
             f"Nominal: the experiment's rollouts. In-range and extreme: {report['grid']} grid "
             f"and {report['draws']} seeded values per family and split, the validation states "
             "dealt among them.", "",
             "| source | nominal | in-range | extreme |", "|---|---|---|---|"]
    for name in names:
        s = report["splits"][name]
        lines.append(f"| {name} | " + " | ".join(_pct(s[k]["success"], s[k]["n"])
                                                 for k in SPLITS) + " |")
    lines += ["", "## Per family", "",
              "| family | what | in-range | extreme | " + " | ".join(
                  f"{n} in / ext" for n in names) + " |",
              "|---|---|---|---|" + "---|" * len(names)]
    for st in studies:
        fam = report["per_family"][st.family.name]
        cells = [f"{_rate(fam[n]['in_range'])} / {_rate(fam[n]['extreme'])}" for n in names]
        lines.append(f"| {st.family.name} | {st.family.description} ({st.family.unit}) | "
                     f"[{st.in_range[0]:g}, {st.in_range[1]:g}] | "
                     f"[{st.extreme[0]:g}, {st.extreme[1]:g}] | " + " | ".join(cells) + " |")
    reasons = sorted({r for n in names for s in SPLITS
                      for r in report["splits"][n][s]["reasons"]} - {"ok"})
    if reasons:
        lines += ["", "## Failures by reason", "",
                  "| source | split | " + " | ".join(reasons) + " |",
                  "|---|---|" + "---|" * len(reasons)]
        for n in names:
            for s in SPLITS:
                counts = report["splits"][n][s]["reasons"]
                lines.append(f"| {n} | {s} | " + " | ".join(
                    f"{counts.get(r, 0):,}" for r in reasons) + " |")
    lines += ["", "## Where each family breaks", "",
              "The lowest success of any value per family and source (value in brackets); "
              "`robustness_curves.png` shows every value, `robustness.json` (`per_value`) "
              "holds them.", "",
              "| family | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for st in studies:
        cells = []
        for n in names:
            rows = [r for r in report["per_value"] if r["family"] == st.family.name
                    and r["source"] == n and r["n"]]
            worst = min(rows, key=lambda r: r["success"] / r["n"])
            cells.append(f"{100.0 * worst['success'] / worst['n']:.0f} % ({worst['value']:.3g})")
        lines.append(f"| {st.family.name} | " + " | ".join(cells) + " |")
    files = report["files"]
    lines += ["", f"![success against each perturbation]({files['curves']})", ""]
    if "rrd" in files:
        lines += [f"Failures, a seeded selection per source: `{files['rrd']}` (entity "
                  "`rollouts/<source>/<family>=<value>/<state>_<reason>`).", ""]
    lines += stage_table(stages, seconds)
    return lines


def _rate(cell: dict) -> str:
    return f"{100.0 * cell['success'] / cell['n']:.1f} %" if cell["n"] else "—"


def _write(folder: Path, report: dict, lines: list[str]) -> None:
    from optimal_control.files import atomic_write_json, atomic_write_text

    atomic_write_json(str(folder / "robustness.json"), report)
    atomic_write_text(str(folder / "robustness.md"), "\n".join(lines).rstrip() + "\n")


def _log_failures(path: Path, system, recorded: dict, per_source: int, seed: int,
                  workers: int):
    """A seeded selection of ``per_source`` failures of each source, re-simulated with their
    perturbed trackers (recorded) and logged to ``path``; None when there are none."""
    from tracking import RolloutResults, log_rollouts

    rng = np.random.default_rng(seed)
    parts, labels = [], []
    for items in recorded.values():
        if not items:
            continue
        pick = np.sort(rng.choice(len(items), size=min(per_source, len(items)), replace=False))
        for i in pick:  # the same draws of noise and pushes as in the study
            tr, x0, Z, row, label = items[i]
            parts.append(tr.rollout_batch(x0[None], Z[None], workers=1, record=True,
                                          draw_ids=[row]))
            labels.append(label)
    if not parts:
        return None
    return log_rollouts(path, system, RolloutResults.concatenate(parts), labels=labels,
                        workers=workers)
