"""The deep-RL baseline of paper §IV: PPO (stable-baselines3) on the vehicle, four regions.

Read top to bottom: hyper-parameters and budgets, the vectorised environment, training with
checkpoints (resumable after a kill), batched evaluation by the System's success criterion, and
the experiment (``reproduce_rl``) with the paper's figures beside ours (Fig. 4 and 5).

A run directory holds::

    config.json                     system, region, seed, budget, hyper-parameters, versions
    checkpoints/ppo_<steps>.zip     policy + optimiser at a rollout boundary
    checkpoints/vecnorm_<steps>.pkl the VecNormalize statistics at the same step
    curve.jsonl                     one line per rollout: timesteps, episodes, mean return, success
    model.zip, vecnormalize.pkl     the final policy (written when the budget is reached)
    evaluation.json                 written by ``evaluate``

Requires the ``rl`` extra (stable-baselines3, gymnasium).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from optimal_control.errors import TrajmoeError

# -- hyper-parameters and budgets ------------------------------------------------------------------

#: rl-baselines3-zoo style settings for PPO on short-horizon continuous control with shaped
#: rewards: several envs, normalised observations and returns, a linearly decaying learning rate,
#: bigger separate actor/critic networks and a smaller initial exploration noise than SB3's
#: defaults (which are known to fail on pendulum-like tasks). Actions are rescaled to [-1, 1].
PPO_HYPERPARAMS: dict = {
    "n_envs": 8,
    "n_steps": 512,            # per env: 4096 samples per update (about 40 episodes)
    "batch_size": 256,
    "n_epochs": 10,
    "gamma": 0.99,             # horizon ~100 control steps = the episode length
    "gae_lambda": 0.95,
    "learning_rate": 3e-4,     # decays linearly to 0 over the budget
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "net_arch": [256, 256],    # separate pi and vf networks of this shape
    "activation": "tanh",
    "log_std_init": -0.5,
    "ortho_init": True,
    "normalize_obs": True,
    "normalize_reward": True,
    "clip_obs": 10.0,
}

#: Training budgets in environment steps. Full region: the paper's 3.6 M (50% more states than
#: the MoE saw); the paper reports convergence in ~200 k steps on the small region.
BUDGETS: dict[str, int] = {
    "small": 300_000,
    "medium": 1_000_000,
    "medhard": 1_000_000,
    "full": 3_600_000,
}

#: Evaluation states per region: the MoE's 10,000 validation states on the full box, else 200.
EVAL_N: dict[str, int] = {"small": 200, "medium": 200, "medhard": 200, "full": 10_000}

#: The paper's PPO successes (Fig. 5) and MoE's on the full box (§IV).
PAPER_PPO: dict[str, tuple[int, int]] = {
    "small": (200, 200), "medium": (161, 200), "medhard": (19, 200), "full": (4, 10_000),
}
PAPER_MOE: dict[str, tuple[int, int] | None] = {
    "small": None, "medium": None, "medhard": None, "full": (9_975, 10_000),
}

REGION_ORDER = ("small", "medium", "medhard", "full")


def _require_rl():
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


def _versions() -> dict:
    import gymnasium
    import stable_baselines3
    import torch

    return {"stable_baselines3": stable_baselines3.__version__,
            "gymnasium": gymnasium.__version__, "torch": torch.__version__}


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
    tmp_zip = zip_path.with_name(zip_path.stem + ".tmp.zip")
    model.save(tmp_zip)
    os.replace(tmp_zip, zip_path)
    tmp_pkl = pkl_path.with_name(pkl_path.name + ".tmp")
    venv.save(tmp_pkl)
    os.replace(tmp_pkl, pkl_path)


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
            _write_json(out / "config.json", {**cfg, "timesteps": int(n), "wall_time": wall})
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


def _read_json(path: Path) -> dict:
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
def _corruption_is_an_error(path: Path):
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


def train(region: str, *, out: str | os.PathLike, system: str = "vehicle",
          steps: int | None = None, seed: int = 0, n_envs: int | None = None,
          vec: str = "dummy", checkpoint_every: int = 100_000, keep_checkpoints: int = 3,
          threads: int = 1, progress: bool = True, hyperparams: dict | None = None) -> TrainResult:
    """Train PPO on ``region`` to ``steps`` environment steps (default: ``BUDGETS[region]``).

    Resumable: when ``out`` holds a run of the same (system, region, seed, hyper-parameters),
    the newest checkpoint and its VecNormalize statistics are reloaded and training continues to
    the budget (bit-identical continuation is not promised: the environments restart their
    episodes). A finished run (final model at or past the budget) returns at once.
    """
    _require_rl()
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from tracking.gym_env import region_bounds

    region_bounds(system, region)      # unknown region -> TrajmoeError
    budget = int(BUDGETS.get(region, 1_000_000) if steps is None else steps)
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
    identity = {"system": system, "region": region, "seed": int(seed), "hyperparams": hp}
    cfg_path = out / "config.json"
    if out.is_dir() and any(out.iterdir()) and not cfg_path.exists():
        raise TrajmoeError(f"{out} exists and is not a PPO run directory; choose an empty or "
                           "new --out")
    if cfg_path.exists():
        old = _read_json(cfg_path)
        if {k: old.get(k) for k in identity} != identity:
            diff = [k for k in identity if old.get(k) != identity[k]]
            raise TrajmoeError(
                f"{out} holds a different PPO run ({', '.join(diff)} differ); choose another "
                "--out or delete it"
            )
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(threads))

    # a finished run
    final_zip, final_pkl = out / "model.zip", out / "vecnormalize.pkl"
    cfg = {**identity, "budget": budget, "versions": _versions(), "timesteps": 0}
    if cfg_path.exists():
        cfg = {**_read_json(cfg_path), "budget": budget}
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
        with _corruption_is_an_error(zip_path):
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
    cfg["timesteps"] = int(model.num_timesteps)
    _write_json(cfg_path, cfg)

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
    _write_json(cfg_path, cfg)
    sps = (model.num_timesteps - n0) / max(wall, 1e-9)
    return TrainResult(out, int(model.num_timesteps), budget, wall, sps, resumed_from, cfg)


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True), encoding="utf-8")
    os.replace(tmp, path)


def read_curve(out: str | os.PathLike) -> list[dict]:
    path = Path(out) / "curve.jsonl"
    if not path.exists():
        return []
    return [json.loads(ln) for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]


# -- evaluation ------------------------------------------------------------------------------------

class Policy:
    """A trained run as a deterministic batched policy: OCP-state observations -> controls."""

    def __init__(self, run_dir: str | os.PathLike):
        _require_rl()
        from stable_baselines3 import PPO
        from stable_baselines3.common.vec_env import VecNormalize

        run = Path(run_dir)
        cfg_path = run / "config.json"
        if not cfg_path.exists():
            raise TrajmoeError(f"{run} is not a PPO run directory (no config.json); train one "
                               "with `trajmoe ppo train`")
        self.config = _read_json(cfg_path)
        if (run / "model.zip").exists() and (run / "vecnormalize.pkl").exists():
            zip_path, pkl_path = run / "model.zip", run / "vecnormalize.pkl"
            self.timesteps = int(self.config.get("timesteps", 0))
        else:
            ck = latest_checkpoint(run)
            if ck is None:
                raise TrajmoeError(f"{run} has no model yet (no final model, no checkpoint)")
            self.timesteps, zip_path, pkl_path = ck
        import pickle

        with _corruption_is_an_error(zip_path):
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


@dataclass
class PolicyRollouts:
    x0: np.ndarray
    final_state: np.ndarray
    error: np.ndarray
    success: np.ndarray
    steps: np.ndarray
    returns: np.ndarray
    reached: np.ndarray       # ended by the goal radius (the env's termination)


def rollout_policy(policy, X0: np.ndarray, *, system: str = "vehicle", nthread: int = 1,
                   task=None) -> PolicyRollouts:
    """Episodes of the gym environment from each x0, batched in ``mujoco.batch.Batch``.

    ``policy(obs (n, d), u_lower, u_upper) -> controls (n, nu)``. Identical, step for step, to
    ``tracking.gym_env.SystemEnv`` (tests check it); success is ``system.succeeded`` on the state
    at the episode's end (the goal radius or the step limit).
    """
    import mujoco
    import mujoco.batch

    from tracking.gym_env import TaskSpec, _system

    sysm = _system(system)
    task = task or TaskSpec.make(sysm)
    mp = sysm.mujoco
    X0 = np.atleast_2d(np.asarray(X0, float))
    n = len(X0)
    lo, hi = np.asarray(sysm.ocp.u_lower, float), np.asarray(sysm.ocp.u_upper, float)
    final = X0.copy()
    steps = np.zeros(n, np.int64)
    returns = np.zeros(n)
    reached = np.zeros(n, bool)
    if n:
        model = sysm.model()
        batch = mujoco.batch.Batch(model, n, nthread=nthread)
        qpos_b, qvel_b, ctrl_b = batch.bind("qpos"), batch.bind("qvel"), batch.bind("ctrl")
        qp, qv = mp.to_mujoco(X0, np.zeros((n, sysm.nu)))
        qpos_b[:] = qp
        qvel_b[:] = qv
        ctrl_b[:] = 0.0
        batch.forward()
        live = np.arange(n)
        x = np.asarray(mp.from_mujoco(qpos_b[live], qvel_b[live]), float)
        for _ in range(task.max_steps):
            u = task.clip(policy(task.observe(x), lo, hi))
            ctrl_b[live] = mp.ctrl(x, u)
            batch.step(live, nstep=task.n_sub)
            x = np.asarray(mp.from_mujoco(qpos_b[live], qvel_b[live]), float)
            bad = ~np.isfinite(x).all(axis=1)
            r, hit = task.reward(np.where(bad[:, None], 0.0, x), u)
            r = np.where(bad, -1e3 * task.control_dt, r)
            returns[live] += r
            steps[live] += 1
            final[live] = x
            reached[live] = hit & ~bad
            keep = ~(hit | bad)
            live, x = live[keep], x[keep]
            if not len(live):
                break
    finite = np.isfinite(final).all(axis=1)
    err, ok = sysm.succeeded(np.where(finite[:, None], final, 0.0))
    err = np.where(finite, err, np.inf)
    return PolicyRollouts(X0, final, err, ok & finite, steps, returns, reached)


def evaluate(run_dir: str | os.PathLike, *, n: int | None = None, seed: int = 0,
             nthread: int = 1, states: np.ndarray | None = None, write: bool = True) -> dict:
    """Success of a trained run on its region's evaluation states (see ``EVAL_N``;
    ``tracking.gym_env.region_states``: the MoE's validation states on the full box)."""
    from tracking.gym_env import region_states

    pol = Policy(run_dir)
    region = pol.region
    if states is None:
        n = EVAL_N.get(region, 200) if n is None else int(n)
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
        "paper_ppo": list(PAPER_PPO[region]) if region in PAPER_PPO else None,
    }
    if write:
        _write_json(Path(run_dir) / "evaluation.json", report)
    return report


