"""MuJoCo simulation of a System, TVLQR tracking, batched rollouts, success, Rerun logging.

    tracker = tracking.Tracker(system, control_rate=50.0, settle_time=2.0)   # Q, R, Qf, ...
    res = tracker.rollout_batch(X0, Z, workers=2)       # -> RolloutResults
    res.success, res.reason, res.error, res.final_state, res.counts(), res.summary()
    one = tracker.rollout(x0, Z[0])                      # RolloutResults of length 1, recorded
    rec = tracker.rollout_batch(X0[:20], Z[:20], record=True)       # with time series
    tracking.log_rollouts("rollouts.rrd", system, rec)  # or results without series + ids=...

Reasons: ok, missed, diverged, nan, collision, invalid-reference, invalid-initial-state
(``REASONS``).
``rollout_batch(system, X0, Z, workers=2, **tracker_options)`` is the one-call form.
``random_reference`` / ``integrate_reference`` make planning-model-feasible references.
``validate_system(system)``: the physics checks of ``trajmoe validate-system``.
``perturb(system, tracker, {"mass": 1.3, "latency": 0.5})``: physics that differs from the
planner's (``tracking.perturbations``: the families of a robustness study).
The gymnasium environment (the ``rl`` extra): ``SystemEnv(system, region)``, its ``TaskSpec``,
``region_states``, ``register_envs``. A dm_control environment: ``tracking.dmc.environment``.
"""

from tracking.reference import integrate_reference, random_reference
from tracking.rollout import REASONS, RolloutResults, Tracker, default_weights, rollout_batch

# imported when first used: rerun, MuJoCo's physics checks, gymnasium
_LAZY = {
    "log_rollouts": "tracking.rerun_log",
    "validate_system": "tracking.physics_check",
    "SystemEnv": "tracking.gym_env",
    "TaskSpec": "tracking.gym_env",
    "region_states": "tracking.gym_env",
    "register_envs": "tracking.gym_env",
    "perturb": "tracking.perturbations",
}

__all__ = [
    "REASONS", "RolloutResults", "SystemEnv", "TaskSpec", "Tracker", "default_weights",
    "integrate_reference", "log_rollouts", "perturb", "random_reference", "region_states",
    "register_envs",
    "rollout_batch", "validate_system",
]


def __getattr__(name):
    if name not in _LAZY:
        raise AttributeError(f"module 'tracking' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value
