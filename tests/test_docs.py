"""The documentation tells the truth: its commands parse, its links resolve, its Python quick
start runs, the config reference is the schema's, and it speaks of the project only."""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = sorted([ROOT / "README.md", ROOT / "CONTRIBUTING.md",
                *(ROOT / "docs").rglob("*.md")])
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
INLINE = re.compile(r"`(trajmoe [^`]+)`")


def _rel(page: Path) -> str:
    return str(page.relative_to(ROOT))


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return next((a.choices for a in parser._actions
                 if isinstance(a, argparse._SubParsersAction)), {})


def _command_lines(text: str):
    """Every ``trajmoe ...`` command of a page: (command, from a code block?)."""
    for lang, body in FENCE.findall(text):
        if lang not in ("", "bash", "sh", "console", "shell"):
            continue
        for line in body.splitlines():
            line = re.sub(r"\s#.*$", "", line).strip().removeprefix("$ ")
            for part in re.split(r"\s*(?:&&|;|\|\|)\s*", line):
                if part.startswith("trajmoe "):
                    yield part, True
    for span in INLINE.findall(FENCE.sub("", text)):
        yield span, False


def _check_command(parser, command: str) -> str | None:
    """None when ``command`` names an existing subcommand and only its flags; a message else.
    A command from a code block without placeholders must also parse whole."""
    words = shlex.split(command)[1:]
    level, path = parser, ["trajmoe"]
    while words and _subparsers(level) and not words[0].startswith("-"):
        choices = _subparsers(level)
        if words[0] not in choices:
            return f"`{' '.join(path)}` has no subcommand {words[0]!r}"
        path.append(words[0])
        level = choices[words.pop(0)]
    if _subparsers(level):
        return f"`{' '.join(path)}` needs a subcommand"
    known = {o for a in level._actions for o in a.option_strings}
    for word in words:
        flag = word.split("=", 1)[0]
        if flag.startswith("--") and flag not in known:
            return f"`{' '.join(path)}` has no flag {flag}"
    return None


def test_every_documented_command_names_real_subcommands_and_flags():
    from eval.cli import build_parser

    parser = build_parser()
    problems, seen = [], 0
    for page in PAGES:
        for command, in_block in _command_lines(page.read_text(encoding="utf-8")):
            seen += 1
            problem = _check_command(parser, command)
            if problem is None and in_block and not re.search(r"[\[\]|…<>]|\.\.\.|[A-Z]{2,}",
                                                               command):
                try:  # a concrete command parses whole (required flags, choices, types)
                    parser.parse_args(shlex.split(command)[1:])
                except SystemExit:
                    problem = "does not parse (see the error above)"
            if problem:
                problems.append(f"{_rel(page)}: {command!r}: {problem}")
    assert seen > 20, "the pages should document the command line"
    assert not problems, "\n".join(problems)


def test_the_command_check_catches_a_renamed_flag_and_subcommand():
    from eval.cli import build_parser

    parser = build_parser()
    assert _check_command(parser, "trajmoe generate pendulum --out d --n 10") is None
    assert "no flag --samples" in _check_command(parser, "trajmoe generate pendulum --samples 3")
    assert "no subcommand" in _check_command(parser, "trajmoe generat pendulum")
    assert "needs a subcommand" in _check_command(parser, "trajmoe dataset")


def test_every_relative_link_resolves():
    broken = []
    for page in PAGES:
        for target in LINK.findall(page.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue  # a URL or an anchor on the same page
            path = (page.parent / target.split("#", 1)[0]).resolve()
            if not path.exists():
                broken.append(f"{_rel(page)}: {target}")
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_the_guide_pages_exist_and_link_to_each_other():
    guide = ["index", "concepts", "systems", "datasets", "learning", "tracking", "configs",
             "distributed", "benchmarks"]
    for name in guide:
        assert (ROOT / "docs" / f"{name}.md").is_file(), name
    index = (ROOT / "docs" / "index.md").read_text(encoding="utf-8")
    for name in guide[1:]:
        assert f"({name}.md)" in index, f"docs/index.md does not link {name}.md"
    assert "(results/index.md)" in index
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "(docs/index.md)" in readme and "(CONTRIBUTING.md)" in readme


def test_readme_fits_a_newcomers_five_minutes():
    assert len((ROOT / "README.md").read_text(encoding="utf-8").splitlines()) <= 200


def test_the_pages_speak_of_the_project_only():
    making = re.compile(r"\bsession\b|\bissue \d|\bissue #\d|machine was shared", re.I)
    found = [f"{_rel(page)}:{i}: {line.strip()}" for page in PAGES
             for i, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1)
             if making.search(line)]
    comment = re.compile(r"#.*(\b(last|this|earlier|previous|next) session\b|\bissue \d)", re.I)
    for path in [*ROOT.glob("*/**/*.py"), *ROOT.glob("eval/configs/*.toml")]:
        if ".git" in path.parts or "build" in path.parts:
            continue
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if comment.search(line):
                found.append(f"{_rel(path)}:{i}: {line.strip()}")
    assert not found, "\n".join(found)


