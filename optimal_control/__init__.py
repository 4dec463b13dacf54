"""Systems (spec, registry, built-ins), OCP transcription and solving, datasets."""

from optimal_control.dataset import Dataset, load_dataset
from optimal_control.errors import PluginError, SystemDefinitionError, SystemNotFound, TrajmoeError
from optimal_control.registry import Registry, check_system, get_system
from optimal_control.system import (
    OCP,
    Goal,
    MujocoMap,
    Sampling,
    System,
    Validation,
    joint_state_map,
)

__all__ = [
    "OCP", "Dataset", "Goal", "MujocoMap", "PluginError", "Registry", "Sampling", "System",
    "SystemDefinitionError", "SystemNotFound", "TrajmoeError", "Validation", "check_system",
    "get_system", "joint_state_map", "load_dataset",
]
