"""Experiment configs: a TOML file parsed strictly into dataclasses.

Layout (every table optional except ``system`` and ``[[models]]``)::

    system = "pendulum"          # a registered system
    seed = 0                     # datasets, models, .rrd sampling
    workers = 2                  # processes / simulation threads
    [data]      train_n, validation_n               (default: the system's sizes)
                train_cold_fraction, validation_cold_fraction (share solved from every cold
                start), neighbours, max_sweeps, fill_neighbours, per_class, fill, recheck,
                smooth (the search, both datasets; default: the system's)
    [tracking]  the fields of the system's TrackingSettings (control_rate, settle_time, ...)
    [rerun]     successes_logged, failures_logged   (per model)
    [report]    name (file stem of the table), title
    [rl]        regions, steps, n_envs: a PPO row per region (the deep-RL baseline)
    [robustness] families, models, grid, draws, ranges, failures_logged, states:
                the robustness study (``trajmoe robustness``)
    [defaults.snn], [defaults.moe]   estimator parameters shared by the rows of that kind
    [[models]]  id, model ("snn" | "moe"), paper = {...}, labels (custom MoE: a labeling of the
                system), k (MoE: experts), and any parameter of the estimator (``get_params()``)
    [[planners]] id, model (a [[models]] row, or "oracle"), candidates, min_probability,
                replan_every, solver, replan_iterations: the row's guesses polished by the
                solver, tracked (and re-solved in MuJoCo)

An unknown key anywhere is a TrajmoeError naming the key, the file and the nearest valid key.
Every key with its default and meaning: docs/configs.md (``eval.config_reference`` writes it).
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import tomllib
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

from optimal_control.errors import TrajmoeError
from optimal_control.generate import GeneratorSettings
from optimal_control.ocp import SOLVERS

KINDS = ("snn", "moe")
#: Keys of a [[models]] row that are the experiment's, not the estimator's.
ROW_KEYS = {"snn": ("id", "model", "paper", "authors_code"),
            "moe": ("id", "model", "paper", "authors_code", "labels", "k")}
PAPER_KEYS = ("validation_error", "success", "n")
AUTHORS_CODE_KEYS = ("success_rate",)


@dataclass(frozen=True)
class DataSettings:
    """[data]: the experiment's datasets (made by ``trajmoe generate``'s machinery): their sizes,
    and how each sample's global optimum is searched for (the keys after the cold fractions
    apply to both datasets; unset: the system's own, its ``Sampling``).

    Args:
        train_n: Training samples; default the system's (``Sampling.train_n``, or its grid).
        validation_n: Validation states; default the system's (``Sampling.validation_n``).
        train_cold_fraction: Share of the training samples solved from every cold start, the
            rest filled warm from them and swept (``trajmoe generate --cold-fraction``);
            default all when n is at most the system's ``cold_samples``, else a seeded subset
            of that many.
        validation_cold_fraction: The same for the validation states.
        neighbours: Neighbours each sample is re-solved from in a sweep (``--neighbours``).
        max_sweeps: Cap of each run of sweeps (``--max-sweeps``); default the system's.
        fill_neighbours: Nearest solved samples each sample outside the cold subset is first
            solved warm from (``--fill-neighbours``).
        per_class: In the fill and the sweeps, at most this many neighbours of each expert
            class, nearest first; 0: all (``--per-class``). Default the system's, or 2, when a
            cold subset is used, else 0.
        fill: ``"nearest"`` or ``"waves"``: how the samples outside the cold subset get their
            first solution (``--fill``); default the system's.
        recheck: Rugged expert classes, whose samples get those classes' cold starts once the
            sweeps stop (``--recheck``); default the system's, ``[]`` none.
        smooth: Expert classes whose samples the sweeps re-solve only from neighbours of other
            classes (``--smooth``); default the system's, ``[]`` none.
    """

    train_n: int | None = None
    validation_n: int | None = None
    train_cold_fraction: float | None = None
    validation_cold_fraction: float | None = None
    neighbours: int = GeneratorSettings.neighbours
    max_sweeps: int | None = None
    fill_neighbours: int = GeneratorSettings.fill_neighbours
    per_class: int | None = None
    fill: str | None = None
    recheck: tuple[int, ...] | None = None
    smooth: tuple[int, ...] | None = None

    def __post_init__(self):
        for name in ("recheck", "smooth"):  # TOML arrays are lists
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))

    def generator(self, split: str) -> GeneratorSettings:
        """The generator settings of the ``split`` ("train" or "validation") dataset."""
        cold = self.train_cold_fraction if split == "train" else self.validation_cold_fraction
        return GeneratorSettings(
            neighbours=self.neighbours, max_sweeps=self.max_sweeps, cold_fraction=cold,
            fill_neighbours=self.fill_neighbours, per_class=self.per_class, fill=self.fill,
            recheck=self.recheck, smooth=self.smooth)


@dataclass(frozen=True)
class RerunSettings:
    """[rerun]: what the experiment's ``.rrd`` holds.

    Args:
        successes_logged: Successful rollouts logged per model (a seeded sample).
        failures_logged: Failed rollouts logged per model (a seeded sample when there are more).
    """

    successes_logged: int = 5
    failures_logged: int = 100


@dataclass(frozen=True)
class ReportSettings:
    """[report]: the experiment's Markdown and JSON table.

    Args:
        name: File stem of the table (``<name>.md``, ``<name>.json``); default the system's name.
        title: Heading of the Markdown report; default ``"<system>: rollout success"``.
        strict_tolerance: A second, stricter success column (e.g. 0.1).
        notes: Lines under the table (e.g. where the experiment differs from the paper on
            purpose, and why).
    """

    name: str | None = None
    title: str | None = None
    strict_tolerance: float | None = None
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class RLSettings:
    """[rl]: PPO (the deep-RL baseline, the ``rl`` extra) trained per region of the system's RL
    task and evaluated on the experiment's validation states (region ``full``) or seeded
    states of the region; one table row ``ppo-<region>`` each.

    Args:
        regions: Regions of the system's RL task (``RLTask.regions``; ``full`` is the sampling
            box).
        steps: Training budget per region, in environment steps.
        n_envs: Parallel environments.
    """

    regions: tuple[str, ...] = ("full",)
    steps: int = 100_000
    n_envs: int = 8


@dataclass(frozen=True)
class RobustnessSettings:
    """[robustness]: the robustness study of ``trajmoe robustness`` (the experiment's models
    and validation states, tracked in physics that differs from the planner's model).

    Each family is perturbed alone, in two splits beside the nominal one: ``in_range`` and
    ``extreme`` (the values of the family's extreme range outside its in-range one). A split
    has ``grid + draws`` values; the validation states are dealt among them (a seeded
    permutation), so each split tracks every state once, each under one value.

    Args:
        families: Perturbation families, each studied alone (``tracking.perturbations``:
            mass, damping, armature, frictionloss, gear, force_range, friction, timestep,
            latency, obs_noise, wind, push; or one of the system's ``model_edits``).
        models: Ids of the ``[[models]]`` and ``[[planners]]`` rows studied, and ``ppo-full``
            (the ``[rl]`` policy of the validation states); default every ``[[models]]`` row.
            The oracle (the exact solutions, tracked) is always studied.
        grid: Values per split at the centres of equal parts of its range.
        draws: Seeded uniform random values per split, after the grid's.
        ranges: Per family, ``{ in_range = [lo, hi], extreme = [lo, hi] }`` replacing its
            default ranges (needed for frictionloss, wind and push, which have none).
        failures_logged: Failed perturbed rollouts logged to the study's ``.rrd`` per model (a
            seeded selection).
        states: Validation states studied, a seeded subset (their nominal outcomes are the
            experiment's rollouts of those states); default all.
    """

    families: tuple[str, ...] = ("mass", "gear", "force_range", "latency", "obs_noise")
    models: tuple[str, ...] = ()
    grid: int = 4
    draws: int = 4
    ranges: dict[str, Any] = field(default_factory=dict)
    failures_logged: int = 20
    states: int | None = None


@dataclass(frozen=True)
class ModelSpec:
    id: str
    model: str  # "snn" | "moe"
    params: dict[str, Any]
    paper: dict[str, Any] = field(default_factory=dict)
    authors_code: dict[str, Any] = field(default_factory=dict)  # the authors' code's figures

    @property
    def clustering(self) -> str | None:
        return self.params.get("clustering", "custom") if self.model == "moe" else None

    @property
    def labeling(self) -> str | None:
        """The system labeling a custom MoE trains on (None for other rows)."""
        return self.params.get("labels", "expert") if self.clustering == "custom" else None


ORACLE = "oracle"  # a [[planners]] row's model: the exact solutions


@dataclass(frozen=True)
class PlannerSpec:
    """[[planners]]: a row of the table whose trajectories are a model's guesses polished by
    the system's NLP (``optimal_control.planner.Planner``), tracked by TVLQR; with
    ``replan_every``, re-solved from the MuJoCo state during the rollout (the tracker's
    replanning) and the new plan tracked.

    Args:
        id: Name of the row (unique among the rows and the planners).
        model: The ``[[models]]`` row whose guesses warm start the solver, or ``"oracle"``: the
            exact solutions tracked and re-solved from the rest of the plan alone (the oracle
            of a system that TVLQR alone cannot track; needs ``replan_every``).
        candidates: The gate's most probable experts polished (1 … the model's experts; an
            SNN: 1); the cheapest converged plan wins, the system's cold starts when none does.
        min_probability: Candidates after the first whose gate probability is below this are
            skipped.
        replan_every: Seconds between re-solves of a plan in MuJoCo (warm started from the
            rest of the plan and from the model's guesses at the state reached); unset: the
            plan of the initial state is tracked to the end.
        solver: The polish's NLP solver, "ipopt" or "fatrop" (stage-wise Riccati); the
            cold starts are IPOPT's.
        replan_iterations: In a re-solve, the solver iterations each of the model's guesses
            gets (the rest of the plan keeps the polish's 300).
        memory: Polish each guess from the multipliers of a nearby optimum of the training
            set (``optimal_control.planner.MultiplierMemory``; IPOPT only).
    """

    id: str
    model: str
    candidates: int = 1
    min_probability: float = 0.0
    replan_every: float | None = None
    solver: str = "ipopt"
    replan_iterations: int = 50
    memory: bool = False


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment: a system, its datasets, the models (rows) and how they are judged.

    Args:
        system: A registered system (``trajmoe systems`` lists them) or a plugin file
            ``path/to/file.py:factory``.
        models: The ``[[models]]`` rows (at least one).
        planners: The ``[[planners]]`` rows: a model's guesses polished, perhaps re-solved.
        seed: Seed of the datasets, the models and the ``.rrd``'s sample of rollouts.
        workers: Processes for datasets and training, threads for rollouts (``--workers``).
        data: The ``[data]`` table.
        tracking: The ``[tracking]`` table: values over the system's ``TrackingSettings``.
        rerun: The ``[rerun]`` table.
        report: The ``[report]`` table.
        rl: The ``[rl]`` table (no PPO rows without it).
        robustness: The ``[robustness]`` table (``trajmoe robustness`` needs it).
    """

    system: str
    models: tuple[ModelSpec, ...]
    planners: tuple[PlannerSpec, ...] = ()
    seed: int = 0
    workers: int = 2
    data: DataSettings = DataSettings()
    tracking: dict[str, Any] = field(default_factory=dict)  # overrides of system.tracking
    rerun: RerunSettings = RerunSettings()
    report: ReportSettings = ReportSettings()
    rl: RLSettings | None = None
    robustness: RobustnessSettings | None = None
    source: str = ""

    @classmethod
    def load(cls, name_or_path: str | Path, *, workers: int | None = None,
             train_n: int | None = None, validation_n: int | None = None) -> ExperimentConfig:
        """A config by name (``eval/configs/<name>.toml``) or path; the keyword arguments (when
        not None) replace its values, as the CLI's flags do."""
        path = config_path(name_or_path)
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise TrajmoeError(f"config {path} is not valid TOML: {exc}") from None
        cfg = parse(raw, str(path))
        data = dataclasses.replace(
            cfg.data, **{k: v for k, v in (("train_n", train_n), ("validation_n", validation_n))
                         if v is not None})
        return dataclasses.replace(cfg, data=data,
                                   workers=cfg.workers if workers is None else workers)

    def tracking_settings(self, system):
        """The system's TrackingSettings with this config's [tracking] values over them."""
        return dataclasses.replace(system.tracking, **self.tracking)

    def tracker(self, system):
        """The Tracker of this experiment (the system's tracking settings, overridden)."""
        return make_tracker(system, self.tracking_settings(system))


def make_tracker(system, settings, model=None):
    """``Tracker(system, ...)`` with every TrackingSettings field the Tracker takes (``model``:
    an MjModel to simulate instead of the system's own)."""
    from tracking import Tracker

    accepted = inspect.signature(Tracker).parameters
    return Tracker(system, model=model, **{f.name: getattr(settings, f.name)
                                           for f in dataclasses.fields(settings)
                                           if f.name in accepted})


def config_path(name_or_path: str | Path) -> Path:
    path = Path(name_or_path)
    if not path.suffix:
        path = Path(str(files("eval.configs") / f"{name_or_path}.toml"))
    if not path.is_file():
        raise TrajmoeError(f"no experiment config {str(name_or_path)!r} (looked for {path})")
    return path


# -- strict parsing -------------------------------------------------------------------------
def check_keys(table: dict, valid, where: str, source: str) -> None:
    """TrajmoeError for the first key of ``table`` not in ``valid``, with the nearest one."""
    valid = list(valid)
    for key in table:
        if key not in valid:
            near = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
            hint = f"; did you mean {near[0]!r}?" if near else f" (valid: {', '.join(valid)})"
            raise TrajmoeError(f"{source}: unknown key {key!r} in {where}{hint}")


def estimator_params(kind: str) -> tuple[str, ...]:
    """The parameters a config may set for an estimator kind (its ``get_params()`` keys, less
    those the experiment sets: the seed and, for a MoE, the number of experts ``k``)."""
    from moe import SNN, MoE

    est = SNN() if kind == "snn" else MoE()
    return tuple(k for k in est.get_params() if k not in ("random_state", "n_experts"))


def _table(raw: dict, key: str, source: str) -> dict:
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise TrajmoeError(f"{source}: {key!r} must be a table ([{key}]), got {value!r}")
    return value


def _section(cls, raw: dict, key: str, source: str):
    table = _table(raw, key, source)
    check_keys(table, [f.name for f in dataclasses.fields(cls)], f"[{key}]", source)
    return cls(**table)


def _integer(raw: dict, key: str, default: int, source: str, minimum: int) -> int:
    value = raw.get(key, default)
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise TrajmoeError(f"{source}: {key} must be an integer >= {minimum}, got {value!r}")
    return value


def parse(raw: dict, source: str) -> ExperimentConfig:
    """An ExperimentConfig from a parsed TOML document (``source`` names it in errors)."""
    from optimal_control.system import TrackingSettings

    check_keys(raw, [*(f.name for f in dataclasses.fields(ExperimentConfig)
                       if f.name != "source"), "defaults"], "the top level", source)
    if not isinstance(raw.get("system"), str):
        raise TrajmoeError(f"{source}: needs a top-level `system = \"<name>\"` (a registered "
                           "system; `trajmoe systems` lists them)")
    tracking = _table(raw, "tracking", source)
    check_keys(tracking, [f.name for f in dataclasses.fields(TrackingSettings)], "[tracking]",
               source)
    defaults = _table(raw, "defaults", source)
    check_keys(defaults, KINDS, "[defaults]", source)
    for kind in defaults:
        check_keys(_table(defaults, kind, source), estimator_params(kind), f"[defaults.{kind}]",
                   source)
    rows = raw.get("models")
    if not isinstance(rows, list) or not rows:
        raise TrajmoeError(f"{source}: needs at least one [[models]] entry")
    models, seen = [], set()
    for i, row in enumerate(rows):
        where = f"[[models]] entry {i + 1}"
        kind = row.get("model")
        if kind not in KINDS:
            raise TrajmoeError(f"{source}: {where} needs model = \"snn\" or \"moe\", got "
                               f"{kind!r}")
        mid = row.get("id")
        if not isinstance(mid, str) or not mid:
            raise TrajmoeError(f"{source}: {where} needs an id")
        if mid in seen:
            raise TrajmoeError(f"{source}: two [[models]] entries have id {mid!r}")
        seen.add(mid)
        where = f"[[models]] {mid!r}"
        check_keys(row, [*ROW_KEYS[kind], *estimator_params(kind)], where, source)
        paper = row.get("paper", {})
        check_keys(paper, PAPER_KEYS, f"{where}.paper", source)
        authors = row.get("authors_code", {})
        check_keys(authors, AUTHORS_CODE_KEYS, f"{where}.authors_code", source)
        own = ("id", "model", "paper", "authors_code")
        params = {**defaults.get(kind, {}), **{k: v for k, v in row.items() if k not in own}}
        spec = ModelSpec(mid, kind, params, dict(paper), dict(authors))
        if "labels" in params and spec.clustering != "custom":
            raise TrajmoeError(f"{source}: {where}: labels applies to a custom MoE only "
                               f"(this one clusters by {spec.clustering!r})")
        models.append(spec)
    planners = _planners_section(raw, source, seen)
    rl = _rl_section(raw, source)
    # the PPO row of the validation states (region full) can be studied too
    studied = seen | {p.id for p in planners} | (
        {"ppo-full"} if rl is not None and "full" in rl.regions else set())
    return ExperimentConfig(
        system=raw["system"], models=tuple(models), planners=planners,
        seed=_integer(raw, "seed", 0, source, 0), workers=_integer(raw, "workers", 2, source, 1),
        data=_data_section(raw, source), tracking=dict(tracking),
        rerun=_section(RerunSettings, raw, "rerun", source),
        report=_section(ReportSettings, raw, "report", source),
        rl=rl, robustness=_robustness_section(raw, source, studied), source=source)


def _planners_section(raw: dict, source: str, model_ids: set[str]) -> tuple[PlannerSpec, ...]:
    """[[planners]], each row's keys, model and numbers checked before anything runs."""
    rows = raw.get("planners", [])
    if not isinstance(rows, list):
        raise TrajmoeError(f"{source}: planners must be an array of tables ([[planners]])")
    out, seen = [], set(model_ids)
    names = [f.name for f in dataclasses.fields(PlannerSpec)]
    for i, row in enumerate(rows):
        where = f"{source}: [[planners]] entry {i + 1}"
        if not isinstance(row, dict):
            raise TrajmoeError(f"{where} must be a table")
        check_keys(row, names, f"[[planners]] entry {i + 1}", source)
        pid, mid = row.get("id"), row.get("model")
        if not isinstance(pid, str) or not pid:
            raise TrajmoeError(f"{where} needs an id")
        if pid in seen:
            raise TrajmoeError(f"{where}: id {pid!r} is already a row's")
        seen.add(pid)
        if mid not in model_ids and mid != ORACLE:
            raise TrajmoeError(f"{where} ({pid!r}): model must name a [[models]] row (rows: "
                               f"{', '.join(sorted(model_ids))}) or be {ORACLE!r}, got {mid!r}")
        spec = PlannerSpec(**row)
        if mid == ORACLE and spec.replan_every is None:
            raise TrajmoeError(f"{where} ({pid!r}): an {ORACLE!r} planner needs replan_every "
                               "(without it, it is the oracle's row)")
        if not isinstance(spec.candidates, int) or isinstance(spec.candidates, bool) \
                or spec.candidates < 1:
            raise TrajmoeError(f"{where} ({pid!r}): candidates must be an integer >= 1, got "
                               f"{spec.candidates!r}")
        p = spec.min_probability
        if not isinstance(p, int | float) or isinstance(p, bool) or not 0 <= p <= 1:
            raise TrajmoeError(f"{where} ({pid!r}): min_probability must be in [0, 1], got "
                               f"{p!r}")
        every = spec.replan_every
        if every is not None and (not isinstance(every, int | float) or isinstance(every, bool)
                                  or not 0 < every < float("inf")):
            raise TrajmoeError(f"{where} ({pid!r}): replan_every must be a positive number of "
                               f"seconds, got {every!r}")
        if spec.solver not in SOLVERS:
            raise TrajmoeError(f"{where} ({pid!r}): solver must be one of "
                               f"{', '.join(SOLVERS)}, got {spec.solver!r}")
        cap = spec.replan_iterations
        if not isinstance(cap, int) or isinstance(cap, bool) or cap < 1:
            raise TrajmoeError(f"{where} ({pid!r}): replan_iterations must be an integer >= 1, "
                               f"got {cap!r}")
        if not isinstance(spec.memory, bool):
            raise TrajmoeError(f"{where} ({pid!r}): memory must be true or false, got "
                               f"{spec.memory!r}")
        if spec.memory and (mid == ORACLE or spec.solver != "ipopt"):
            raise TrajmoeError(f"{where} ({pid!r}): memory needs a model's guesses polished by "
                               "IPOPT (not an oracle row, not FATROP)")
        out.append(spec)
    return tuple(out)


def _data_section(raw: dict, source: str) -> DataSettings:
    """[data], checked by the generator's own checks before anything runs."""
    data = _section(DataSettings, raw, "data", source)
    shared = dataclasses.replace(data, train_cold_fraction=None, validation_cold_fraction=None)
    for where, settings, split in (("", shared, "train"),
                                   ("train_cold_fraction: ", data, "train"),
                                   ("validation_cold_fraction: ", data, "validation")):
        try:
            settings.generator(split)
        except TrajmoeError as exc:
            raise TrajmoeError(f"{source}: [data] {where}{exc}") from None
    return data


def _rl_section(raw: dict, source: str) -> RLSettings | None:
    if "rl" not in raw:
        return None
    rl = _section(RLSettings, raw, "rl", source)
    for key in ("steps", "n_envs"):
        value = getattr(rl, key)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise TrajmoeError(f"{source}: [rl] {key} must be a positive integer, got {value!r}")
    return RLSettings(tuple(rl.regions), rl.steps, rl.n_envs)


def _robustness_section(raw: dict, source: str, model_ids: set[str]) -> RobustnessSettings | None:
    """[robustness], its families, ranges and models checked before anything runs."""
    from tracking.perturbations import FAMILIES, check_ranges, family

    if "robustness" not in raw:
        return None
    r = _section(RobustnessSettings, raw, "robustness", source)
    where = f"{source}: [robustness]"
    for key in ("families", "models"):
        value = getattr(r, key)
        if not (isinstance(value, list | tuple) and all(isinstance(v, str) for v in value)):
            raise TrajmoeError(f"{where} {key} must be a list of names, got {value!r}")
    if not r.families:
        raise TrajmoeError(f"{where} families is empty (known: {', '.join(FAMILIES)})")
    for key in ("grid", "draws", "failures_logged"):
        value = getattr(r, key)
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise TrajmoeError(f"{where} {key} must be an integer >= 0, got {value!r}")
    if r.states is not None and (not isinstance(r.states, int) or isinstance(r.states, bool)
                                 or r.states < 1):
        raise TrajmoeError(f"{where} states must be a positive integer, got {r.states!r}")
    if r.grid + r.draws < 1:
        raise TrajmoeError(f"{where} needs grid + draws >= 1 values per split")
    if not isinstance(r.ranges, dict):
        raise TrajmoeError(f"{where} ranges must be a table of families")
    try:
        for name in r.ranges:
            if name not in r.families:
                raise TrajmoeError(f"{source}: [robustness.ranges] {name}: not one of the "
                                   f"families studied ({', '.join(r.families)})")
        for name in r.families:
            given = r.ranges.get(name, {})
            if name not in FAMILIES:  # a system's own edit: checked with the system
                check_keys(given, ("in_range", "extreme"), f"[robustness.ranges] {name}", source)
                continue
            fam = family(name)
            check_keys(given, ("in_range", "extreme"), f"[robustness.ranges] {name}", source)
            check_ranges(fam, given.get("in_range", fam.in_range),
                         given.get("extreme", fam.extreme))
    except TrajmoeError as exc:
        raise TrajmoeError(str(exc) if str(exc).startswith(source) else f"{where}: {exc}") \
            from None
    for mid in r.models:
        if mid not in model_ids:
            raise TrajmoeError(f"{where} models: no [[models]] row {mid!r} (rows: "
                               f"{', '.join(sorted(model_ids))})")
    if len(set(r.families)) != len(r.families):
        raise TrajmoeError(f"{where} families lists a family twice")
    return dataclasses.replace(r, families=tuple(r.families), models=tuple(r.models))