# -- the experiment (paper Fig. 4, Fig. 5) ---------------------------------------------------------

def reproduce_rl(out_dir: str | os.PathLike, *, regions=REGION_ORDER,
                 steps: dict | int | None = None,
                 seed: int = 0, n_envs: int | None = None, vec: str = "dummy",
                 progress: bool = True, moe_success: dict | None = None,
                 eval_n: dict | None = None, threads: int = 1, hyperparams: dict | None = None,
                 moe_dir: str | os.PathLike | None = None, workers: int = 2,
                 quiet: bool = False, echo=print) -> dict:
    """Train (or resume) PPO on each region, evaluate, and write Fig. 4/5 as PNG + JSON.

    ``steps``: one budget for all regions, or per region (default ``BUDGETS``). ``moe_success``:
    ``{region: (successes, n)}`` from the MoE tracking rollouts (on ``region_states``), shown
    beside PPO; else, with ``moe_dir`` (a saved vehicle MoE), computed by tracking its
    trajectories from the same states (``moe_region_success``); left empty (null) otherwise.
    ``quiet`` turns the progress bars off (as ``progress=False``). Returns the results dict
    (also ``rl_results.json``).
    """
    _require_rl()
    progress = progress and not quiet
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for region in regions:
        budget = steps.get(region) if isinstance(steps, dict) else steps
        t0 = time.perf_counter()
        tr = train(region, out=out / region, steps=budget, seed=seed, n_envs=n_envs, vec=vec,
                   progress=progress, threads=threads, hyperparams=hyperparams)
        ev = evaluate(out / region, n=None if eval_n is None else eval_n.get(region), seed=0)
        rows.append({
            "region": region, "timesteps": tr.timesteps,
            "train_wall_time": float(tr.config.get("wall_time", tr.wall_time)),
            "this_call_wall_time": time.perf_counter() - t0,
            "steps_per_second": tr.config["timesteps"] / max(tr.config.get("wall_time", 0), 1e-9),
            "ppo_success": ev["success"], "n": ev["n"], "ppo_success_rate": ev["success_rate"],
            "paper_ppo": list(PAPER_PPO[region]),
            "moe_success": None, "moe_n": None, "paper_moe": PAPER_MOE[region],
        })
        echo(f"ppo {region}: {ev['success']}/{ev['n']} success after {tr.timesteps} steps "
             f"(paper {PAPER_PPO[region][0]}/{PAPER_PPO[region][1]}); "
             f"train {rows[-1]['train_wall_time']:.0f} s")
    results = {"system": "vehicle", "seed": seed, "regions": rows}
    if moe_success is None and moe_dir is not None:
        moe_success = moe_region_success(moe_dir, out, regions=regions, eval_n=eval_n,
                                         workers=workers, quiet=quiet)
        results["moe_model"] = str(moe_dir)
    return write_rl_report(out, results, moe_success=moe_success, echo=echo)


