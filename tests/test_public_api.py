"""Each package's ``__all__`` is its API for scripts: every name there resolves; ``eval`` (which
the CLI imports) stays cheap to import."""

import importlib
import subprocess
import sys

import pytest

PACKAGES = ("optimal_control", "moe", "tracking", "eval")
# modules whose names other modules import: their __all__ resolves too
MODULES = ("optimal_control.files", "tracking.gym_env", "eval.rl", "eval.rl.training",
           "eval.rl.policy")


@pytest.mark.parametrize("name", PACKAGES + MODULES)
def test_every_name_in_all_resolves(name):
    if name.startswith(("tracking.gym_env", "eval.rl")):
        pytest.importorskip("gymnasium")
    module = importlib.import_module(name)
    assert module.__doc__ and module.__all__
    assert len(set(module.__all__)) == len(module.__all__)
    for attribute in module.__all__:
        value = getattr(module, attribute)
        # a lazy name never resolves to a submodule of the same name
        assert not isinstance(value, type(sys)), f"{name}.{attribute} is a module"


def test_eval_exports_the_experiment_and_evaluation_entry_points():
    import eval
    import eval.evaluation
    import eval.experiment

    assert {"run_experiment", "ExperimentConfig", "evaluate", "Oracle", "run_config",
            "reproduce_experiment"} <= set(eval.__all__)
    assert eval.evaluate is eval.evaluation.evaluate
    assert eval.run_experiment is eval.experiment.run_experiment


def test_importing_eval_imports_none_of_its_modules():
    code = ("import sys, eval\n"
            "loaded = sorted(m for m in sys.modules if m.startswith('eval.'))\n"
            "assert not loaded, loaded\n"
            "eval.Oracle\n"
            "assert 'eval.evaluation' in sys.modules and 'eval.experiment' not in sys.modules\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
