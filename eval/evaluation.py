"""The one evaluation path: a source of behaviour (a fitted estimator, the oracle's exact
solutions, or a policy), tracked or run in MuJoCo from a set of states, gives an ``Evaluation``.

``run_experiment``, ``trajmoe evaluate`` and the PPO comparison's MoE column all call
``evaluate``, so they share the rollout cache (an .npz per source, keyed on the tracker's
settings, the states and the source), the .rrd selection (``logged_rollouts``) and the metrics.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from optimal_control.files import atomic_path


@dataclass(frozen=True)
class Oracle:
    """The exact OCP solutions ``Z`` (n, m) of the states evaluated, as a source."""

    Z: np.ndarray


@dataclass(frozen=True)
class Planned:
    """A model's guesses polished by ``planner`` (an ``optimal_control.planner.Planner``), as
    a source: the plan of each state tracked by TVLQR and, with ``replan_every`` (seconds),
    re-solved from the MuJoCo state during the rollout (``Tracker(replanner=...)``).
    ``plans`` (n, m): the initial plans given instead of the planner's (the oracle's exact
    solutions, re-solved by a ``Planner(system, None)``)."""

    planner: object
    replan_every: float | None = None
    plans: np.ndarray | None = None

    def tracker(self, tracker):
        """``tracker``, replanning with the planner when ``replan_every`` is set."""
        if self.replan_every is None:
            return tracker
        return tracker.replace(replanner=self.planner, replan_every=self.replan_every)

    def plan(self, states: np.ndarray, progress: Callable | None = None, workers: int = 1):
        """``(Z (n, m), seconds (n,))``: the plans of ``states`` (NaN where none converged,
        polished on ``workers`` processes) and the wall time of each."""
        if self.plans is not None:
            if progress is not None:
                progress(len(states))
            return np.asarray(self.plans, dtype=float), np.zeros(len(states))
        plans = self.planner.plan_batch(states, workers=workers, progress=progress)
        return (np.array([p.z for p in plans], dtype=float),
                np.array([p.seconds for p in plans], dtype=float))

    def key(self) -> dict:
        key = {"planner": self.planner.settings(), "replan_every": self.replan_every}
        if self.plans is not None:
            key["plans"] = hashlib.sha256(np.ascontiguousarray(self.plans, float)).hexdigest()
        return key


def huber(pred: np.ndarray, target: np.ndarray, delta: float = 1.0) -> float:
    """Huber loss in raw units, averaged over dimensions and samples (the authors' metric)."""
    d = np.abs(np.asarray(pred) - np.asarray(target))
    return float(np.mean(np.where(d < delta, 0.5 * d**2, delta * (d - 0.5 * delta))))


def mse(pred: np.ndarray, target: np.ndarray) -> float:
    return float(np.mean((np.asarray(pred) - np.asarray(target)) ** 2))


@dataclass
class Evaluation:
    """The rollouts of one source from n states, with the regression metrics when the exact
    solutions were given (``validation_error``: Huber, ``mse``; on the rows they cover)."""

    rollouts: object                   # tracking.RolloutResults
    predictions: np.ndarray | None     # (n, m) trajectory vectors tracked; None for a policy
    validation_error: float | None = None
    mse: float | None = None

    @property
    def n(self) -> int:
        return len(self.rollouts)

    @property
    def n_success(self) -> int:
        return self.rollouts.n_success


def states_key(states: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(states, dtype=float).tobytes()).hexdigest()


def evaluate(source, states: np.ndarray, tracker, *, exact: np.ndarray | None = None,
             exact_mask: np.ndarray | None = None, cache: Path | None = None,
             key: dict | None = None, workers: int = 2, progress: Callable | None = None,
             task=None, planning_progress: Callable | None = None) -> Evaluation:
    """Rollouts of ``source`` from ``states`` (n, nx) in ``tracker``'s MuJoCo model.

    ``source``: an ``Oracle`` (its Z tracked by TVLQR), a fitted estimator (``predict(states)``
    tracked by TVLQR), a ``Planned`` model (its plans tracked, perhaps re-solved) or a policy
    (``policy(obs, u_lower, u_upper) -> controls``, run on ``task``, the system's RL task,
    through the same batched loop). ``exact`` (n, m) with ``exact_mask`` (the converged rows):
    the metrics of the predictions against it. ``cache``: an .npz reused when computed with the
    same tracker settings, states and ``key`` (which must identify the source; a ``Planned``
    source adds its planner's settings), and for a ``Planned`` source the plans are read back
    from it. ``progress(k)``: k rollouts done so far; ``planning_progress(k)``: k states
    planned.
    """
    planned = isinstance(source, Planned)
    if planned:
        tracker = source.tracker(tracker)
        key = {**(key or {}), **source.key()}
        Z = None
    elif isinstance(source, Oracle):
        Z = np.asarray(source.Z, dtype=float)
    elif hasattr(source, "predict"):
        Z = np.asarray(source.predict(states), dtype=float)
    else:
        Z = None

    def run():
        if planned:
            Zp, seconds = source.plan(states, progress=planning_progress, workers=workers)
            res = tracker.rollout_batch(states, Zp, workers=workers, progress=progress)
            # the initial plan's time, then the re-solves'
            res.plan_seconds = seconds + (0.0 if res.plan_seconds is None else res.plan_seconds)
            if res.replans is None:
                res.replans = np.zeros(len(res), dtype=np.int64)
            return res
        if Z is None:
            return tracker.rollout_policy(source, states, task, workers=workers,
                                          progress=progress)
        return tracker.rollout_batch(states, Z, workers=workers, progress=progress)

    if cache is None:
        res = run()
    else:
        # success flags are stored: a changed tolerance must not reuse them
        full_key = {"tracker": tracker.settings(), "states": states_key(states),
                    "success_tolerance": tracker.system.success_tolerance, **(key or {})}
        res = load_rollouts(cache, full_key)
        if res is None:
            res = run()
            save_rollouts(cache, res, full_key)
    if planned:
        Z = res.Z
    out = Evaluation(res, Z)
    if exact is not None and Z is not None:
        m = np.isfinite(Z).all(axis=1)  # a planner's plan is NaN where none converged
        m &= True if exact_mask is None else exact_mask
        out.validation_error = huber(Z[m], exact[m])
        out.mse = mse(Z[m], exact[m])
    return out


# -- the rollout cache -----------------------------------------------------------------------
_RESULT_ARRAYS = ("final_state", "error", "success", "reason", "steps", "horizon", "x0", "Z",
                  "tf", "returns", "replans", "plan_seconds")


def save_rollouts(path: Path, res, key: dict) -> None:
    arrays = {k: np.asarray(getattr(res, k)) for k in _RESULT_ARRAYS
              if getattr(res, k, None) is not None}
    meta = json.dumps({"key": key, "system_name": res.system_name,
                       "control_period": res.control_period, "settings": res.settings})
    # through a file object: np.savez would append ".npz" to a file name without it
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays, meta=np.asarray(meta))


