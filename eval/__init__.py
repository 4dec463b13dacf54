"""Experiments, reports, figures and the ``trajmoe`` command line."""

