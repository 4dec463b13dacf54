"""Result tables: a JSON list of rows and a Markdown table beside it."""

from __future__ import annotations

import json
import os
from pathlib import Path

COLUMNS = ("id", "validation_error", "mse", "success", "n", "oracle_success",
           "paper_validation_error", "paper_success")


def _fmt(v, digits=4):
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _paper_success(r: dict) -> str:
    ps, pn = r.get("paper_success"), r.get("paper_n")
    if ps is None:
        return "—"
    return f"{ps}/{pn}" if pn else str(ps)


def write_table(rows: list[dict], out_dir: Path, name: str, *, title: str,
                notes: list[str] = ()) -> tuple[Path, Path]:
    """Write ``<name>.json`` (the rows) and ``<name>.md`` (a table, then notes) atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    js, md = out_dir / f"{name}.json", out_dir / f"{name}.md"
    lines = [f"# {title}", "",
             "| model | validation error (Huber) | MSE | success | oracle | paper error "
             "| paper success |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['id']} | {_fmt(r['validation_error'])} | {_fmt(r.get('mse'))} | "
            f"{r['success']}/{r['n']} | {r['oracle_success']}/{r['n']} | "
            f"{_fmt(r.get('paper_validation_error'), 3)} | {_paper_success(r)} |"
        )
    if notes:
        lines += ["", *notes]
    for path, text in ((js, json.dumps(rows, indent=2) + "\n"), (md, "\n".join(lines) + "\n")):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return js, md


def format_table(rows: list[dict]) -> str:
    """A plain-text table for the terminal."""
    head = (f"{'model':<24}{'val. error':>11}{'success':>10}{'oracle':>9}{'paper err':>11}"
            f"{'paper succ':>11}")
    out = [head, "-" * len(head)]
    for r in rows:
        out.append(
            f"{r['id']:<24}{_fmt(r['validation_error']):>11}{r['success']:>6}/{r['n']:<4}"
            f"{r['oracle_success']:>8}{_fmt(r.get('paper_validation_error'), 3):>11}"
            f"{_paper_success(r):>11}"
        )
    return "\n".join(out)
