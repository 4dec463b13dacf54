"""The RL experiment's report: ``rl_results.json``, Fig. 4 (learning curves) and Fig. 5
(success per region, PPO beside the MoE and the paper), the terminal table, and ``rl.md`` (what
made the run, the table and the figures; ``trajmoe publish`` copies it)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from eval.rl.training import read_curve, write_run_json


def write_rl_report(out_dir: str | os.PathLike, results: dict | None = None, *,
                    moe_success: dict | None = None, echo=print) -> dict:
    """(Re)write ``rl_results.json``, ``fig4_learning_curve.{png,json}``,
    ``fig5_success.{png,json}`` and print the table; ``moe_success`` fills the MoE slot."""
    out = Path(out_dir)
    if results is None:
        results = json.loads((out / "rl_results.json").read_text(encoding="utf-8"))
    for row in results["regions"]:
        if moe_success and row["region"] in moe_success:
            k, n = moe_success[row["region"]]
            row["moe_success"], row["moe_n"] = int(k), int(n)
    write_run_json(out / "rl_results.json", results)

    curves = {row["region"]: read_curve(out / row["region"]) for row in results["regions"]}
    write_run_json(out / "fig4_learning_curve.json", curves)
    write_run_json(out / "fig5_success.json", results["regions"])
    _plot_curves(curves, out / "fig4_learning_curve.png", results["system"])
    _plot_success(results["regions"], out / "fig5_success.png", results["system"])
    echo(format_rl_table(results["regions"]))
    return results


def write_rl_page(out_dir: str | os.PathLike, results: dict, record: dict) -> Path:
    """``rl.md`` (what made the run, the table per region, the figures) and ``stages.json``
    (each region's training time and the run record, which names ``rl.md``)."""
    from eval.provenance import header_lines
    from eval.report import write_stages
    from optimal_control.files import atomic_write_text

    out, rows = Path(out_dir), results["regions"]

    def frac(k, n):
        return "—" if k is None else f"{k}/{n}"

    lines = [f"# PPO on the {results['system']}: success by initial-state region (paper §IV)",
             "", *header_lines(record), "",
             "| region | PPO steps | PPO success | paper PPO | MoE success | paper MoE | "
             "PPO training (s) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['region']} | {r['timesteps']:,} | {frac(r['ppo_success'], r['n'])} | "
            f"{frac(*(r.get('paper_ppo') or (None, None)))} | "
            f"{frac(r.get('moe_success'), r.get('moe_n'))} | "
            f"{frac(*(r.get('paper_moe') or (None, None)))} | {r['train_wall_time']:.0f} |")
    if results.get("moe_model"):
        lines += ["", f"MoE: `{results['moe_model']}`, tracked from the same states."]
    lines += ["", "## Figures", "", "Learning curves (paper Fig. 4):", "",
              "![fig4_learning_curve](fig4_learning_curve.png)", "",
              "Success by region (paper Fig. 5):", "", "![fig5_success](fig5_success.png)"]
    page = out / "rl.md"
    atomic_write_text(page, "\n".join(lines) + "\n")
    stages = [{"stage": f"ppo {r['region']}", "wall_s": round(r["this_call_wall_time"], 1),
               "trained_wall_s": round(r["train_wall_time"], 1)} for r in rows]
    write_stages(stages, record["wall_s"], out, run={**record, "report": page.name})
    return page


def format_rl_table(rows: list[dict]) -> str:
    def frac(k, n):
        return "-" if k is None else f"{k}/{n}"
    lines = [f"{'region':<8} {'steps':>9} {'PPO':>11} {'paper PPO':>11} {'MoE':>11} "
             f"{'paper MoE':>11} {'train s':>8}"]
    for r in rows:
        pm = r.get("paper_moe")
        lines.append(
            f"{r['region']:<8} {r['timesteps']:>9} {frac(r['ppo_success'], r['n']):>11} "
            f"{frac(*(r.get('paper_ppo') or (None, None))):>11} "
            f"{frac(r.get('moe_success'), r.get('moe_n')):>11} "
            f"{frac(*(pm or (None, None))):>11} {r.get('train_wall_time', 0):>8.0f}")
    return "\n".join(lines)


def _plot_curves(curves: dict[str, list[dict]], path: Path, system: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for region, rows in curves.items():
        if rows:
            t = np.array([r["timesteps"] for r in rows])
            m = np.array([r["return_mean"] for r in rows])
            ax.plot(t, m, label=region)
    ax.axhline(0.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean episode return")
    ax.set_title(f"PPO on the {system} (paper Fig. 4); positive = successful policies")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_success(rows: list[dict], path: Path, system: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["region"] for r in rows]
    x = np.arange(len(rows))
    w = 0.2

    def rate(k, n):
        return np.nan if k is None or not n else k / n

    bars = {
        "PPO (ours)": [rate(r["ppo_success"], r["n"]) for r in rows],
        "PPO (paper)": [rate(*(r.get("paper_ppo") or (None, None))) for r in rows],
        "MoE (ours)": [rate(r.get("moe_success"), r.get("moe_n")) for r in rows],
        "MoE (paper)": [rate(*(r.get("paper_moe") or (None, None))) for r in rows],
    }
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (label, vals) in enumerate(bars.items()):
        ax.bar(x + (i - 1.5) * w, np.nan_to_num(vals, nan=0.0), w, label=label,
               hatch="//" if "paper" in label else None, alpha=0.6 if "paper" in label else 1.0)
    ax.set_xticks(x, names)
    ax.set_ylim(0, 1.2)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("rollout success rate")
    ax.set_title(f"{system}: success by initial-state region (paper Fig. 5)")
    ax.legend(fontsize=8, loc="upper center", ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
