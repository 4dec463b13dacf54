"""Trained PPO runs as batched policies, their rollouts (through ``tracking``'s one batched
MuJoCo loop, the same that tracks trajectories) and their evaluation (``eval.evaluation``)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from eval.rl.training import (
    corruption_is_an_error,
    latest_checkpoint,
    read_run_json,
    require_rl,
    write_run_json,
)
from optimal_control.errors import TrajmoeError

__all__ = ["Policy", "evaluate_run", "rollout_policy"]


class Policy:
    """A trained run as a deterministic batched policy: OCP-state observations -> controls."""

    def __init__(self, run_dir: str | os.PathLike):
        require_rl()
        from stable_baselines3 import PPO
        from stable_baselines3.common.vec_env import VecNormalize

        run = Path(run_dir)
        cfg_path = run / "config.json"
        if not cfg_path.exists():
            raise TrajmoeError(f"{run} is not a PPO run directory (no config.json); train one "
                               "with `trajmoe ppo train`")
        self.config = read_run_json(cfg_path)
        if (run / "model.zip").exists() and (run / "vecnormalize.pkl").exists():
            zip_path, pkl_path = run / "model.zip", run / "vecnormalize.pkl"
            self.timesteps = int(self.config.get("timesteps", 0))
        else:
            ck = latest_checkpoint(run)
            if ck is None:
                raise TrajmoeError(f"{run} has no model yet (no final model, no checkpoint)")
            self.timesteps, zip_path, pkl_path = ck
        import pickle

        with corruption_is_an_error(zip_path):
            self.model = PPO.load(zip_path, device="cpu")
            with open(pkl_path, "rb") as fh:
                vn = pickle.load(fh)     # a VecNormalize without its venv: only the statistics
        self._norm: VecNormalize = vn
        self._norm.training = False
        self.system_name = self.config["system"]
        self.region = self.config["region"]

    def __call__(self, obs: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        o = self._norm.normalize_obs(np.asarray(obs, np.float32))
        a, _ = self.model.predict(o, deterministic=True)
        a = np.clip(np.asarray(a, float), -1.0, 1.0)
        return lower + (a + 1.0) * 0.5 * (upper - lower)


def rollout_policy(policy, X0: np.ndarray, *, system, nthread: int = 1, task=None):
    """Episodes of the system's gym task from each x0 (n, nx), batched: the policy through
    ``eval.evaluation.evaluate`` in a Tracker of the system (``Tracker.rollout_policy``, the
    shared loop).

    ``policy(obs (n, d), u_lower, u_upper) -> controls (n, nu)``; returns RolloutResults with
    ``returns`` and ``reached``. ``system``: a System or a registered name.
    """
    from eval.evaluation import evaluate
    from tracking import Tracker
    from tracking.gym_env import TaskSpec, as_system

    sysm = as_system(system)
    task = task or TaskSpec.make(sysm)
    X0 = np.atleast_2d(np.asarray(X0, float))
    return evaluate(policy, X0, Tracker(sysm), task=task, workers=nthread).rollouts


def evaluate_run(run_dir: str | os.PathLike, *, n: int | None = None, seed: int = 0,
                 nthread: int = 1, states: np.ndarray | None = None, write: bool = True) -> dict:
    """Success of a trained PPO run (its directory) on its region's evaluation states (the RL
    config's ``eval_n``; ``tracking.gym_env.region_states``: the MoE's validation states on the
    full box); the report dict, also written to ``evaluation.json`` unless ``write`` is false.
    (``eval.evaluation.evaluate`` is the general evaluation of any source.)"""
    from eval.rl.settings import default_config
    from tracking.gym_env import region_states

    pol = Policy(run_dir)
    region = pol.region
    settings = default_config()
    if states is None:
        n = settings.n_eval(region) if n is None else int(n)
        if n < 1:
            raise TrajmoeError("--n must be a positive integer")
        states = region_states(pol.system_name, region, n, seed=seed)
    t0 = time.perf_counter()
    res = rollout_policy(pol, states, system=pol.system_name, nthread=nthread)
    wall = time.perf_counter() - t0
    k, total = int(res.success.sum()), len(res.success)
    report = {
        "system": pol.system_name, "region": region, "timesteps": pol.timesteps,
        "n": total, "seed": int(seed), "success": k, "success_rate": k / max(total, 1),
        "reached_goal_radius": int(res.reached.sum()),
        "mean_return": float(res.returns.mean()) if total else float("nan"),
        "median_final_error": float(np.median(res.error)) if total else float("nan"),
        "wall_time": wall,
        "paper_ppo": (list(settings.paper_ppo[region])
                      if pol.system_name == settings.system and region in settings.paper_ppo
                      else None),
    }
    if write:
        write_run_json(Path(run_dir) / "evaluation.json", report)
    return report


