"""Flag types and output checks shared by the command modules (errors name the flag)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from optimal_control.errors import TrajmoeError


def _number(kind, test, what):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not test(value):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return value

    parse.__name__ = what
    return parse


positive_int = _number(int, lambda v: v >= 1, "a positive integer")
seed = _number(int, lambda v: 0 <= v < 2**32, "an integer in [0, 2**32)")
positive_float = _number(float, lambda v: v > 0, "a positive number")
nonnegative_float = _number(float, lambda v: v >= 0, "a number >= 0")
nonnegative_int = _number(int, lambda v: v >= 0, "an integer >= 0")


def float_list(text: str) -> float | tuple[float, ...]:
    """Comma-separated numbers >= 0 (``0.01`` or ``0.01,0.05``)."""
    values = tuple(nonnegative_float(t) for t in text.split(","))
    return values[0] if len(values) == 1 else values


def class_list(text: str) -> tuple[int, ...]:
    """Comma-separated expert classes (numbers >= 0), or "none" for no class."""
    if text.strip().lower() == "none":
        return ()
    try:
        classes = tuple(int(c) for c in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated class numbers or none, got {text!r}") from None
    if any(c < 0 for c in classes):
        raise argparse.ArgumentTypeError(f"class numbers are >= 0, got {text!r}")
    return classes


def writable_dir(path: Path | str, flag: str) -> Path:
    """Create ``path`` (a directory) before any work, or a TrajmoeError naming ``flag``."""
    path = Path(path)
    if str(path) == "":
        raise TrajmoeError(f"{flag} must not be empty")
    if path.exists() and not path.is_dir():
        raise TrajmoeError(f"{flag} {path} is a file; pass a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TrajmoeError(f"cannot create {flag} {path}: {exc.strerror}; choose a writable "
                           "directory") from None
    if not os.access(path, os.W_OK):
        raise TrajmoeError(f"{flag} {path} is not writable")
    return path


def writable_file(path: Path, flag: str) -> Path:
    """Check that ``path`` can be created (its directory is made), before any work."""
    if path.is_dir():
        raise TrajmoeError(f"{flag} {path} is a directory; pass a file name")
    writable_dir(path.parent if str(path.parent) else Path("."), f"the directory of {flag}")
    return path
