"""Exact references for the tracking tests, from the project's own OCP transcription."""

from functools import cache

from optimal_control.ocp import Transcription


@cache
def _transcription(system):
    return Transcription(system)


def solve_ocp(system, x0, goal_index, guess=None):
    """One cold solve of the system's OCP from x0 toward goal ``goal_index``; Z (m,) or None."""
    r = _transcription(system).solve_cold(x0, goal_index, guess or system.ocp.guesses[0])
    return r.z if r.converged else None
