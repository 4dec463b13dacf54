"""Experiments, reports, figures and the ``trajmoe`` command line.

What a script uses (each imported when first used: the CLI imports this package, and a command
pays only for what it runs):

- ``ExperimentConfig`` (a TOML config: ``ExperimentConfig.load("pendulum")``), ``ModelSpec``;
  ``run_experiment(cfg, out)`` -> ``ExperimentResult``; ``run_config(config, out)`` in one call;
  ``reproduce_experiment(name, out)`` and ``experiment_names()``: the shipped experiments
  (``trajmoe reproduce``; the module ``eval.reproduce`` keeps that name);
- ``evaluate(source, states, tracker)`` -> ``Evaluation``: the one evaluation path, for a fitted
  estimator, an ``Oracle`` (exact solutions) or a policy;
- ``run_robustness(cfg, out)``: the robustness study of a config's ``[robustness]`` table
  (``trajmoe robustness``);
- the PPO baseline: ``reproduce_rl(out)``, ``evaluate_run(run_dir)`` (more in ``eval.rl``).
"""

from __future__ import annotations

import importlib

# name -> (module, attribute)
_LAZY = {
    "ExperimentConfig": ("eval.config", "ExperimentConfig"),
    "ModelSpec": ("eval.config", "ModelSpec"),
    "ExperimentResult": ("eval.experiment", "ExperimentResult"),
    "run_experiment": ("eval.experiment", "run_experiment"),
    "Evaluation": ("eval.evaluation", "Evaluation"),
    "Oracle": ("eval.evaluation", "Oracle"),
    "evaluate": ("eval.evaluation", "evaluate"),
    "experiment_names": ("eval.reproduce", "experiment_names"),
    "reproduce_experiment": ("eval.reproduce", "reproduce"),
    "run_config": ("eval.reproduce", "run_config"),
    "run_robustness": ("eval.robustness", "run_robustness"),
    "evaluate_run": ("eval.rl", "evaluate_run"),
    "reproduce_rl": ("eval.rl", "reproduce_rl"),
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name not in _LAZY:
        raise AttributeError(f"module 'eval' has no attribute {name!r}")
    module, attribute = _LAZY[name]
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value
    return value


def __dir__():
    return sorted({*globals(), *_LAZY})
