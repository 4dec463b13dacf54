import os
import subprocess
import sys

import pytest

os.environ.setdefault("MUJOCO_GL", "disable")


def run_cli(*args, env=None, timeout=600):
    """Run the installed CLI in a subprocess (as a user would); returns CompletedProcess."""
    full_env = dict(os.environ, MUJOCO_GL="disable", **(env or {}))
    return subprocess.run(
        [sys.executable, "-m", "eval.cli", *map(str, args)],
        capture_output=True, text=True, env=full_env, timeout=timeout,
    )


@pytest.fixture
def cli():
    return run_cli