def test_the_config_reference_is_generated_from_the_schema():
    from eval import config_reference

    assert config_reference.missing_docs() == []
    page = ROOT / "docs" / "configs.md"
    assert page.read_text(encoding="utf-8") == config_reference.reference(), (
        "docs/configs.md is stale: run `python -m eval.config_reference`")
    # every key the parser accepts is in it
    from eval.config import ExperimentConfig, PlannerSpec, estimator_params
    from optimal_control.system import TrackingSettings

    text = page.read_text(encoding="utf-8")
    keys = [f.name for f in dataclasses.fields(ExperimentConfig) if f.name != "source"]
    keys += [f.name for f in dataclasses.fields(TrackingSettings)]
    keys += [*estimator_params("snn"), *estimator_params("moe")]
    keys += [f.name for f in dataclasses.fields(PlannerSpec)]
    tables = {"models", "planners", "data", "tracking", "rerun", "report", "rl",
              "robustness"}  # headings
    assert [k for k in keys if f"`{k}`" not in text and k not in tables] == []
    assert all(f"`[{t}]`" in text or f"`[[{t}]]`" in text for t in tables)


def test_every_system_field_is_in_the_systems_page():
    from optimal_control import system as S

    text = (ROOT / "docs" / "systems.md").read_text(encoding="utf-8")
    classes = (S.System, S.OCP, S.Sampling, S.TrackingSettings, S.Validation, S.RLTask,
               S.ReportFigures, S.MujocoMap, S.Goal, S.ModelEdit)
    missing = [f"{cls.__name__}.{f.name}" for cls in classes for f in dataclasses.fields(cls)
               if not f.name.startswith("_") and f"`{f.name}`" not in text]
    assert not missing, f"docs/systems.md does not document {missing}"


def _python_quick_start() -> str:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Python quick start", 1)[1]
    return FENCE.search(section).group(2)


def test_the_python_quick_start_fits_and_runs_on_a_tiny_size(tmp_path):
    import rerun as rr

    code = _python_quick_start()
    assert len(code.strip().splitlines()) <= 25
    sizes = re.compile(r"^N_TRAIN, N_VALIDATION = \d+, \d+", re.M)
    assert sizes.search(code), "the quick start should set its sizes on one line"
    script = tmp_path / "quickstart.py"
    script.write_text(sizes.sub("N_TRAIN, N_VALIDATION = 24, 6", code))
    env = dict(os.environ, MUJOCO_GL="disable")
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                          text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert re.search(r"pendulum: \d+/6 succeeded", done.stdout), done.stdout
    reader = rr.chunk.RrdReader(tmp_path / "quickstart.rrd")
    entities = {c.entity_path for c in reader.store().stream()}
    assert any(e.startswith("/rollouts/") for e in entities)


@pytest.mark.parametrize("page", ["pendulum", "vehicle", "quadrotor", "rl"])
def test_each_results_page_says_what_made_it(page):
    text = (ROOT / "docs" / "results" / f"{page}.md").read_text(encoding="utf-8")
    assert "| date | commit | command | machine | wall time |" in text, page


def test_the_readme_headlines_are_the_results_pages_figures():
    """Each figure of the README's "reproduce" table appears on the results page it links."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    table = readme.split("## Reproduce the paper, and more", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in table.splitlines() if line.startswith("| ") and "](docs/" in line]
    assert len(rows) >= 4
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        page = ROOT / re.search(r"\]\((docs/results/[\w.-]+\.md)\)", cells[-1]).group(1)
        text = page.read_text(encoding="utf-8").replace(",", "")
        for number in re.findall(r"\d[\d,]*(?:\.\d+)?", cells[3]):
            assert re.search(rf"(?<![\d.]){re.escape(number.replace(',', ''))}(?![\d])", text), (
                f"README headline {number} is not on {page.name}")
