"""The system registry: entry points of group ``trajmoe.systems`` plus local files.

A broken plugin never stops the others from loading: each entry records its own error, and the
error is raised only when that system is selected.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata

import numpy as np

from optimal_control.errors import PluginError, SystemDefinitionError, SystemNotFound, TrajmoeError
from optimal_control.system import System

GROUP = "trajmoe.systems"


@dataclass
class Entry:
    """One registered system: where it came from, and either the System or why it failed."""

    name: str
    source: str
    system: System | None = None
    error: str | None = None

    @property
    def healthy(self) -> bool:
        return self.error is None


def check_system(system: System) -> None:
    """Check a System against its MJCF: compiles, and every size the spec declares agrees.

    Raises SystemDefinitionError naming the system and the mismatch.
    """
    model = system.model()
    name = system.name
    x = np.zeros(system.nx)
    u = np.zeros(system.nu)
    try:
        qpos, qvel = system.mujoco.to_mujoco(x, u)
        ctrl = np.asarray(system.mujoco.ctrl(x, u))
        back = np.asarray(system.mujoco.from_mujoco(np.asarray(qpos), np.asarray(qvel)))
    except Exception as exc:  # a plugin's own code: report, never crash the listing
        raise SystemDefinitionError(
            f"system {name!r}: the MuJoCo map raised {type(exc).__name__}: {exc}"
        ) from None
    for what, got, want in (
        ("qpos", np.shape(qpos)[-1:], (model.nq,)),
        ("qvel", np.shape(qvel)[-1:], (model.nv,)),
        ("ctrl", ctrl.shape[-1:], (model.nu,)),
        ("state", back.shape[-1:], (system.nx,)),
    ):
        if got != want:
            raise SystemDefinitionError(
                f"system {name!r}: MJCF dimensions disagree with the spec: the map gives {what} "
                f"of size {got[0] if got else 0}, the model has {want[0]}"
            )
    if model.nu < 1:
        raise SystemDefinitionError(f"system {name!r}: the MJCF has no actuators")
    try:
        system.dynamics_function()
    except SystemDefinitionError:
        raise
    except Exception as exc:
        raise SystemDefinitionError(
            f"system {name!r}: dynamics(x, u) raised {type(exc).__name__}: {exc}"
        ) from None


class Registry:
    """Systems by name. ``Registry()`` discovers the installed entry points; tests can build an
    empty one (``Registry(discover=False)``) and add factories by hand."""

    def __init__(self, *, discover: bool = True, group: str = GROUP):
        self._entries: dict[str, Entry] = {}
        if discover:
            for ep in sorted(metadata.entry_points(group=group), key=lambda e: e.name):
                dist = f"{ep.dist.name} {ep.dist.version}" if ep.dist else "unknown distribution"
                self._add(ep.name, f"entry point {ep.value} ({dist})", ep.load)

    def add_factory(self, name: str, factory: Callable[[], System], source: str = "code") -> Entry:
        return self._add(name, source, lambda: factory)

    def load_file(self, spec: str) -> Entry:
        """Load ``path/to/file.py:factory`` (factory defaults to ``make_system``)."""
        path, _, attr = spec.partition(":")
        attr = attr or "make_system"
        label = f"file {spec}"

        def load():
            if not os.path.isfile(path):
                raise FileNotFoundError(f"no such file {path!r}")
            digest = hashlib.sha1(os.path.abspath(path).encode()).hexdigest()[:10]
            modname = f"trajmoe_plugin_{digest}"
            mspec = importlib.util.spec_from_file_location(modname, path)
            module = importlib.util.module_from_spec(mspec)
            sys.modules[modname] = module
            mspec.loader.exec_module(module)
            if not hasattr(module, attr):
                raise AttributeError(f"{path} has no attribute {attr!r}")
            return getattr(module, attr)

        return self._add(None, label, load)

    def _add(self, name: str | None, source: str, load_factory) -> Entry:
        label = name or source
        try:
            factory = load_factory()
        except Exception as exc:
            return self._store(Entry(label, source, error=f"import failed: {_reason(exc)}"))
        try:
            system = factory()
        except Exception as exc:
            return self._store(Entry(label, source, error=f"factory raised {_reason(exc)}"))
        if not isinstance(system, System):
            return self._store(Entry(
                label, source,
                error=f"factory returned {type(system).__name__}, not a trajmoe System",
            ))
        if name is not None and system.name != name:
            return self._store(Entry(
                label, source,
                error=f"entry point {name!r} returned a system named {system.name!r}",
            ))
        try:
            check_system(system)
        except TrajmoeError as exc:
            return self._store(Entry(system.name, source, system=None, error=str(exc)))
        return self._store(Entry(system.name, source, system=system))

    def _store(self, entry: Entry) -> Entry:
        self._entries[entry.name] = entry
        return entry

    def entries(self) -> list[Entry]:
        return sorted(self._entries.values(), key=lambda e: e.name)

    def names(self) -> list[str]:
        return sorted(self._entries)

    def get(self, name: str) -> System:
        """The System called ``name``; a clear TrajmoeError when unknown or broken."""
        if name not in self._entries:
            raise SystemNotFound(name, self.names())
        entry = self._entries[name]
        if entry.error is not None:
            raise PluginError(f"system {name!r} ({entry.source}) is broken: {entry.error}")
        return entry.system


def _reason(exc: BaseException) -> str:
    if isinstance(exc, SystemDefinitionError):
        return str(exc)
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def get_system(spec: str, registry: Registry | None = None) -> System:
    """A system by registry name, or from ``path/to/file.py[:factory]``."""
    if spec.partition(":")[0].endswith(".py"):
        entry = (registry or Registry(discover=False)).load_file(spec)
        if entry.error is not None:
            raise PluginError(f"system file {spec} is broken: {entry.error}")
        return entry.system
    return (registry or Registry()).get(spec)