def load_rollouts(path: Path, key: dict):
    """Cached RolloutResults at ``path`` if computed with ``key``, else None."""
    from tracking import RolloutResults

    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            if meta["key"] != json.loads(json.dumps(key)):
                return None
            arrays = {k: f[k] for k in _RESULT_ARRAYS if k in f.files}
    except (OSError, ValueError, KeyError):
        return None  # unreadable cache: recompute
    return RolloutResults(system_name=meta["system_name"], control_period=meta["control_period"],
                          settings=meta["settings"], **arrays)


# -- what goes into an .rrd --------------------------------------------------------------------
def logged_rollouts(results: dict, *, failures: int, successes: int, seed: int,
                    trackers: dict | None = None, workers: int = 2):
    """(RolloutResults, labels) of every failure (a seeded sample of ``failures`` when more)
    and a seeded sample of ``successes`` per source, labelled ``<source>/<index>_<reason>``;
    None when nothing is selected. With ``trackers`` (per source), the selection is
    re-simulated with its source's tracker and recorded (a replanning source's rollouts
    replay only with its replanner)."""
    from tracking import RolloutResults

    rng = np.random.default_rng(seed)
    parts, labels = [], []
    for name, res in results.items():
        fail = np.flatnonzero(~res.success)
        if len(fail) > failures:
            fail = rng.choice(fail, size=failures, replace=False)
        ok = np.flatnonzero(res.success)
        ok = rng.choice(ok, size=min(successes, len(ok)), replace=False) if len(ok) else ok
        idx = np.sort(np.concatenate([fail, ok]))
        part = res.select(idx)
        if trackers is not None and len(idx):
            part = trackers[name].rollout_batch(part.x0, part.Z, workers=workers, record=True)
        if len(idx):
            parts.append(part)
        labels += [f"{name}/{i:04d}_{res.reason[i]}" for i in idx]
    if not labels:
        return None
    return RolloutResults.concatenate(parts), labels