def moe_region_success(model_dir: str | os.PathLike, out_dir: str | os.PathLike, *,
                       regions=REGION_ORDER, eval_n: dict | None = None, workers: int = 2,
                       quiet: bool = False) -> dict[str, tuple[int, int]]:
    """MoE success per region: the model's trajectories for each region's evaluation states
    (``region_states``, the same as PPO's) tracked in MuJoCo by the vehicle experiment's
    TVLQR tracker. Cached in ``out_dir/moe_success.json`` per model and tracker settings."""
    from eval.experiment import ExperimentConfig
    from moe import ModelFileError, load_model
    from optimal_control.registry import get_system
    from tracking import Tracker
    from tracking.gym_env import region_states

    try:
        model = load_model(model_dir)
    except ModelFileError as exc:
        raise TrajmoeError(str(exc)) from None
    cfg = ExperimentConfig.load("vehicle")
    system = get_system(cfg.system)
    if model.n_features_in_ != system.nx or model.n_outputs_ != system.trajectory_dim:
        raise TrajmoeError(f"--moe {model_dir} is not a {system.name} model (it maps "
                           f"{model.n_features_in_} -> {model.n_outputs_})")
    tracker = Tracker(system, control_rate=cfg.control_rate, settle_time=cfg.settle_time)
    # the weights' checksum that model.json records (verified by load_model above)
    document = json.loads((Path(model_dir) / "model.json").read_text(encoding="utf-8"))
    key = {"model": str(Path(model_dir).resolve()), "weights_sha256": document["weights"]["sha256"],
           "tracker": tracker.settings()}
    cache = Path(out_dir) / "moe_success.json"
    done = {}
    if cache.exists():
        try:
            saved = json.loads(cache.read_text(encoding="utf-8"))
            if saved.get("key") == json.loads(json.dumps(key)):
                done = saved.get("regions", {})
        except (OSError, ValueError):
            done = {}
    for region in regions:
        n = (eval_n or EVAL_N).get(region, 200)
        if region in done and done[region]["n"] == n:
            continue
        states = region_states(system, region, n, seed=0)
        t0 = time.perf_counter()
        res = tracker.rollout_batch(states, model.predict(states), workers=workers)
        done[region] = {"success": res.n_success, "n": n, "reasons": res.counts(),
                        "wall_time": time.perf_counter() - t0}
        if not quiet:
            print(f"moe {region}: {res.n_success}/{n} success "
                  f"({done[region]['wall_time']:.0f} s)", flush=True)
        _write_json(cache, {"key": key, "regions": done})
    return {r: (done[r]["success"], done[r]["n"]) for r in regions}


