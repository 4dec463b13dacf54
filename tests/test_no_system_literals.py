"""No framework code names a system or a state: what a system needs lives in the System
(``optimal_control/systems/``, plugins, the configs and the tests may name them).

Checked on the syntax tree: every string constant that is not a docstring (f-string parts
included). A system name may not appear in one as a word (any case: "trajmoe/Vehicle-v0" too); a
state name may not be one (``"v"``, ``"theta"``). Docstrings and comments may name them."""

import ast
import os
import re

import pytest

from optimal_control.registry import Registry

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHECKED = {"optimal_control": ["optimal_control/systems"], "tracking": [], "moe": [],
           "eval": ["eval/configs"]}
#: (file, string) pairs that are not a state's name: CasADi's NLP keys {"x", "p", "f", "g"}
#: and FATROP's stage variables
ALLOWED = {("optimal_control/ocp.py", "x"), ("optimal_control/fatrop.py", "x")}


def _names():
    systems = [e.system for e in Registry().entries() if e.healthy]
    names = {s.name for s in systems}
    assert {"pendulum", "vehicle", "cartpole"} <= names  # the test cannot pass for want of names
    return names, {n for s in systems for n in s.state_names}


def _docstrings(tree) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                ids.add(id(body[0].value))
    return ids


def literals(package: str, system_names, state_names) -> list[str]:
    word = re.compile(r"\b(" + "|".join(map(re.escape, sorted(system_names))) + r")\b", re.I)
    found = []
    excluded = CHECKED[package]
    for dirpath, _, files in os.walk(os.path.join(ROOT, package)):
        rel_dir = os.path.relpath(dirpath, ROOT)
        if any(rel_dir == e or rel_dir.startswith(e + os.sep) for e in excluded):
            continue
        for fname in sorted(files):
            if not fname.endswith(".py"):
                continue
            path = os.path.join(dirpath, fname)
            with open(path, encoding="utf-8") as fh:
                tree = ast.parse(fh.read(), path)
            docs = _docstrings(tree)
            rel = os.path.relpath(path, ROOT)
            for node in ast.walk(tree):
                if (isinstance(node, ast.Constant) and isinstance(node.value, str)
                        and id(node) not in docs and (rel, node.value) not in ALLOWED
                        and (word.search(node.value) or node.value in state_names)):
                    found.append(f"{rel}:{node.lineno}: {node.value!r}")
    return found


@pytest.mark.parametrize("package", ["optimal_control", "tracking", "moe", "eval"])
def test_framework_names_no_system_or_state(package):
    systems, states = _names()
    assert literals(package, systems, states) == []


def test_the_check_finds_a_literal(tmp_path, monkeypatch):
    """The check itself: a system name in a string and a state name as a string are found,
    the same words in a docstring are not."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "m.py").write_text('"""About the vehicle."""\n'
                              'def f(s):\n    """Uses theta."""\n'
                              '    return s.state_names.index("theta"), f"trajmoe/Vehicle-v0"\n')
    monkeypatch.setattr(f"{__name__}.ROOT", str(tmp_path))
    monkeypatch.setitem(CHECKED, "pkg", [])
    found = literals("pkg", {"vehicle"}, {"theta"})
    assert [f.split(": ", 1)[1] for f in found] == ["'theta'", "'trajmoe/Vehicle-v0'"]
