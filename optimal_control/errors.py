"""Errors a user can cause. The CLI prints them as one line and exits with code 2."""

from __future__ import annotations

import difflib


class TrajmoeError(Exception):
    """Base of every error caused by user input (bad name, bad file, bad value)."""


class SystemNotFound(TrajmoeError):
    def __init__(self, name: str, known: list[str]):
        hint = difflib.get_close_matches(name, known, n=1)
        msg = f"unknown system {name!r}"
        if hint:
            msg += f"; did you mean {hint[0]!r}?"
        msg += f" (known: {', '.join(sorted(known)) or 'none'}; `trajmoe systems` lists them)"
        super().__init__(msg)


class SystemDefinitionError(TrajmoeError):
    """A System (built-in or plugin) is malformed: bad field, MJCF that fails, mismatched sizes."""


class PluginError(TrajmoeError):
    """A plugin could not be loaded (import error, factory raising, not a System)."""


class PreflightError(TrajmoeError):
    """The preflight of a long run found that even the exact solutions cannot be tracked."""
