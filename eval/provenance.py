"""What made a result: the date, the commit, the command, the machine and the wall time.

Every report a run writes opens with these (``header_lines``), and the run's ``stages.json``
keeps them under ``"run"`` with the report's file name, so that a figure copied from a report can
always be traced to its run; ``trajmoe publish`` reads them there to find the report.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

PROJECT_DIR = Path(__file__).resolve().parent.parent


def current_command() -> str:
    """This process's command line as a user would type it (``trajmoe ...`` for the CLI)."""
    argv = list(sys.argv)
    script = Path(argv[0]) if argv else Path()
    if script.name == "trajmoe" or script.parts[-2:] == ("eval", "cli.py"):  # or -m eval.cli
        return shlex.join(["trajmoe", *argv[1:]])
    if argv and argv[0] in ("", "-c"):
        return "python (interactive or -c)"
    return shlex.join(["python", *argv])


def commit() -> str:
    """The git commit of the trajmoe checkout that runs, ``+ local changes`` when tracked files
    differ from it; the package version when trajmoe is not run from a git checkout."""

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(PROJECT_DIR), *args], capture_output=True,
                                  text=True, timeout=10, check=False)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    head = git("rev-parse", "HEAD")
    if not head:
        from importlib import metadata

        try:
            return f"trajmoe {metadata.version('trajmoe')} (not a git checkout)"
        except metadata.PackageNotFoundError:
            return "unknown (not a git checkout)"
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return f"{head[:12]}{' + local changes' if dirty else ''}"


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def cpu_count() -> int:
    """The CPUs this process may run on (a container's share, not the host's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def memory_gib() -> float | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (AttributeError, ValueError, OSError):
        return None


def machine() -> str:
    """``<CPU model>, <n> CPUs, <m> GiB, <OS>``."""
    mem = memory_gib()
    parts = [cpu_model(), f"{cpu_count()} CPUs"]
    if mem is not None:
        parts.append(f"{mem:.0f} GiB")
    parts.append(f"{platform.system()} {platform.machine()}, Python {platform.python_version()}")
    return ", ".join(parts)


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")


def run_record(*, started: str, wall_s: float, command: str | None = None,
               reused: list[str] = ()) -> dict:
    """The provenance of one run (JSON-ready): ``started`` is ``utc_now()`` taken at its start;
    ``reused`` names the stages an earlier run had done (they count only their loading time)."""
    return {"date": started, "commit": commit(), "command": command or current_command(),
            "machine": machine(), "wall_s": round(float(wall_s), 1), "reused": list(reused)}


def format_duration(seconds: float) -> str:
    s = int(round(seconds))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h} h {m} min {s} s" if h else f"{m} min {s} s" if m else f"{s} s"


def header_lines(record: dict) -> list[str]:
    """Markdown lines that open a report: what made it."""
    wall = format_duration(record["wall_s"])
    if record.get("reused"):
        wall += f" (reused from an earlier run: {', '.join(record['reused'])})"
    return ["| date | commit | command | machine | wall time |", "|---|---|---|---|---|",
            f"| {record['date']} | {record['commit']} | `{record['command']}` | "
            f"{record['machine']} | {wall} |"]