def write_rl_report(out_dir: str | os.PathLike, results: dict | None = None, *,
                    moe_success: dict | None = None, echo=print) -> dict:
    """(Re)write ``rl_results.json``, ``fig4_learning_curve.{png,json}``,
    ``fig5_success.{png,json}`` and print the table; ``moe_success`` fills the MoE slot."""
    out = Path(out_dir)
    if results is None:
        results = json.loads((out / "rl_results.json").read_text(encoding="utf-8"))
    for row in results["regions"]:
        if moe_success and row["region"] in moe_success:
            k, n = moe_success[row["region"]]
            row["moe_success"], row["moe_n"] = int(k), int(n)
    _write_json(out / "rl_results.json", results)

    curves = {row["region"]: read_curve(out / row["region"]) for row in results["regions"]}
    _write_json(out / "fig4_learning_curve.json", curves)
    _write_json(out / "fig5_success.json", results["regions"])
    _plot_curves(curves, out / "fig4_learning_curve.png")
    _plot_success(results["regions"], out / "fig5_success.png")
    echo(format_rl_table(results["regions"]))
    return results


def format_rl_table(rows: list[dict]) -> str:
    def frac(k, n):
        return "-" if k is None else f"{k}/{n}"
    lines = [f"{'region':<8} {'steps':>9} {'PPO':>11} {'paper PPO':>11} {'MoE':>11} "
             f"{'paper MoE':>11} {'train s':>8}"]
    for r in rows:
        pm = r.get("paper_moe")
        lines.append(
            f"{r['region']:<8} {r['timesteps']:>9} {frac(r['ppo_success'], r['n']):>11} "
            f"{frac(*r['paper_ppo']):>11} {frac(r.get('moe_success'), r.get('moe_n')):>11} "
            f"{frac(*(pm or (None, None))):>11} {r.get('train_wall_time', 0):>8.0f}")
    return "\n".join(lines)


