"""PPO training (stable-baselines3) on a System's gymnasium environment, resumable.

A run directory holds::

    config.json                     system, region, seed, budget, hyper-parameters, versions
    checkpoints/ppo_<steps>.zip     policy + optimiser at a rollout boundary
    checkpoints/vecnorm_<steps>.pkl the VecNormalize statistics at the same step
    curve.jsonl                     one line per rollout: timesteps, episodes, mean return, success
    model.zip, vecnormalize.pkl     the final policy (written when the budget is reached)
    evaluation.json                 written by ``eval.rl.policy.evaluate_run``

Requires the ``rl`` extra (stable-baselines3, gymnasium).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eval.rl.settings import PPO_HYPERPARAMS, default_config
from optimal_control.errors import TrajmoeError
from optimal_control.files import atomic_path, atomic_write_json, package_versions

__all__ = ["RL_PACKAGES", "TrainResult", "corruption_is_an_error", "latest_checkpoint",
           "make_vec_env", "read_curve", "read_run_json", "require_rl", "run_model_identity",
           "train", "write_run_json"]

# what a run's config.json records under "versions", beside Python
RL_PACKAGES = ("stable-baselines3", "gymnasium", "torch")


def require_rl() -> None:
    """A clear TrajmoeError when the ``rl`` extra (gymnasium, stable-baselines3) is missing."""
    try:
        import gymnasium  # noqa: F401
        import stable_baselines3  # noqa: F401
    except ImportError as exc:
        raise TrajmoeError(
            f"the PPO baseline needs the 'rl' extra ({exc.name} is missing): "
            "pip install 'trajmoe[rl]'"
        ) from None


# -- the vectorised environment --------------------------------------------------------------------

def _make_env_fn(system_name: str, region: str, rank: int):
    def thunk():
        import gymnasium as gym
        from stable_baselines3.common.monitor import Monitor

        from tracking.gym_env import SystemEnv

        env = SystemEnv(system_name, region)
        nu = env.action_space.shape[0]
        env = gym.wrappers.RescaleAction(env, np.full(nu, -1.0, np.float32),
                                         np.full(nu, 1.0, np.float32))
        return Monitor(env, info_keywords=("is_success",))
    return thunk


def make_vec_env(system_name: str, region: str, n_envs: int, seed: int, vec: str = "dummy"):
    """n_envs Monitor(RescaleAction(SystemEnv)) in a DummyVecEnv or SubprocVecEnv, seeded."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fns = [_make_env_fn(system_name, region, i) for i in range(n_envs)]
    venv = SubprocVecEnv(fns, start_method="spawn") if vec == "subproc" else DummyVecEnv(fns)
    venv.seed(seed)
    return venv


# -- training --------------------------------------------------------------------------------------

@dataclass
class TrainResult:
    out: Path
    timesteps: int
    budget: int
    wall_time: float          # seconds of this call
    steps_per_second: float   # of this call
    resumed_from: int | None
    config: dict = field(default_factory=dict)


def latest_checkpoint(out: Path) -> tuple[int, Path, Path] | None:
    """(steps, model zip, VecNormalize pkl) of the newest complete checkpoint, or None."""
    ck = Path(out) / "checkpoints"
    best = None
    if ck.is_dir():
        for p in ck.glob("ppo_*.zip"):
            m = re.fullmatch(r"ppo_(\d+)\.zip", p.name)
            if not m:
                continue
            steps = int(m.group(1))
            vn = ck / f"vecnorm_{steps}.pkl"
            if vn.is_file() and (best is None or steps > best[0]):
                best = (steps, p, vn)
    return best


def _atomic_save(model, venv, zip_path: Path, pkl_path: Path) -> None:
    """Model then statistics, each through a temporary name (a kill leaves no torn file; a
    checkpoint counts only once its statistics exist, see ``latest_checkpoint``)."""
    with atomic_path(zip_path) as tmp:
        model.save(tmp)
    with atomic_path(pkl_path) as tmp:
        venv.save(tmp)


def _linear(lr: float):
    def schedule(progress_remaining: float) -> float:
        return lr * progress_remaining
    return schedule


