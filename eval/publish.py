"""``trajmoe publish``: a run's report, as the run wrote it, becomes a results page.

The page is the report's Markdown with its figures copied beside it (``<to>/<name>/``) and
their links rewritten; the report's JSON and ``stages.json`` (which records what made the run)
travel with them, so the page's figures and its provenance (date, commit, command, machine, wall
time) are the run's own.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from optimal_control.errors import TrajmoeError
from optimal_control.files import atomic_write_bytes

FIGURE_LINK = re.compile(r"!\[([^\]]*)\]\(([^)\s]+\.png)\)")
#: A page's hand-written analysis (citing the report's figures) follows this line, and
#: ``publish`` keeps it when it rewrites the report above it.
ANALYSIS_MARKER = "<!-- analysis: written by hand below this line, kept by `trajmoe publish` -->"


def publish(run_dir: Path, to: Path, name: str | None = None) -> Path:
    """Copy the report of the experiment run in ``run_dir`` to ``<to>/<name>.md`` (default name:
    the run directory's) with its figures and data files under ``<to>/<name>/``; what the page
    held after ``ANALYSIS_MARKER`` stays at its end."""
    run_dir, to = Path(run_dir), Path(to)
    stages = run_dir / "stages.json"
    record = json.loads(stages.read_text(encoding="utf-8")).get("run") \
        if stages.is_file() else None
    if not record:
        raise TrajmoeError(f"{run_dir} holds no report that says what made it (no stages.json "
                           "with a run record): run `trajmoe run` or `trajmoe reproduce` into "
                           "it first (a run by an older trajmoe: rerun it, which reuses what is "
                           "done)")
    report = run_dir / str(record.get("report", ""))
    if not record.get("report") or not report.is_file():
        raise TrajmoeError(f"{stages}: its report {record.get('report')!r} is missing")
    name = name or run_dir.resolve().name
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name):
        raise TrajmoeError(f"--name {name!r}: use letters, digits, '.', '_' or '-'")
    text = report.read_text(encoding="utf-8")
    figures = []

    def relink(match: re.Match) -> str:
        src = (run_dir / match.group(2)).resolve()
        if not src.is_file():
            raise TrajmoeError(f"{report}: figure {match.group(2)} is missing")
        figures.append(src)
        return f"![{match.group(1)}]({name}/{src.name})"

    page_text = FIGURE_LINK.sub(relink, text)
    assets = to / name
    assets.mkdir(parents=True, exist_ok=True)
    data = [report.with_suffix(".json"), stages]
    for src in [*figures, *data]:
        if src.is_file():
            atomic_write_bytes(str(assets / src.name), src.read_bytes())
    kept = {f.name for f in figures}
    for old in assets.glob("*.png"):  # figures of an earlier publication that this one lacks
        if old.name not in kept:
            old.unlink()
    page = to / f"{name}.md"
    if page.is_file() and ANALYSIS_MARKER in (old_text := page.read_text(encoding="utf-8")):
        page_text = page_text.rstrip("\n") + "\n\n" + ANALYSIS_MARKER \
            + old_text.split(ANALYSIS_MARKER, 1)[1]
    atomic_write_bytes(str(page), page_text.encode("utf-8"))
    return page
