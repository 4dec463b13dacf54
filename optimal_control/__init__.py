"""Systems (spec, registry, built-ins), OCP transcription and solving, datasets.

What a script uses:

- the System spec (``System``, ``OCP``, ``Goal``, ``Sampling``, ``MujocoMap``,
  ``joint_state_map``, ``TrackingSettings``, ``Validation``, ``RLTask``, ``ReportFigures``) and
  ``wrap_angle``;
- the registry: ``get_system(name or "path/to/file.py:factory")``, ``Registry``,
  ``check_system``;
- one OCP: ``Transcription(system).solve_cold(x0, goal, guess)`` -> ``SolveResult``;
- datasets: ``generate_dataset(system, out, split=..., n=..., settings=GeneratorSettings(...))``
  (``trajmoe generate``; the module
  ``optimal_control.generate`` keeps that name), ``load_dataset(out)`` -> ``Dataset``;
- errors: ``TrajmoeError`` and its kinds.

Writing files atomically (``atomic_write_json``, ...) is in ``optimal_control.files``.
"""

from optimal_control.dataset import Dataset, DatasetError, load_dataset
from optimal_control.errors import PluginError, SystemDefinitionError, SystemNotFound, TrajmoeError
from optimal_control.generate import GeneratorSettings
from optimal_control.generate import generate as generate_dataset
from optimal_control.ocp import SolveResult, Transcription
from optimal_control.registry import Registry, check_system, get_system
from optimal_control.system import (
    OCP,
    Goal,
    MujocoMap,
    ReportFigures,
    RLTask,
    Sampling,
    System,
    TrackingSettings,
    Validation,
    joint_state_map,
    wrap_angle,
)

__all__ = [
    "OCP", "Dataset", "DatasetError", "GeneratorSettings", "Goal", "MujocoMap", "PluginError",
    "RLTask", "Registry",
    "ReportFigures", "Sampling", "SolveResult", "System", "SystemDefinitionError",
    "SystemNotFound", "TrackingSettings", "TrajmoeError", "Transcription", "Validation",
    "check_system", "generate_dataset", "get_system", "joint_state_map", "load_dataset",
    "wrap_angle",
]
