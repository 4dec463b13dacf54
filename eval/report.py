"""Result tables: a JSON list of rows and a Markdown table beside it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from optimal_control.files import atomic_write_json, atomic_write_text

TOLERANCES = (0.5, 1.0, 2.0, 5.0)  # multiples of the system's success tolerance

COLUMNS = ("id", "validation_error", "mse", "success", "n", "oracle_success",
           "paper_validation_error", "paper_success")


def _fmt(v, digits=4):
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _of(k, n) -> str:
    return "—" if k is None else f"{k}/{n}"


def _paper_success(r: dict) -> str:
    ps, pn = r.get("paper_success"), r.get("paper_n")
    if ps is None:
        return "—"
    return f"{ps}/{pn}" if pn else str(ps)


def write_table(rows: list[dict], out_dir: Path, name: str, *, title: str,
                notes: list[str] = (), tolerance: float | None = None,
                header: list[str] = ()) -> tuple[Path, Path]:
    """Write ``<name>.json`` (the rows) and ``<name>.md`` (the title, the ``header`` lines, a
    table, then notes) atomically.

    Optional columns appear when a row has them: the success at a stricter tolerance
    (``success_strict``), the authors' code's success rate, and the failures by reason when a
    row failed for a reason other than a missed goal (a collision, a divergence, ...)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    js, md = out_dir / f"{name}.json", out_dir / f"{name}.md"
    strict = next((r["strict_tolerance"] for r in rows if r.get("strict_tolerance")), None)
    authors = any(r.get("authors_code_success_rate") is not None for r in rows)
    succ = "success" if tolerance is None else f"success (< {tolerance:g})"
    head = ["model", "validation error (Huber)", "MSE", succ]
    if strict is not None:
        head.append(f"success (< {strict:g})")
    head += ["oracle", "paper error", "paper success"]
    if authors:
        head.append("authors' code")
    reasons = any(set(r.get("reasons") or {}) - {"ok", "missed"} for r in rows)
    if reasons:
        head.append("failures by reason")
    lines = [f"# {title}", "", *header, *([""] if header else []),
             "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for r in rows:
        cells = [r["id"], _fmt(r["validation_error"]), _fmt(r.get("mse")),
                 f"{r['success']}/{r['n']}"]
        if strict is not None:
            cells.append(_of(r.get("success_strict"), r["n"]))
        cells += [_of(r.get("oracle_success"), r["n"]), _fmt(r.get("paper_validation_error"), 3),
                  _paper_success(r)]
        if authors:
            rate = r.get("authors_code_success_rate")
            cells.append("—" if rate is None else f"{rate:.3f}")
        if reasons:
            failed = {k: v for k, v in sorted((r.get("reasons") or {}).items()) if k != "ok"}
            cells.append(", ".join(f"{k} {v}" for k, v in failed.items()) or "—")
        lines.append("| " + " | ".join(cells) + " |")
    if notes:
        lines += ["", *notes]
    for path, text in ((js, json.dumps(rows, indent=2) + "\n"), (md, "\n".join(lines) + "\n")):
        atomic_write_text(path, text)
    return js, md


def planner_lines(rows: list[dict]) -> list[str]:
    """Markdown lines on the ``[[planners]]`` rows: what each polishes and how often it
    re-solves, and what planning cost (none without such rows)."""
    planned = [r for r in rows if r.get("planner")]
    if not planned:
        return []
    lines = ["## Planners", "",
             "A planner row's trajectories are its model's guesses polished by the system's NLP "
             "(`optimal_control.planner.Planner`: the gate's top candidates warm start IPOPT, "
             "the cheapest converged plan wins); with a replanning period the plan is re-solved "
             "from the MuJoCo state as the rollout goes, warm started from the rest of the plan "
             "and the model's guesses there. Planning time: wall seconds on one thread, the "
             "initial plan and every re-solve, per rollout and per control period stepped.", "",
             "| planner | model | candidates | re-solve every | re-solves per rollout | "
             "planning per rollout (ms) | per control step (ms) | success |",
             "|---|---|---|---|---|---|---|---|"]
    for r in planned:
        p = r["planner"]
        every = "—" if p["replan_every"] is None else f"{p['replan_every']:g} s"
        model = p["model"] + (", multiplier memory" if p.get("memory") else "")
        lines.append(f"| {r['id']} | {model} | {p['candidates']} | {every} | "
                     f"{p['re_solves_per_rollout']:.1f} | "
                     f"{1e3 * p['plan_seconds_per_rollout']:.1f} | "
                     f"{p['plan_ms_per_control_step']:.2f} | {r['success']}/{r['n']} |")
    return lines


def stage_table(stages: list[dict], total: float, fits: list[dict] = ()) -> list[str]:
    """Markdown lines: where the run's time went (wall and CPU per stage), then each row's
    fit time (recorded when the model was trained, possibly by an earlier run)."""
    lines = ["## Where the time went", "",
             f"Wall time of this run: {total:.0f} s. A stage done by an earlier run shows only "
             "its loading time (a dataset's generation time is in its manifest, beside); CPU "
             "counts every thread and worker process.", "",
             "| stage | wall (s) | CPU (s) | generation (s) |", "|---|---|---|---|"]
    lines += [f"| {s['stage']} | {s['wall_s']:.1f} | {s['cpu_s']:.1f} | "
              f"{_fmt(s.get('generated_wall_s'), 0)} |" for s in stages]
    timed = [r for r in fits if r.get("fit_seconds") is not None]
    if timed:
        lines += ["", "Fit time of each model (one thread; when it was trained): " + ", ".join(
            f"{r['id']} {r['fit_seconds']:.0f} s" for r in timed) + "."]
    return lines


def write_stages(stages: list[dict], total: float, out_dir: Path, *,
                 run: dict | None = None) -> Path:
    """``stages.json``: the run's stages with their wall and CPU seconds, the total and what
    made the run (``run``: ``eval.provenance.run_record`` with the report's file name)."""
    path = out_dir / "stages.json"
    body = {"wall_s": round(total, 1), "stages": stages}
    if run is not None:
        body["run"] = run
    atomic_write_json(str(path), body)
    return path


#: Figures a report shows, in order, with their captions (files an experiment writes).
FIGURE_CAPTIONS = {
    "success": "Rollout success of every model (beside the paper's, where it has one)",
    "final_errors": "Final-state error of every tracked rollout against the tolerance",
    "theta_f": "The final state predicted over the parameter plane (paper Fig. 1b/d)",
    "clusters": "The training states coloured by each labeling (paper Fig. 1c)",
    "auto_groups": "The groups `clustering = \"auto\"` found, beside the expert labels and the "
                   "regions it merged",
    "paths": "Predicted paths seen from above, with the obstacles",
    "predicted_class": "The validation states by their class and by the gate's pick",
}


def figure_lines(files: dict[str, str], out_dir: Path) -> list[str]:
    """Markdown lines embedding the run's PNG figures (paths relative to the report, which
    lies in ``out_dir``): the common ones first, then the system's own."""
    pngs = {k: Path(v) for k, v in files.items() if str(v).endswith(".png")}
    order = [k for k in FIGURE_CAPTIONS if k in pngs] + sorted(k for k in pngs
                                                               if k not in FIGURE_CAPTIONS)
    if not order:
        return []
    lines = ["## Figures"]
    for key in order:
        path = pngs[key]
        rel = os.path.relpath(path, out_dir)
        caption = FIGURE_CAPTIONS.get(key, path.stem.replace("_", " "))
        lines += ["", f"{caption}:", "", f"![{path.stem}]({rel})"]
    return lines


def format_table(rows: list[dict]) -> str:
    """A plain-text table for the terminal."""
    strict = next((r["strict_tolerance"] for r in rows if r.get("strict_tolerance")), None)
    extra = f"{f'< {strict:g}':>10}" if strict is not None else ""
    head = (f"{'model':<24}{'val. error':>11}{'success':>10}{extra}{'oracle':>9}"
            f"{'paper err':>11}{'paper succ':>11}{'fit (s)':>9}")
    out = [head, "-" * len(head)]
    for r in rows:
        cell = f"{r.get('success_strict', '—'):>10}" if strict is not None else ""
        out.append(
            f"{r['id']:<24}{_fmt(r['validation_error']):>11}{r['success']:>6}/{r['n']:<4}{cell}"
            f"{_fmt(r.get('oracle_success')):>8}{_fmt(r.get('paper_validation_error'), 3):>11}"
            f"{_paper_success(r):>11}{_fmt(r.get('fit_seconds'), 0):>9}"
        )
    return "\n".join(out)


# -- the notes under an experiment's table ----------------------------------------------------
def experiment_notes(cfg, system, train, models: dict, result) -> list[str]:
    """What the table's numbers mean, where they differ from the paper and why, their
    sensitivity to the success tolerance, and each clustering against the expert classes."""
    rows, tol = result.rows, system.success_tolerance
    kinds = {spec.id: spec for spec in cfg.models}
    notes = [
        f"Validation: {rows[0]['n']} seeded initial states; oracle = tracking the exact OCP "
        f"solutions ({rows[0]['oracle_success']} succeed). Validation error: Huber (δ = 1) in "
        f"raw units averaged over the {system.trajectory_dim} dimensions, on the converged "
        f"validation samples. Success: the tracked final state within {tol:g} of a goal (the "
        f"system's success error over ({', '.join(system.state_names)})).",
    ]
    custom = next((r for r in rows if r["id"] in kinds
                   and kinds[r["id"]].clustering == "custom"), None)
    if custom and custom.get("classifier_accuracy") is not None:
        notes.append(f"MoE {custom['id']} classifier held-out accuracy: "
                     f"{custom['classifier_accuracy']:.4f}.")
    diffs = difference_notes(rows, result, tol, kinds)
    if diffs:
        notes += ["", "## Where we differ from the paper", "", *diffs]
    if cfg.report.notes:
        notes += ["", "## Where we differ from the authors on purpose", "",
                  *(f"- {line}" for line in cfg.report.notes)]
    notes += ["", "## Sensitivity to the success tolerance", "",
              f"Successes of the same rollouts judged at other tolerances (ours is {tol:g}):",
              "", *tolerance_table(result, tol)]
    for mid, spec in kinds.items():
        report = getattr(models.get(mid), "clustering_report_", None)
        if spec.clustering != "auto" or report is None:
            continue
        notes += ["", f"## {mid}: the groups found from the data"]
        for labeling in system.labeling_names:  # against each of the system's own labelings
            reference = system.labels(train.Z[train.converged], labeling)
            notes += ["", f"Against the system's labeling {labeling!r}:", "",
                      report.summary(models[mid].labels_, reference, reference_name=labeling)]
    clustered = [mid for mid, spec in kinds.items()
                 if spec.model == "moe" and spec.clustering not in ("custom", "random", "auto")]
    if clustered:
        expert = train.labels[train.converged]
        names = [g.name for g in system.ocp.goals] if expert.max() < len(system.ocp.goals) \
            else [f"class {c}" for c in range(int(expert.max()) + 1)]
        notes += ["", "## Clusters against the expert classes"]
        for mid in clustered:
            notes += ["", f"### {mid}: clusters against the expert classes", "",
                      contingency(models[mid].labels_, expert, names)]
    return notes


def difference_notes(rows: list[dict], result, tol: float, kinds: dict) -> list[str]:
    """One line per row whose success differs from the paper's by more than 1% of n: how its
    rollouts failed (reasons, near misses within 2x the tolerance, the gate's confidence, for a
    custom MoE whether its gate picked the state's own class)."""
    notes = []
    for r in rows:
        ps = r.get("paper_success")
        if ps is None or r.get("paper_n") not in (None, r["n"]):
            continue  # no paper figure, or one out of another number of states
        if abs(r["success"] - ps) <= 0.01 * r["n"]:
            continue
        failures = {k: v for k, v in r["reasons"].items() if k != "ok"}
        why = ", ".join(f"{v} {k}" for k, v in sorted(failures.items())) or "no failures"
        line = f"- **{r['id']}**: {r['success']}/{r['n']} against the paper's {ps} ({why})."
        err = result.errors.get(r["id"])
        if err is not None and r["success"] < r["n"]:
            failed = err[err >= tol]
            near = int(np.sum(failed < 2 * tol))
            line += (f" {near} of its {len(failed)} failures are near misses (final error "
                     f"below {2 * tol:g}, twice the tolerance); median failed error "
                     f"{np.median(failed):.3g}.")
        rate = r.get("authors_code_success_rate")
        if rate is not None:
            line += (f" The authors' own code's published rate for this model is {rate:.3f} "
                     f"({round(rate * r['n'])} of {r['n']}), "
                     f"{'above' if rate * r['n'] > ps else 'below'} the paper's {ps}.")
        own = result.own_class.get(r["id"])
        if own is not None and err is not None and r["success"] < r["n"]:
            failed, abs_error = err >= tol, result.abs_error[r["id"]]
            right = failed & own
            line += (f" In {int(right.sum())} of its {int(failed.sum())} failures the gate "
                     "picked the expert of the state's own class")
            if right.any() and (own & ~failed).any():
                line += (f": that expert's prediction is off there (mean |error| "
                         f"{abs_error[right].mean():.3f} against "
                         f"{abs_error[own & ~failed].mean():.3f} where it succeeds)")
            line += "."
        conf = result.gate_confidence.get(r["id"])
        if conf is not None and conf < 0.9:
            line += (f" Its gate is soft (mean top probability {conf:.2f} on the validation "
                     "states): trained through the blend, no single expert was fitted to be "
                     "used alone, which the argmax prediction does.")
        if ps > r["success"] and kinds[r["id"]].model == "moe" \
                and r.get("paper_validation_error") \
                and r["validation_error"] > 2 * r["paper_validation_error"]:
            line += " Its validation error is also far above the paper's."
        notes.append(line)
    return notes


def tolerance_table(result, tol: float) -> list[str]:
    """Success counts of the same rollouts at other tolerances (not a tuning: a sensitivity)."""
    head = "| model | " + " | ".join(f"< {m * tol:g}" for m in TOLERANCES) + " |"
    lines = [head, "|---" * (len(TOLERANCES) + 1) + "|"]
    for mid, err in result.errors.items():
        lines.append(f"| {mid} | " + " | ".join(str(int(np.sum(err < m * tol)))
                                                for m in TOLERANCES) + " |")
    return lines


def contingency(labels: np.ndarray, classes: np.ndarray, class_names: list[str]) -> str:
    """Markdown contingency table of cluster labels against the expert classes."""
    k = int(labels.max()) + 1
    head = "| cluster | " + " | ".join(class_names) + " |"
    lines = [head, "|---" * (len(class_names) + 1) + "|"]
    for c in range(k):
        counts = [int(np.sum((labels == c) & (classes == g))) for g in range(len(class_names))]
        lines.append(f"| {c} | " + " | ".join(map(str, counts)) + " |")
    return "\n".join(lines)