def _plot_curves(curves: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for region, rows in curves.items():
        if rows:
            t = np.array([r["timesteps"] for r in rows])
            m = np.array([r["return_mean"] for r in rows])
            ax.plot(t, m, label=region)
    ax.axhline(0.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean episode return")
    ax.set_title("PPO on the vehicle (paper Fig. 4); positive = successful policies")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_success(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["region"] for r in rows]
    x = np.arange(len(rows))
    w = 0.2

    def rate(k, n):
        return np.nan if k is None or not n else k / n

    bars = {
        "PPO (ours)": [rate(r["ppo_success"], r["n"]) for r in rows],
        "PPO (paper)": [rate(*r["paper_ppo"]) for r in rows],
        "MoE (ours)": [rate(r.get("moe_success"), r.get("moe_n")) for r in rows],
        "MoE (paper)": [rate(*(r.get("paper_moe") or (None, None))) for r in rows],
    }
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (label, vals) in enumerate(bars.items()):
        ax.bar(x + (i - 1.5) * w, np.nan_to_num(vals, nan=0.0), w, label=label,
               hatch="//" if "paper" in label else None, alpha=0.6 if "paper" in label else 1.0)
    ax.set_xticks(x, names)
    ax.set_ylim(0, 1.2)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("rollout success rate")
    ax.set_title("Vehicle: success by initial-state region (paper Fig. 5)")
    ax.legend(fontsize=8, loc="upper center", ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
