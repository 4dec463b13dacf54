"""Errors a caller can cause; all derive from ``ValueError``, so ``except ValueError`` works."""

from __future__ import annotations

from sklearn.exceptions import NotFittedError as _SklearnNotFittedError


class MoEError(ValueError):
    """Base of every error caused by a bad argument, bad data or a bad model file."""


class NotFittedError(MoEError, _SklearnNotFittedError):
    """``predict`` (or ``save``) was called before ``fit``.

    Also a scikit-learn ``NotFittedError``, so scikit-learn tooling recognises it.
    """


class ModelFileError(MoEError):
    """A saved model is missing, truncated, corrupted, or of another kind than requested."""
