"""Systems (spec, registry, built-ins), OCP transcription and solving, datasets."""

from optimal_control.dataset import Dataset, load_dataset
from optimal_control.errors import PluginError, SystemDefinitionError, SystemNotFound, TrajmoeError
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
)

__all__ = [
    "OCP", "Dataset", "Goal", "MujocoMap", "PluginError", "RLTask", "Registry", "ReportFigures",
    "Sampling", "System", "SystemDefinitionError", "SystemNotFound", "TrackingSettings",
    "TrajmoeError", "Validation", "check_system", "get_system", "joint_state_map", "load_dataset",
]
