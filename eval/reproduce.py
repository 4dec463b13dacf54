"""The paper's experiments, as the shipped configs run by ``run_experiment``: Table I on the
pendulum (``eval/configs/pendulum.toml``) and the vehicle result (``vehicle.toml``)."""

from __future__ import annotations

from pathlib import Path

from eval.config import ExperimentConfig
from eval.experiment import ExperimentResult, run_experiment


def run_config(config: str | Path, out: Path, *, workers: int | None = None,
               train_n: int | None = None, validation_n: int | None = None,
               quiet: bool = False) -> ExperimentResult:
    """Run the experiment of ``config`` (a TOML path or a name in eval/configs) into ``out``;
    the keyword arguments, when given, replace the config's values."""
    cfg = ExperimentConfig.load(config, workers=workers, train_n=train_n,
                                validation_n=validation_n)
    return run_experiment(cfg, out, quiet=quiet)


def reproduce_pendulum(out: Path, *, workers: int | None = None, quiet: bool = False,
                       config: str = "pendulum") -> ExperimentResult:
    """Paper Table I: nine models, 1000 validation rollouts each -> table1.md / table1.json."""
    return run_config(config, out, workers=workers, quiet=quiet)


def reproduce_vehicle(out: Path, *, n: int | None = None, workers: int | None = None,
                      quiet: bool = False, config: str = "vehicle") -> ExperimentResult:
    """The vehicle: MoE custom (6 clusters), k-means and SNN -> vehicle.md / .json.

    ``n`` shrinks the training set (and the validation set to n // 12, at least 100)."""
    sizes = {} if n is None else {"train_n": n, "validation_n": max(100, n // 12)}
    return run_config(config, out, workers=workers, quiet=quiet, **sizes)
