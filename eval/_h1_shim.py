"""# shim until h1: the System additions of INTERFACE.md (issue 11), for eval to code against
before h1's branch lands. Adds exactly the interface's names to ``optimal_control.system``
(``RLTask``, ``ReportFigures``, ``TrackingSettings``) and to ``System`` (``labelings``,
``labeling_names``, ``labels(Z, labeling)``, ``rl_task``, ``figures``, ``tracking``) when they
are missing. The lead deletes this file and its import in ``eval/__init__.py`` at the merge.
"""
# shim until h1 (the whole file)

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

import optimal_control.system as _system_module
from optimal_control.errors import TrajmoeError
from optimal_control.system import System


@dataclass(frozen=True)
class RLTask:  # shim until h1
    state_weights: tuple[float, ...]
    control_weights: tuple[float, ...]
    regions: Mapping[str, tuple[tuple[float, ...], tuple[float, ...]]] = field(
        default_factory=dict)
    env_id: str | None = None
    control_dt: float = 0.1
    max_steps: int = 100
    goal_radius: float = 0.1


@dataclass(frozen=True)
class ReportFigures:  # shim until h1
    plane: tuple[int, int] = (0, 1)
    final_state: int | None = None
    final_scale: float = 1.0
    final_label: str = ""


@dataclass(frozen=True)
class TrackingSettings:  # shim until h1
    control_rate: float = 50.0
    settle_time: float = 2.0


def _renumber_keep_tiny(base: np.ndarray, split: np.ndarray) -> np.ndarray:
    counts = np.bincount(split)
    labels = np.where(counts[split] >= 2, split, base * 2)
    return np.unique(labels, return_inverse=True)[1].astype(np.int64)


def _expert_plus_cusp(system, Z):  # shim until h1 (moves into systems/vehicle.py)
    from optimal_control.solve import direction_and_cusp

    base = np.asarray(system.expert_labels(system, Z), dtype=np.int64)
    _, cusp = direction_and_cusp(system, Z)
    return _renumber_keep_tiny(base, base * 2 + cusp.astype(np.int64))


def _labelings(self) -> Mapping:
    return {"expert+cusp": _expert_plus_cusp} if "v" in self.state_names else {}


def _labeling_names(self) -> tuple[str, ...]:
    return ("expert", *self.labelings)


def _labels(self, Z, labeling: str = "expert"):
    Z = np.atleast_2d(Z)
    if labeling == "expert":  # not renumbered here: the dataset's loader calls this too
        return np.asarray(self.expert_labels(self, Z), dtype=np.int64)
    if labeling not in self.labelings:
        raise TrajmoeError(f"system {self.name!r} has no labeling {labeling!r} (known: "
                           f"{', '.join(self.labeling_names)})")
    return np.asarray(self.labelings[labeling](self, Z), dtype=np.int64)


def _figures(self):
    if self.name == "pendulum":
        return ReportFigures(final_state=0, final_scale=math.pi, final_label="θf / π")
    return None


def _rl_task(self):
    return None


if not hasattr(System, "labeling_names"):
    for _name, _value in (("RLTask", RLTask), ("ReportFigures", ReportFigures),
                          ("TrackingSettings", TrackingSettings)):
        setattr(_system_module, _name, _value)
    System.labelings = property(_labelings)
    System.labeling_names = property(_labeling_names)
    System.labels = _labels
    System.figures = property(_figures)
    System.rl_task = property(_rl_task)
    System.tracking = property(lambda self: TrackingSettings())
