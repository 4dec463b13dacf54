"""Experiments, reports, figures and the ``trajmoe`` command line."""

from eval import _h1_shim  # noqa: F401  # shim until h1
