"""The paper's experiments: Table I (pendulum) and the vehicle result."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval import figures
from eval.experiment import ExperimentConfig, ExperimentResult, run_experiment
from eval.report import format_table, write_table

TOLERANCES = (0.5, 1.0, 2.0, 5.0)  # multiples of the system's success tolerance


def _difference_notes(rows: list[dict], result: ExperimentResult, tol: float) -> list[str]:
    """One line per row whose success differs from the paper's by more than 1% of n: how its
    rollouts failed (reasons, near misses within 2x the tolerance, the gate's confidence)."""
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
        conf = result.gate_confidence.get(r["id"])
        if conf is not None and conf < 0.9:
            line += (f" Its gate is soft (mean top probability {conf:.2f} on the validation "
                     "states): trained through the blend, no single expert was fitted to be "
                     "used alone, which the argmax prediction does.")
        if ps > r["success"] and r["id"] != "snn" and r.get("paper_validation_error") \
                and r["validation_error"] > 2 * r["paper_validation_error"]:
            line += " Its validation error is also far above the paper's."
        notes.append(line)
    return notes


def tolerance_table(result: ExperimentResult, tol: float) -> list[str]:
    """Success counts of the same rollouts at other tolerances (not a tuning: a sensitivity)."""
    head = "| model | " + " | ".join(f"< {m * tol:g}" for m in TOLERANCES) + " |"
    lines = [head, "|---" * (len(TOLERANCES) + 1) + "|"]
    for mid, err in result.errors.items():
        lines.append(f"| {mid} | " + " | ".join(str(int(np.sum(err < m * tol)))
                                                for m in TOLERANCES) + " |")
    return lines


def contingency(labels: np.ndarray, goal: np.ndarray, goal_names: list[str]) -> str:
    """Markdown contingency table of cluster labels against the final angle class."""
    k = int(labels.max()) + 1
    head = "| cluster | " + " | ".join(goal_names) + " |"
    lines = [head, "|---" * (len(goal_names) + 1) + "|"]
    for c in range(k):
        counts = [int(np.sum((labels == c) & (goal == g))) for g in range(len(goal_names))]
        lines.append(f"| {c} | " + " | ".join(map(str, counts)) + " |")
    return "\n".join(lines)


def _pendulum_figures(*, system, train, val, models, results, out: Path) -> dict[str, str]:
    files = {}
    lo, hi = system.sampling.lower, system.sampling.upper
    a = np.linspace(lo[0], hi[0], 181)
    b = np.linspace(lo[1], hi[1], 81)
    A, B = np.meshgrid(a, b)
    grid = np.stack([A.ravel(), B.ravel()], axis=1)
    theta_f = (system.n_knots - 1) * system.nx  # index of the final angle in Z
    maps = {mid: models[mid].predict(grid)[:, theta_f].reshape(B.shape) / np.pi
            for mid in ("snn", "moe-custom") if mid in models}
    if maps:
        files["theta_f"] = str(figures.predicted_state_map(
            (a, b), maps, out / "fig1_theta_f.png", xlabel="θ0 (rad)", ylabel="ω0 (rad/s)",
            what="θf / π"))
    labelings = {"custom (final angle)": train.labels[train.converged]}
    for mid in ("moe-kmeans-3", "moe-kmeans-4", "moe-kmeans-10"):
        if mid in models:
            labelings[mid] = models[mid].labels_
    files["clusters"] = str(figures.clustered_samples(
        train.P[train.converged], labelings, out / "fig1c_clusters.png",
        xlabel="θ0 (rad)", ylabel="ω0 (rad/s)"))
    return files


def _report(result: ExperimentResult, out: Path, name: str, title: str,
            notes: list[str]) -> ExperimentResult:
    """Write ``<name>.md``/``.json`` with ``notes`` and the wall time; print the table."""
    notes = [*notes, "", f"Wall time of this run: {result.seconds:.0f} s (cached stages are "
             "reused)."]
    js, md = write_table(result.rows, out, name, title=title, notes=notes)
    result.files.update(table_json=str(js), table_md=str(md))
    print(format_table(result.rows))
    print(f"\nwrote {md}, {js} and figures/.rrd in {out} ({result.seconds:.0f} s)")
    return result


def reproduce_pendulum(out: Path, *, workers: int | None = None, quiet: bool = False,
                       config: str = "pendulum") -> ExperimentResult:
    """Paper Table I: nine models, 1000 validation rollouts each -> table1.md / table1.json.

    ``config``: the experiment config (name in eval/configs or a TOML path)."""
    cfg = ExperimentConfig.load(config, workers=workers)
    result = run_experiment(cfg, out, quiet=quiet, make_figures=_pendulum_figures)
    from optimal_control.dataset import load_dataset

    train = load_dataset(out / "data" / "train")
    system = train.system
    goals = [g.name for g in system.ocp.goals]
    sections = []
    from moe import load_model

    for mid in [r["id"] for r in result.rows if r["id"].startswith("moe-kmeans")]:
        model = load_model(out / "models" / mid)
        sections += ["", f"### {mid}: clusters against the final angle", "",
                     contingency(model.labels_, train.labels[train.converged], goals)]
    custom = next((r for r in result.rows if r["id"] == "moe-custom"), None)
    notes = [
        f"Validation: {result.rows[0]['n']} seeded initial states; oracle = tracking the exact "
        f"OCP solutions ({result.rows[0]['oracle_success']} succeed). Validation error: Huber "
        "(δ = 1) in raw units averaged over the 75 dimensions, on the converged validation "
        "samples. Success: the tracked final state within "
        f"{system.success_tolerance:g} of any upright (‖(wrap(θ − π), ω)‖₂).",
    ]
    if custom and custom.get("classifier_accuracy") is not None:
        notes.append("MoE custom classifier held-out accuracy: "
                     f"{custom['classifier_accuracy']:.4f}.")
    diffs = _difference_notes(result.rows, result, system.success_tolerance)
    if diffs:
        notes += ["", "## Where we differ from the paper", "", *diffs]
    notes += ["", "## Sensitivity to the success tolerance", "",
              "Successes of the same rollouts judged at other tolerances (ours is "
              f"{system.success_tolerance:g}; the paper does not state its pendulum threshold):",
              "", *tolerance_table(result, system.success_tolerance)]
    notes += ["", "## k-means clusters", *sections]
    return _report(result, out, "table1", "Table I — pendulum swing-up", notes)


def reproduce_vehicle(out: Path, *, n: int | None = None, workers: int | None = None,
                      quiet: bool = False) -> ExperimentResult:
    """The vehicle: MoE custom (6 clusters), k-means 5/10/20 and SNN -> vehicle.md / .json.

    ``n`` shrinks the training set (and the validation set to n // 12, at least 100)."""
    overrides = {"workers": workers}
    if n is not None:
        overrides.update(train_n=n, validation_n=max(100, n // 12))
    cfg = ExperimentConfig.load("vehicle", **overrides)
    result = run_experiment(cfg, out, quiet=quiet)
    notes = [
        f"Validation: {result.rows[0]['n']} seeded initial states; oracle "
        f"{result.rows[0]['oracle_success']}. Success: ‖(x, y, wrap(θ), v)_f‖₂ < 0.5 (paper).",
    ]
    diffs = _difference_notes(result.rows, result, 0.5)
    if diffs:
        notes += ["", "## Where we differ from the paper", "", *diffs]
    return _report(result, out, "vehicle", "Vehicle — rollout success", notes)