def _callbacks(out: Path, budget: int, checkpoint_every: int, keep: int, progress: bool,
               cfg: dict):
    from stable_baselines3.common.callbacks import BaseCallback

    base_wall = float(cfg.get("wall_time", 0.0))   # cfg is the run's, updated in place

    class TrajmoeCallback(BaseCallback):
        """Learning curve per rollout, checkpoints at rollout starts, a tqdm bar."""

        def _on_training_start(self):
            self._ep_returns, self._ep_success = [], []
            self._last_ckpt = self.num_timesteps
            self._t0, self._n0 = time.perf_counter(), self.num_timesteps
            self._bar = None
            if progress:
                from tqdm.auto import tqdm
                self._bar = tqdm(total=budget, initial=self.num_timesteps, unit="step",
                                 desc=f"ppo {out.name}", dynamic_ncols=True)

        def _on_rollout_start(self):
            # parameters are updated and num_timesteps counts only trained samples here
            if self.num_timesteps - self._last_ckpt >= checkpoint_every:
                self._checkpoint()

        def _checkpoint(self):
            ck = out / "checkpoints"
            ck.mkdir(parents=True, exist_ok=True)
            n = self.num_timesteps
            _atomic_save(self.model, self.model.get_env(), ck / f"ppo_{n}.zip",
                         ck / f"vecnorm_{n}.pkl")
            self._last_ckpt = n
            # the wall time up to this checkpoint survives a kill (a resume continues from it)
            wall = base_wall + time.perf_counter() - self._t0
            cfg.setdefault("checkpoint_wall_time", {})[str(n)] = wall
            write_run_json(out / "config.json", {**cfg, "timesteps": int(n), "wall_time": wall})
            done = sorted(int(m.group(1)) for p in ck.glob("ppo_*.zip")
                          if (m := re.fullmatch(r"ppo_(\d+)\.zip", p.name)))
            for old in done[:-keep]:
                for p in (ck / f"ppo_{old}.zip", ck / f"vecnorm_{old}.pkl"):
                    p.unlink(missing_ok=True)

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", ()):
                ep = info.get("episode")
                if ep is not None:
                    self._ep_returns.append(float(ep["r"]))
                    self._ep_success.append(bool(info.get("is_success", False)))
            if self._bar is not None:
                self._bar.update(self.model.n_envs)
            return True

        def _on_rollout_end(self):
            if not self._ep_returns:
                return
            dt = time.perf_counter() - self._t0
            row = {
                "timesteps": int(self.num_timesteps),
                "episodes": len(self._ep_returns),
                "return_mean": float(np.mean(self._ep_returns)),
                "return_std": float(np.std(self._ep_returns)),
                "success_rate": float(np.mean(self._ep_success)),
                "steps_per_second": (self.num_timesteps - self._n0) / max(dt, 1e-9),
            }
            with open(out / "curve.jsonl", "a", encoding="utf-8") as fh:
                fh.write(json.dumps(row) + "\n")
            if self._bar is not None:
                self._bar.set_postfix(ret=f"{row['return_mean']:.1f}",
                                      succ=f"{row['success_rate']:.2f}")
            self._ep_returns, self._ep_success = [], []

        def _on_training_end(self):
            if self._bar is not None:
                self._bar.close()

    return TrajmoeCallback()


def _truncate_curve(out: Path, steps: int) -> None:
    path = out / "curve.jsonl"
    if not path.exists():
        return
    rows = [ln for ln in path.read_text(encoding="utf-8").splitlines()
            if ln.strip() and json.loads(ln)["timesteps"] <= steps]
    path.write_text("".join(r + "\n" for r in rows), encoding="utf-8")


