"""The system registry: entry points of group ``trajmoe.systems`` plus local files.

A system spec is a string, so that worker processes and Ray workers rebuild the very system a
run uses: a registered name (``pendulum``), a file (``path/to/file.py:factory``), either with
model edits in brackets (``pendulum[mass_scale=1.25]``, ``path.py:f[timestep=0.001]``:
``System.variant``'s arguments). A variant's datasets, models and rollouts carry its own
hashes, never the nominal system's.

A broken plugin never stops the others from loading: each entry records its own error, and the
error is raised only when that system is selected. Entry points are loaded lazily: ``get(name)``
imports and builds only that plugin; ``entries()`` (``trajmoe systems``) builds every one. The
process-wide ``default_registry()`` behind ``get_system`` builds each system once per process.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import re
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
        self._pending: dict[str, tuple[str, Callable]] = {}  # entry points not yet loaded
        self._files: dict[tuple, Entry] = {}
        if discover:
            for ep in sorted(metadata.entry_points(group=group), key=lambda e: e.name):
                dist = f"{ep.dist.name} {ep.dist.version}" if ep.dist else "unknown distribution"
                self._pending[ep.name] = (f"entry point {ep.value} ({dist})", ep.load)

    def _load_pending(self, name: str) -> None:
        if name in self._pending:
            source, load = self._pending.pop(name)
            self._add(name, source, load)

    def add_factory(self, name: str, factory: Callable[[], System], source: str = "code") -> Entry:
        return self._add(name, source, lambda: factory)

    def load_file(self, spec: str) -> Entry:
        """Load ``path/to/file.py:factory`` (factory defaults to ``make_system``); once per
        file version (path and modification time)."""
        path, _, attr = spec.partition(":")
        attr = attr or "make_system"
        try:
            key = (os.path.abspath(path), os.stat(path).st_mtime_ns, attr)
        except OSError:
            key = None
        if key in self._files:
            return self._store(self._files[key])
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

        entry = self._add(None, label, load)
        if key is not None:
            self._files[key] = entry
        return entry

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
        """Every entry, each plugin loaded and built (and checked) first."""
        for name in list(self._pending):
            self._load_pending(name)
        return sorted(self._entries.values(), key=lambda e: e.name)

    def names(self) -> list[str]:
        """Every known name (without loading any plugin)."""
        return sorted({*self._entries, *self._pending})

    def get(self, name: str) -> System:
        """The System called ``name`` (only its plugin is loaded); a clear TrajmoeError when
        unknown or broken."""
        self._load_pending(name)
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


@functools.cache
def default_registry() -> Registry:
    """The installed systems, discovered once per process (each built when first asked for)."""
    return Registry()


@functools.cache
def _file_registry() -> Registry:
    return Registry(discover=False)


_VARIANT = re.compile(r"^(?P<base>[^\[\]]+)\[(?P<edits>[^\[\]]*)\]$")
#: The model edits a spec may carry in brackets: ``System.variant``'s keyword arguments, in the
#: order a variant's name lists them. Each takes a positive number, except these (>= 0).
VARIANT_EDITS = ("mass_scale", "damping_scale", "armature_scale", "frictionloss", "gear_scale",
                 "force_range_scale", "friction_scale", "timestep")
_NONNEGATIVE_EDITS = ("frictionloss",)


def split_spec(spec: str) -> tuple[str, dict[str, float]]:
    """``(base spec, model edits)`` of a system spec: ``"pendulum[mass_scale=1.5]"`` ->
    ``("pendulum", {"mass_scale": 1.5})``; TrajmoeError naming a bad value (an edit the
    system does not know is refused by ``System.variant``, which knows the system's own)."""
    match = _VARIANT.match(spec.strip())
    if match is None:
        if "[" in spec or "]" in spec:
            raise TrajmoeError(f"system {spec!r}: write model edits as NAME[key=value,...], "
                               f"e.g. NAME[mass_scale=1.25] (keys: {', '.join(VARIANT_EDITS)})")
        return spec, {}
    edits = {}
    for item in filter(None, (part.strip() for part in match["edits"].split(","))):
        key, _, value = (t.strip() for t in item.partition("="))
        if not re.fullmatch(r"[A-Za-z_]\w*", key):
            raise TrajmoeError(f"system {spec!r}: {key!r} is not an edit name (keys: "
                               f"{', '.join(VARIANT_EDITS)}, or the system's own)")
        try:
            number = float(value)
        except ValueError:
            raise TrajmoeError(f"system {spec!r}: {key} needs a number, got {value!r}") from None
        if key in _NONNEGATIVE_EDITS:
            if not (np.isfinite(number) and number >= 0):
                raise TrajmoeError(f"system {spec!r}: {key} must be a finite number >= 0, "
                                   f"got {value}")
        elif key in VARIANT_EDITS and not (np.isfinite(number) and number > 0):
            raise TrajmoeError(f"system {spec!r}: {key} must be a finite positive number, "
                               f"got {value}")
        elif not np.isfinite(number):
            raise TrajmoeError(f"system {spec!r}: {key} must be a finite number, got {value}")
        edits[key] = number
    return match["base"].strip(), edits


@functools.cache
def _variant(base: str, edits: tuple[tuple[str, float], ...]) -> System:
    return get_system(base).variant(**dict(edits))


def get_system(spec: str, registry: Registry | None = None) -> System:
    """A system by registry name, or from ``path/to/file.py[:factory]``, optionally with model
    edits (``pendulum[mass_scale=1.25]``); built once per process (with the default
    registry)."""
    base, edits = split_spec(spec)
    if edits:
        if registry is not None:
            return get_system(base, registry).variant(**edits)
        return _variant(base, tuple(sorted(edits.items())))
    if spec.partition(":")[0].endswith(".py"):
        # files in their own registry: a file's system never replaces an installed one
        entry = (registry or _file_registry()).load_file(spec)
        if entry.error is not None:
            raise PluginError(f"system file {spec} is broken: {entry.error}")
        return entry.system
    return (registry or default_registry()).get(spec)
