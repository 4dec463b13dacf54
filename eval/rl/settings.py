"""Settings of the deep-RL baseline: PPO's hyper-parameters and the experiment's config
(``eval/configs/rl.toml``: system, regions, budgets, evaluation sizes, the paper's figures)."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields

from eval.config import check_keys, config_path
from optimal_control.errors import TrajmoeError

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

DEFAULT_BUDGET = 1_000_000
DEFAULT_EVAL_N = 200
DEFAULT_CONFIG = "rl"


@dataclass(frozen=True)
class RLConfig:
    """An RL experiment config (see ``eval/configs/rl.toml``)."""

    system: str
    regions: tuple[str, ...] = ("full",)
    seed: int = 0
    experiment: str | None = None   # config whose tracker tracks the MoE column
    moe_model: str | None = None    # default MoE of the column (used when it exists)
    budgets: dict = field(default_factory=dict)
    eval_n: dict = field(default_factory=dict)
    paper_ppo: dict = field(default_factory=dict)
    paper_moe: dict = field(default_factory=dict)
    source: str = ""

    @classmethod
    def load(cls, name_or_path: str = DEFAULT_CONFIG) -> RLConfig:
        path = config_path(name_or_path)
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise TrajmoeError(f"config {path} is not valid TOML: {exc}") from None
        check_keys(raw, [f.name for f in fields(cls) if f.name != "source"], "the top level",
                   str(path))
        if not isinstance(raw.get("system"), str):
            raise TrajmoeError(f"{path}: needs a top-level `system = \"<name>\"`")
        raw["regions"] = tuple(raw.get("regions", ("full",)))
        for key in ("paper_ppo", "paper_moe"):
            raw[key] = {r: tuple(v) for r, v in raw.get(key, {}).items()}
        return cls(**raw, source=str(path))

    def budget(self, region: str) -> int:
        return int(self.budgets.get(region, DEFAULT_BUDGET))

    def n_eval(self, region: str) -> int:
        return int(self.eval_n.get(region, DEFAULT_EVAL_N))


def default_config() -> RLConfig:
    return RLConfig.load(DEFAULT_CONFIG)