def read_run_json(path: Path) -> dict:
    """A run directory's JSON object; a clear TrajmoeError (retrain) when it is corrupted."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise TrajmoeError(f"{path} is corrupted ({exc}); delete its run directory and "
                           "retrain") from None
    if not isinstance(doc, dict):
        raise TrajmoeError(f"{path} is corrupted (not a JSON object); delete its run directory "
                           "and retrain")
    return doc


@contextlib.contextmanager
def corruption_is_an_error(path: Path):
    """A corrupted checkpoint or model file becomes one clear error, not a traceback."""
    import pickle
    import zipfile

    try:
        yield
    except (ValueError, OSError, EOFError, KeyError, pickle.UnpicklingError,
            zipfile.BadZipFile) as exc:
        raise TrajmoeError(f"{path} (or the VecNormalize file beside it) is corrupted: "
                           f"{' '.join(str(exc).split())[:200]}; delete it to resume from the "
                           "previous checkpoint, or retrain") from None


def run_model_identity(system: str) -> dict:
    """What a PPO run depends on in its system, besides the name: the hashes of the OCP, the
    planning model and the compiled MJCF (``System.settings_parts``) and of the RL task, so that
    a run trained before any of them changed is refused, never reused."""
    from optimal_control.registry import get_system

    sys_ = get_system(system)
    task = None if sys_.rl_task is None else dataclasses.asdict(sys_.rl_task)
    blob = json.dumps(task, sort_keys=True, default=list).encode()
    return {"system_parts": sys_.settings_parts(),
            "rl_task": hashlib.sha256(blob).hexdigest()[:16]}


def train(region: str, *, out: str | os.PathLike, system: str | None = None,
          steps: int | None = None, seed: int = 0, n_envs: int | None = None,
          vec: str = "dummy", checkpoint_every: int = 100_000, keep_checkpoints: int = 3,
          threads: int = 1, progress: bool = True, hyperparams: dict | None = None) -> TrainResult:
    """Train PPO on ``region`` to ``steps`` environment steps (default: the RL config's budget
    of the region). ``system``: default the RL config's (``eval/configs/rl.toml``).

    Resumable: when ``out`` holds a run of the same (system, region, seed, hyper-parameters),
    the newest checkpoint and its VecNormalize statistics are reloaded and training continues to
    the budget (bit-identical continuation is not promised: the environments restart their
    episodes). A finished run (final model at or past the budget) returns at once.
    """
    require_rl()
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import VecNormalize

    from tracking.gym_env import region_bounds

    settings = default_config()
    system = settings.system if system is None else system
    region_bounds(system, region)      # unknown region -> TrajmoeError
    budget = int(settings.budget(region) if steps is None else steps)
    if budget < 1:
        raise TrajmoeError(f"--steps must be a positive integer, got {budget}")
    if vec not in ("dummy", "subproc"):
        raise TrajmoeError(f"vec must be 'dummy' or 'subproc', got {vec!r}")
    hp = dict(PPO_HYPERPARAMS, **(hyperparams or {}))
    if n_envs is not None:
        hp["n_envs"] = int(n_envs)
    if hp["n_envs"] < 1:
        raise TrajmoeError("--n-envs must be a positive integer")
    out = Path(out)
    identity = {"system": system, **run_model_identity(system), "region": region,
                "seed": int(seed), "hyperparams": hp}
    cfg_path = out / "config.json"
    if out.is_dir() and any(out.iterdir()) and not cfg_path.exists():
        raise TrajmoeError(f"{out} exists and is not a PPO run directory; choose an empty or "
                           "new --out")
    if cfg_path.exists():
        old = read_run_json(cfg_path)
        if {k: old.get(k) for k in identity} != identity:
            diff = [k for k in identity if old.get(k) != identity[k] and k != "system_parts"]
            diff += [f"the system's {part}" for part in sorted(identity["system_parts"])
                     if (old.get("system_parts") or {}).get(part)
                     != identity["system_parts"][part]]
            raise TrajmoeError(
                f"{out} holds a different PPO run ({', '.join(diff)} differ); choose another "
                "--out or delete it to train anew"
            )
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(threads))

    # a finished run
    final_zip, final_pkl = out / "model.zip", out / "vecnormalize.pkl"
    cfg = {**identity, "budget": budget, "versions": package_versions(RL_PACKAGES), "timesteps": 0}
    if cfg_path.exists():
        cfg = {**read_run_json(cfg_path), "budget": budget}
    if final_zip.exists() and final_pkl.exists() and cfg.get("timesteps", 0) >= budget:
        return TrainResult(out, cfg["timesteps"], budget, 0.0, 0.0, cfg["timesteps"], cfg)

    ck = latest_checkpoint(out)
    if final_zip.exists() and final_pkl.exists() and (ck is None or cfg["timesteps"] > ck[0]):
        ck = (cfg["timesteps"], final_zip, final_pkl)   # extend a finished run to a new budget
    resumed_from = None if ck is None else ck[0]
    # a resumed run seeds its episodes from the resume point (no replay of the first episodes)
    venv = make_vec_env(system, region, hp["n_envs"], seed + (resumed_from or 0), vec)
    if ck is not None:
        resumed_from, zip_path, pkl_path = ck
        with corruption_is_an_error(zip_path):
            venv = VecNormalize.load(str(pkl_path), venv)
            venv.training, venv.norm_reward = True, hp["normalize_reward"]
            model = PPO.load(zip_path, env=venv, device="cpu")
        if model.num_timesteps != resumed_from:
            model.num_timesteps = resumed_from
        _truncate_curve(out, resumed_from)
        cfg["wall_time"] = float(cfg.get("checkpoint_wall_time", {}).get(
            str(resumed_from), cfg.get("wall_time", 0.0)))
    else:
        (out / "curve.jsonl").unlink(missing_ok=True)
        cfg["wall_time"], cfg["checkpoint_wall_time"] = 0.0, {}
        venv = VecNormalize(venv, norm_obs=hp["normalize_obs"], norm_reward=hp["normalize_reward"],
                            clip_obs=hp["clip_obs"], gamma=hp["gamma"])
        act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[hp["activation"]]
        model = PPO(
            "MlpPolicy", venv, n_steps=hp["n_steps"], batch_size=hp["batch_size"],
            n_epochs=hp["n_epochs"], gamma=hp["gamma"], gae_lambda=hp["gae_lambda"],
            learning_rate=_linear(hp["learning_rate"]), clip_range=hp["clip_range"],
            ent_coef=hp["ent_coef"], vf_coef=hp["vf_coef"], max_grad_norm=hp["max_grad_norm"],
            policy_kwargs={"net_arch": {"pi": list(hp["net_arch"]), "vf": list(hp["net_arch"])},
                           "activation_fn": act, "log_std_init": hp["log_std_init"],
                           "ortho_init": hp["ortho_init"]},
            seed=seed, device="cpu", verbose=0,
        )
    # no logger of SB3's own: it would make an SB3-<date> folder in the system's temp dir
    model.set_logger(Logger(folder=None, output_formats=[]))
    cfg["timesteps"] = int(model.num_timesteps)
    write_run_json(cfg_path, cfg)

    remaining = budget - model.num_timesteps
    t0 = time.perf_counter()
    n0 = model.num_timesteps
    if remaining > 0:
        cb = _callbacks(out, budget, checkpoint_every, keep_checkpoints, progress, cfg)
        try:
            model.learn(total_timesteps=remaining, callback=cb,
                        reset_num_timesteps=resumed_from is None, progress_bar=False)
        finally:
            venv.close()
    wall = time.perf_counter() - t0
    _atomic_save(model, venv, final_zip, final_pkl)
    cfg["timesteps"] = int(model.num_timesteps)
    cfg["wall_time"] = float(cfg.get("wall_time", 0.0)) + wall
    write_run_json(cfg_path, cfg)
    sps = (model.num_timesteps - n0) / max(wall, 1e-9)
    return TrainResult(out, int(model.num_timesteps), budget, wall, sps, resumed_from, cfg)


def write_run_json(path: Path, obj) -> None:
    """``obj`` as a run's or a report's JSON file, atomically."""
    atomic_write_json(path, obj, newline=False)


def read_curve(out: str | os.PathLike) -> list[dict]:
    path = Path(out) / "curve.jsonl"
    if not path.exists():
        return []
    return [json.loads(ln) for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]


