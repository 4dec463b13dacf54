"""The paper's experiments are the shipped configs (``eval/configs/*.toml``: Table I on the
pendulum, the vehicle result) run by ``run_experiment``, as any config is (``trajmoe run``)."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from eval.config import ExperimentConfig
from eval.experiment import ExperimentResult, run_experiment
from optimal_control.errors import TrajmoeError


def run_config(config: str | Path, out: Path, *, workers: int | None = None,
               train_n: int | None = None, validation_n: int | None = None,
               quiet: bool = False) -> ExperimentResult:
    """Run the experiment of ``config`` (a TOML path or a name in eval/configs) into ``out``;
    the keyword arguments, when given, replace the config's values."""
    cfg = ExperimentConfig.load(config, workers=workers, train_n=train_n,
                                validation_n=validation_n)
    return run_experiment(cfg, out, quiet=quiet)


def experiment_names() -> list[str]:
    """The shipped experiment configs (eval/configs/*.toml), by name."""
    return sorted(p.name.removesuffix(".toml") for p in files("eval.configs").iterdir()
                  if p.name.endswith(".toml"))


def check_n(name: str) -> None:
    """A TrajmoeError when the experiment's system trains on its grid (no size to choose)."""
    from optimal_control.registry import get_system

    cfg = ExperimentConfig.load(name)
    if get_system(cfg.system).sampling.grid_steps is not None:
        raise TrajmoeError(f"--n does not apply to `reproduce {name}`: {cfg.system} trains on "
                           "its grid")


def reproduce(name: str, out: Path, *, n: int | None = None, workers: int | None = None,
              quiet: bool = False) -> ExperimentResult:
    """The shipped experiment ``name`` (eval/configs/<name>.toml) run into ``out``. ``n``
    shrinks the training set (and the validation set to n // 12, at least 100); a system that
    trains on its grid takes no ``n``."""
    if n is not None:
        check_n(name)
    sizes = {} if n is None else {"train_n": n, "validation_n": max(100, n // 12)}
    return run_config(name, out, workers=workers, quiet=quiet, **sizes)
