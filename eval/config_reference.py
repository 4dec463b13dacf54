"""The reference of every experiment-config key, generated from the config schema.

``docs/configs.md`` is this module's output (``python -m eval.config_reference`` rewrites it; a
test fails when it is stale), so the page cannot drift from what ``trajmoe run`` accepts: the
keys are the dataclasses' fields and the estimators' parameters, their meanings the "Args:"
sections of the docstrings that the code keeps.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import sys
from pathlib import Path

from eval import config as C

PAGE = Path(__file__).resolve().parent.parent / "docs" / "configs.md"
_ARG = re.compile(r"^(\w+(?:, \w+)*): (.*)$")


def docstring_args(obj) -> dict[str, str]:
    """``name -> meaning`` from the "Args:" section of ``obj``'s docstring (Google style;
    ``a, b: text`` documents both)."""
    doc = inspect.cleandoc(obj.__doc__ or "")
    out, names, inside, indent = {}, [], False, None
    for line in doc.splitlines():
        if re.fullmatch(r"Args( \(.*\))?:", line.strip()):  # "Args (note):" too
            inside = True
            continue
        if not inside:
            continue
        if line.strip() and not line.startswith(" "):  # the next section
            break
        stripped = line.strip()
        if not stripped:
            continue
        depth = len(line) - len(line.lstrip())
        match = _ARG.match(stripped)
        if match and (indent is None or depth == indent):
            indent = depth
            names = match.group(1).split(", ")
            for name in names:
                out[name] = match.group(2)
        elif names:
            for name in names:
                out[name] += " " + stripped
    return out


def _default(field: dataclasses.Field):
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return dataclasses.MISSING


def _toml(value) -> str:
    if value is dataclasses.MISSING:
        return "required"
    if value is None:
        return "—"
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, tuple | list):
        return "`[" + ", ".join(_toml(v).strip("`") for v in value) + "]`"
    if isinstance(value, dict):
        return "`{}`" if not value else f"`{value}`"
    return f"`{value}`"


def _md(text: str) -> str:
    """reStructuredText of the docstrings as Markdown (``x`` and :role:`~a.x` -> `x`)."""
    text = re.sub(r":\w+:`~?([\w.]+)`", lambda m: f"`{m.group(1).rsplit('.', 1)[-1]}`", text)
    return text.replace("``", "`")


def _cell(text: str) -> str:
    return _md(text).replace("|", "\\|")


def _rows(keys, docs: dict[str, str], defaults: dict) -> list[str]:
    lines = ["| key | default | meaning |", "|---|---|---|"]
    for key in keys:
        lines.append(f"| `{key}` | {_toml(defaults.get(key, dataclasses.MISSING))} | "
                     f"{_cell(docs[key])} |")
    return lines


def _section(cls, heading: str, skip=()) -> list[str]:
    docs = docstring_args(cls)
    fields = [f for f in dataclasses.fields(cls) if f.name not in skip]
    summary = inspect.cleandoc(cls.__doc__ or "").split("\n\n")[0].replace("\n", " ")
    summary = re.sub(r"^\[\[?[\w.]+\]\]?: ", "", _md(summary))  # the heading names the table
    summary = summary[:1].upper() + summary[1:]
    return [f"## {heading}", "", summary, "",
            *_rows([f.name for f in fields], docs, {f.name: _default(f) for f in fields}), ""]


def missing_docs() -> list[str]:
    """Config keys without a meaning in the docstrings (the test asks for none)."""
    from moe import SNN, MoE
    from optimal_control.system import TrackingSettings
    from tracking import Tracker

    missing = []
    for cls in (C.ExperimentConfig, C.DataSettings, C.RerunSettings, C.ReportSettings,
                C.RLSettings, C.RobustnessSettings, C.PlannerSpec):
        docs = docstring_args(cls)
        missing += [f"{cls.__name__}.{f.name}" for f in dataclasses.fields(cls)
                    if f.name != "source" and f.name not in docs]
    tracker = docstring_args(Tracker)
    missing += [f"TrackingSettings.{f.name}" for f in dataclasses.fields(TrackingSettings)
                if f.name not in tracker]
    for est in (SNN, MoE):
        docs = docstring_args(est)
        missing += [f"{est.__name__}.{k}" for k in C.estimator_params(est.__name__.lower())
                    if k not in docs]
    return missing


def _families() -> list[str]:
    """The perturbation families (``tracking.perturbations.FAMILIES``) as a table."""
    from tracking.perturbations import FAMILIES

    def rng(pair):
        return "none: give one" if pair is None else f"`[{pair[0]:g}, {pair[1]:g}]`"

    lines = ["### Perturbation families", "",
             "A model edit changes the MJCF that MuJoCo runs (`System.variant`); an effect is "
             "the tracker's (`tracking.Tracker`). The controller plans with the nominal model "
             "in both.", "",
             "| family | kind | perturbs | unit | nominal | in_range | extreme |",
             "|---|---|---|---|---|---|---|"]
    for f in FAMILIES.values():
        lines.append(f"| `{f.name}` | {f.kind} | {_cell(f.description)} | {f.unit} | "
                     f"`{f.nominal:g}` | {rng(f.in_range)} | {rng(f.extreme)} |")
    return [*lines, ""]


def reference() -> str:
    """The Markdown of ``docs/configs.md``."""
    from moe import SNN, MoE
    from optimal_control.system import TrackingSettings
    from tracking import Tracker

    top = C.ExperimentConfig
    top_docs = docstring_args(top)
    scalars = [f for f in dataclasses.fields(top) if f.name in ("system", "seed", "workers")]
    lines = [
        "# Experiment configs: every key",
        "",
        "<!-- Generated by `python -m eval.config_reference` from the config schema "
        "(eval/config.py, the estimators' and the tracker's docstrings); do not edit. -->",
        "",
        "An experiment config is a TOML file that `trajmoe run FILE.toml` runs "
        "(`eval/configs/*.toml` are the shipped ones, run by `trajmoe reproduce NAME`). Every "
        "table is optional except `system` and at least one `[[models]]` row. An unknown key "
        "anywhere is an error naming the key, the file and the nearest valid key; "
        "`--workers` on the command line replaces `workers`. The smallest config (`SYSTEM`: "
        "a name that `trajmoe systems` lists):",
        "",
        "```toml",
        'system = "SYSTEM"',
        "[data]",
        "validation_n = 200",
        "[[models]]",
        'id = "snn"',
        'model = "snn"',
        "[[models]]",
        'id = "moe-custom"',
        'model = "moe"',
        'clustering = "custom"',
        "```",
        "",
        "## Top level",
        "",
        *_rows([f.name for f in scalars], top_docs, {f.name: _default(f) for f in scalars}),
        "",
        *_section(C.DataSettings, "`[data]`"),
    ]
    tracker_docs = docstring_args(Tracker)
    fields = dataclasses.fields(TrackingSettings)
    lines += ["## `[tracking]`", "",
              "Values over the system's own `TrackingSettings` (the defaults below are the "
              "framework's; a system may set others). The TVLQR tracker is "
              "`tracking.Tracker`.", "",
              *_rows([f.name for f in fields], tracker_docs, {f.name: _default(f)
                                                             for f in fields}), ""]
    lines += _section(C.RerunSettings, "`[rerun]`")
    lines += _section(C.ReportSettings, "`[report]`")
    lines += _section(C.RLSettings, "`[rl]`")
    lines += _section(C.RobustnessSettings, "`[robustness]`")
    lines += _families()
    lines += ["## `[[models]]`: one row of the table each", "",
              "Keys of the experiment, then any parameter of the row's estimator. "
              "`[defaults.snn]` and `[defaults.moe]` take the estimator parameters shared by "
              "the rows of that kind; a row's own value wins.", "",
              "| key | for | meaning |", "|---|---|---|",
              "| `id` | every row | Name of the row (unique): its model directory, rollouts "
              "and line in the table. |",
              '| `model` | every row | `"snn"` or `"moe"`. |',
              "| `paper` | every row | The paper's figures for this row, shown beside ours: "
              f"{', '.join(f'`{k}`' for k in C.PAPER_KEYS)} (the states they were counted "
              "on). |",
              "| `authors_code` | every row | The authors' code's published figures: "
              f"{', '.join(f'`{k}`' for k in C.AUTHORS_CODE_KEYS)}. |",
              "| `labels` | `moe`, clustering `custom` | The system labeling the experts are "
              "trained on (`System.labelings`); default `\"expert\"`, the goal each solution "
              "reaches. |",
              "| `k` | `moe` | Number of experts (clusters); default the number of classes of "
              "the labels, else the system's `n_experts`. |", ""]
    for est in (SNN, MoE):
        kind = est.__name__.lower()
        params = est().get_params()
        keys = C.estimator_params(kind)
        lines += [f"### `{kind}` estimator parameters (`moe.{est.__name__}`)", "",
                  *_rows(keys, docstring_args(est), params), ""]
    lines += _section(C.PlannerSpec, "`[[planners]]`: a model's guesses polished, perhaps "
                      "re-solved")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    """Rewrite docs/configs.md (``--check``: exit 1 when it is stale instead)."""
    argv = sys.argv[1:] if argv is None else argv
    text = reference()
    if "--check" in argv:
        fresh = PAGE.is_file() and PAGE.read_text(encoding="utf-8") == text
        print(f"{PAGE}: {'up to date' if fresh else 'stale: run python -m eval.config_reference'}")
        return 0 if fresh else 1
    PAGE.parent.mkdir(parents=True, exist_ok=True)
    PAGE.write_text(text, encoding="utf-8")
    print(f"wrote {PAGE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
