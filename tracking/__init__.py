"""MuJoCo simulation of a System, TVLQR tracking, batched rollouts, success, Rerun logging.

    tracker = tracking.Tracker(system, control_rate=50.0, settle_time=2.0)   # Q, R, Qf, ...
    res = tracker.rollout_batch(X0, Z, workers=2)       # -> RolloutResults
    res.success, res.reason, res.error, res.final_state, res.counts(), res.summary()
    one = tracker.rollout(x0, Z[0])                      # RolloutResults of length 1, recorded
    rec = tracker.rollout_batch(X0[:20], Z[:20], record=True)       # with time series
    tracking.log_rollouts("rollouts.rrd", system, rec)  # or results without series + ids=...

Reasons: ok, missed, diverged, nan, invalid-reference, invalid-initial-state (``REASONS``).
``rollout_batch(system, X0, Z, workers=2, **tracker_options)`` is the one-call form.
``random_reference`` / ``integrate_reference`` make planning-model-feasible references.
"""

from tracking.reference import integrate_reference, random_reference
from tracking.rollout import REASONS, RolloutResults, Tracker, default_weights, rollout_batch

__all__ = [
    "REASONS", "RolloutResults", "Tracker", "default_weights", "integrate_reference",
    "log_rollouts", "random_reference", "rollout_batch",
]


def __getattr__(name):
    if name == "log_rollouts":  # rerun is imported only when logging
        from tracking.rerun_log import log_rollouts

        return log_rollouts
    raise AttributeError(f"module 'tracking' has no attribute {name!r}")
