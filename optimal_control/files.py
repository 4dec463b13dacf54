"""How trajmoe writes files: atomically (a temporary file beside the target, then a rename, so
a kill never leaves a torn file under the target's name), with the package versions that made
them.

``atomic_write_bytes`` / ``atomic_write_text`` / ``atomic_write_json`` write what is in memory;
``atomic_path`` gives a writer that wants a file name (``np.savez``, rerun's ``save``,
stable-baselines3's ``save``) a temporary one, renamed to the target when the block succeeds.
Temporary names start with ``.tmp-`` (``TMP_PREFIX``): a resumed job can remove leftovers.

Imports only the standard library: dataset workers and every package but ``moe`` (which imports
no other trajmoe package and keeps its own) use it.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
from collections.abc import Iterable, Iterator
from importlib import metadata
from typing import Any

__all__ = ["TMP_PREFIX", "atomic_path", "atomic_write_bytes", "atomic_write_json",
           "atomic_write_text", "package_versions"]

TMP_PREFIX = ".tmp-"


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` (parent directories created), synced before the rename."""
    with atomic_path(path) as tmp:
        # the umask's permissions, as a plain open() gives (mkstemp would give 0600)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int = 1,
                      sort_keys: bool = True, newline: bool = True) -> None:
    """``obj`` as JSON (``json.dumps(obj, indent=indent, sort_keys=sort_keys)``, a final newline
    unless ``newline`` is false)."""
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys)
                      + ("\n" if newline else ""))


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """A temporary path (not yet created) beside ``path`` with the same extension, for a writer
    that needs a file name; renamed to ``path`` when the block ends without an error, removed
    when it raises.

    >>> with atomic_path("cache/rollouts.npz") as tmp:  # doctest: +SKIP
    ...     np.savez(tmp, x=x)
    """
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    # the target's name last: writers that append an extension when it is missing keep it
    tmp = os.path.join(d, f"{TMP_PREFIX}{os.getpid()}-{os.urandom(4).hex()}-"
                          f"{os.path.basename(path)}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def package_versions(distributions: Iterable[str], *, python: bool = True,
                     missing: Any = None) -> dict[str, Any]:
    """``{"python": ..., distribution: version}`` of the installed distributions (their
    ``importlib.metadata`` version; ``missing`` for one that is not installed)."""
    out: dict[str, Any] = {"python": platform.python_version()} if python else {}
    for dist in distributions:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = missing
    return out
