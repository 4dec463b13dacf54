"""Dataset generation: the driver behind ``trajmoe generate``.

Deterministic, resumable, parallel. The work directory ``DIR/.work`` holds ``run.json`` (what is
being generated: a rerun must ask for the same thing) and one sub-directory per phase (cold
starts, then sweeps) with one atomically written shard per task, plus ``phase-XX.json`` once a
phase is complete. A rerun after a kill skips every finished shard and phase. The final shards
and ``manifest.json`` (written last, the commit point) replace the work directory.

How the optimum is searched for is one object, ``GeneratorSettings``: ``generate``'s
``settings``, built alike from ``trajmoe generate``'s flags and an experiment's ``[data]``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import os
import platform
import shutil
import sys
import time
from dataclasses import dataclass

import numpy as np

from optimal_control import dataset as ds_mod
from optimal_control import solve
from optimal_control.dataset import DatasetError, write_arrays
from optimal_control.errors import PreflightError, TrajmoeError
from optimal_control.files import TMP_PREFIX, atomic_path, atomic_write_json, package_versions
from optimal_control.ocp import COLD_OPTIONS, WARM_OPTIONS
from optimal_control.system import FILL_MODES

WORK = ".work"
DEFAULT_PER_CLASS = 2  # candidates per expert class in the fill and sweeps of large sets
STATE_KEYS = ("z", "lam_x", "lam_g", "cost", "goal", "start", "converged", "source_sweep",
              "source_neighbour", "changed", "n_warm", "warm_iterations", "warm_failed",
              "warm_time", "start_status", "start_iterations", "start_cost", "start_time")
# a new run of at least this many samples is preflighted (a few of its states solved and tracked)
PREFLIGHT_MIN_N = 100
# what a manifest's "versions" records, beside Python
DATASET_PACKAGES = ("trajmoe", "casadi", "mujoco", "numpy", "scipy", "pyarrow", "scikit-learn")


def default_shard_size(n: int, workers: int = 1) -> int:
    """Rows per shard: about n / 24, between 16 and 500, and at most n / ``workers`` (at least
    1) so that a small set still gives every worker a shard. ``generate`` uses it for a new
    directory only: a rerun or a resume keeps the size the directory recorded, and no sample's
    data depends on it (each phase reads only the previous one)."""
    size = int(min(500, max(16, math.ceil(n / 24))))
    return max(1, min(size, math.ceil(n / max(1, workers))))


@dataclass(frozen=True)
class GeneratorSettings:
    """How ``generate`` searches every sample's global optimum (``trajmoe generate``'s search
    flags, an experiment's ``[data]`` table). None: the system's own value
    (``system.sampling``), resolved for a set of n samples by ``resolved``. The checks that
    need no system run when the settings are made.

    Args:
        neighbours: Neighbours each sample is re-solved from in a sweep (``--neighbours``).
        max_sweeps: Cap of each run of sweeps (``--max-sweeps``); default the system's
            ``Sampling.max_sweeps``.
        cold_fraction: Share of the samples solved from every cold start, in (0, 1]
            (``--cold-fraction``); the rest are filled warm from them, then everything is
            swept. Default all when n is at most the system's ``Sampling.cold_samples``, else a
            seeded subset of that many.
        fill_neighbours: Nearest solved samples each sample outside the cold subset is first
            solved warm from (``--fill-neighbours``; all cold starts when none converges).
        per_class: In the fill and the sweeps, at most this many candidate neighbours of each
            expert class, nearest first; 0: all (``--per-class``). Default the system's
            ``Sampling.per_class``, or 2, when a cold subset is used, else 0.
        fill: ``"nearest"`` (from the cold-solved samples) or ``"waves"`` (outward from them,
            each wave from the samples solved before it) (``--fill``); default the system's.
        recheck: Rugged expert classes: once the sweeps stop, their samples get those classes'
            cold starts and the sweeps go on (``--recheck``); default the system's, ``()``
            none.
        smooth: Expert classes whose samples the sweeps re-solve only from neighbours of other
            classes (``--smooth``); default the system's, ``()`` none.
        shard_size: Rows per shard (one task each); default ``default_shard_size(n, workers)``,
            and a rerun keeps the size its directory recorded. No sample's data depends on it.
        jit: Compile the NLP with gcc (``--no-codegen``: False); recorded with the dataset.
    """

    neighbours: int = 8
    max_sweeps: int | None = None
    cold_fraction: float | None = None
    fill_neighbours: int = 8
    per_class: int | None = None
    fill: str | None = None
    recheck: tuple[int, ...] | None = None
    smooth: tuple[int, ...] | None = None
    shard_size: int | None = None
    jit: bool = True

    def __post_init__(self):
        def integer(name, minimum, optional=True):
            v = getattr(self, name)
            if v is None and optional:
                return
            if not isinstance(v, numbers.Integral) or isinstance(v, bool) or v < minimum:
                flag = "" if name == "shard_size" else f" (--{name.replace('_', '-')})"
                raise TrajmoeError(f"{name}{flag} must be an integer >= {minimum}, got {v!r}")
            object.__setattr__(self, name, int(v))

        integer("neighbours", 0, optional=False)
        integer("max_sweeps", 0)
        integer("fill_neighbours", 1, optional=False)
        integer("per_class", 0)
        integer("shard_size", 1)
        cf = self.cold_fraction
        if cf is not None:
            if not isinstance(cf, numbers.Real) or isinstance(cf, bool) or not 0.0 < cf <= 1.0:
                raise TrajmoeError(f"cold_fraction (--cold-fraction) must be in (0, 1], got "
                                   f"{cf!r}")
            object.__setattr__(self, "cold_fraction", float(cf))
        if self.fill is not None and self.fill not in FILL_MODES:
            raise TrajmoeError(f"fill (--fill) must be one of {', '.join(FILL_MODES)}, got "
                               f"{self.fill!r}")
        for name in ("recheck", "smooth"):
            classes = getattr(self, name)
            if classes is None:
                continue
            if isinstance(classes, (str, bytes)) or not all(
                    isinstance(c, numbers.Integral) and not isinstance(c, bool) and c >= 0
                    for c in _iterable(classes)):
                raise TrajmoeError(f"{name} (--{name}) must be expert classes (integers >= 0), "
                                   f"got {classes!r}")
            object.__setattr__(self, name, tuple(sorted({int(c) for c in classes})))
        if not isinstance(self.jit, bool):
            raise TrajmoeError(f"jit must be true or false, got {self.jit!r}")
        if self.recheck and self.smooth and set(self.recheck) & set(self.smooth):
            self._overlap(self.recheck, self.smooth)

    @staticmethod
    def _overlap(recheck, smooth):
        raise TrajmoeError(f"recheck and smooth (--recheck, --smooth) share classes "
                           f"{sorted(set(recheck) & set(smooth))}: a class is rugged or smooth")

    def resolved(self, system, n: int) -> GeneratorSettings:
        """These settings for ``system``'s set of ``n`` samples: every None but ``shard_size``
        replaced by the system's value (``system.sampling``), the classes checked against the
        system's."""
        sampling = system.sampling
        recheck = tuple(sampling.recheck if self.recheck is None else self.recheck)
        smooth = tuple(sampling.smooth if self.smooth is None else self.smooth)
        for name, classes in (("recheck", recheck), ("smooth", smooth)):
            if not all(0 <= c < system.n_experts for c in classes):
                raise TrajmoeError(f"{name} (--{name}): {system.name!r} has expert classes 0.."
                                   f"{system.n_experts - 1}, got {', '.join(map(str, classes))}")
        if set(recheck) & set(smooth):
            self._overlap(recheck, smooth)
        cold_fraction = (min(1.0, sampling.cold_samples / n) if self.cold_fraction is None
                         else self.cold_fraction)
        per_class = self.per_class
        if per_class is None:
            per_class = 0 if cold_fraction >= 1.0 else (
                DEFAULT_PER_CLASS if sampling.per_class is None else sampling.per_class)
        return dataclasses.replace(
            self, cold_fraction=cold_fraction, per_class=per_class, recheck=recheck,
            smooth=smooth, fill=self.fill or sampling.fill,
            max_sweeps=sampling.max_sweeps if self.max_sweeps is None else self.max_sweeps)


def _iterable(value):
    try:
        return list(value)
    except TypeError:
        return [value]  # not iterable: reported as it is


class _Progress:
    def __init__(self, enabled: bool, total: int, desc: str, initial: int = 0):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit="sample",
                            dynamic_ncols=True, file=sys.stderr, smoothing=0.05)

    def update(self, k: int, **postfix):
        if self.bar is not None:
            self.bar.update(k)
            if postfix:
                self.bar.set_postfix(postfix, refresh=False)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def generate(spec: str, out: str, *, split: str = "train", n: int | None = None, seed: int = 0,
             workers: int | None = 1, backend: str = "local", address: str | None = None,
             settings: GeneratorSettings | None = None, progress: bool = True,
             preflight: bool = True, **search):
    """Generate (or resume, or find complete) the dataset of system ``spec`` into ``out``.

    ``settings``: how every sample's optimum is searched for (``GeneratorSettings``; by default
    the system's own ``Sampling``). ``**search``: its fields as keywords instead
    (``generate(..., per_class=1)`` is ``settings=GeneratorSettings(per_class=1)``), not both.
    ``workers``: processes (local; default 1) or Ray CPUs (default every CPU of the cluster).

    Phases: every cold start on a subset (``cold_fraction``) of the samples, the others filled
    warm from it (``fill``, ``fill_neighbours``), then neighbour sweeps (``neighbours``,
    ``max_sweeps``, ``per_class``, ``smooth``) and, with ``recheck`` classes, a recheck and
    sweeps again: ``GeneratorSettings`` has each one's meaning.

    ``preflight``: before a new run of at least ``PREFLIGHT_MIN_N`` samples, solve and track
    a few of its states (``tracking.physics_check.preflight``) and stop with the diagnosis,
    writing nothing, when even their exact solutions cannot be tracked (PreflightError).

    Returns the loaded Dataset. Raises TrajmoeError for user errors (unknown system, bad
    arguments, a directory that holds something else).
    """
    from optimal_control.backends import make_backend
    from optimal_control.registry import get_system

    if search:
        known = {f.name for f in dataclasses.fields(GeneratorSettings)}
        if set(search) - known:
            raise TypeError(f"generate() got unexpected keyword arguments "
                            f"{sorted(set(search) - known)}")
        if settings is not None:
            raise TypeError("generate() takes settings= or GeneratorSettings' fields as keywords, "
                            "not both")
        settings = GeneratorSettings(**search)
    elif settings is None:
        settings = GeneratorSettings()
    if split not in ("train", "validation"):
        raise TrajmoeError(f"--split must be train or validation, got {split!r}")
    if n is not None and n < 1:
        raise TrajmoeError(f"--n must be >= 1, got {n}")
    if workers is None:  # local: 1 process; ray: every CPU of the cluster
        workers = 1 if backend == "local" else 0
    elif workers < 1:
        raise TrajmoeError(f"--workers must be >= 1, got {workers}")
    system = get_system(spec)
    P = np.asarray(system.parameters(split, n, seed), dtype=float)
    n = len(P)
    opts = settings.resolved(system, n)
    backend_obj = make_backend(backend, workers, address)  # validates before anything is written
    partial = opts.cold_fraction < 1.0
    # a Ray cluster's CPUs are counted only once it is up: its shards are sized by n alone
    shard_size = opts.shard_size or default_shard_size(n, workers or 1)
    config = {
        "system": system.name, "system_spec": spec, "settings_hash": system.settings_hash(),
        "settings_parts": system.settings_parts(),
        "split": split, "n": n, "seed": int(seed),
        "generator": {"neighbours": opts.neighbours, "max_sweeps": opts.max_sweeps,
                      "shard_size": shard_size, "improve_rtol": solve.IMPROVE_RTOL,
                      "cold_fraction": opts.cold_fraction,
                      "fill_neighbours": opts.fill_neighbours if partial else None,
                      "codegen": opts.jit},
    }
    if opts.per_class:  # absent when unlimited (datasets made before the option stay valid)
        config["generator"]["per_class"] = opts.per_class
    if partial and opts.fill != "nearest":  # absent for the original fill, likewise
        config["generator"]["fill"] = opts.fill
    if opts.recheck:  # likewise
        config["generator"]["recheck"] = list(opts.recheck)
    if opts.smooth:  # likewise
        config["generator"]["smooth"] = list(opts.smooth)
    auto_shards = opts.shard_size is None
    out = os.fspath(out)
    if not out:
        raise TrajmoeError("--out must not be empty")
    if os.path.exists(out) and not os.path.isdir(out):
        raise TrajmoeError(f"--out {out!r} is a file; pass a directory")
    work = os.path.join(out, WORK)
    run_path = os.path.join(work, "run.json")
    if os.path.exists(os.path.join(out, ds_mod.MANIFEST)):
        manifest = ds_mod.read_manifest(out)
        if manifest.get("system") == system.name:
            ds_mod.check_same_system(f"dataset {out!r}", manifest, system)
        config = _recorded_shard_size(manifest, config, auto_shards)
        if _same(manifest, config):
            shutil.rmtree(work, ignore_errors=True)  # a kill between manifest and cleanup
            return ds_mod.load_dataset(out, system=system)
        raise DatasetError(
            f"{out!r} already holds a different dataset ({_describe(manifest)}): "
            f"{_differences(config, manifest, auto_shards)}; choose another --out or delete it")
    lock = _lock(work, out) if os.path.isdir(work) else None  # one writer per directory
    if os.path.exists(run_path):
        try:
            with open(run_path, encoding="utf-8") as fh:
                previous = json.load(fh)
            if not isinstance(previous, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{run_path} is corrupted ({exc}); delete {out!r} and rerun "
                               "the command") from None
        if previous.get("system") == system.name:
            ds_mod.check_same_system(f"the unfinished run in {out!r}", previous, system)
        config = _recorded_shard_size(previous, config, auto_shards)
        if not _same(previous, config):
            raise DatasetError(
                f"{out!r} holds an unfinished run of something else ({_describe(previous)}): "
                f"{_differences(config, previous, auto_shards)}; rerun that command to finish "
                f"it, or choose another --out")
    elif os.path.isdir(out) and os.listdir(out):
        raise DatasetError(f"{out!r} exists and is not a trajmoe dataset directory; "
                           f"choose an empty or new --out")
    t_start = time.time()  # the compiler and the preflight count in the run's wall time
    library = _compile(system, opts.jit, progress)
    if preflight and not os.path.exists(run_path) and n >= PREFLIGHT_MIN_N:
        _preflight(system, P, library, workers or 2, progress)
    try:
        os.makedirs(work, exist_ok=True)
    except OSError as exc:
        raise TrajmoeError(f"cannot create --out {out!r}: {exc.strerror}; choose a writable "
                           "directory") from None
    if lock is None:  # held until this function returns or the process dies
        lock = _lock(work, out)
    if not os.path.exists(run_path):
        atomic_write_json(run_path, config)
    for root, _, files in os.walk(out):  # leftovers of writes a kill interrupted
        for fname in files:
            if fname.startswith(TMP_PREFIX):
                os.unlink(os.path.join(root, fname))

    clock = _Clock(work)
    clock.t0 = t_start
    shard_size = config["generator"]["shard_size"]  # perhaps the one the directory recorded
    shards = [np.arange(s, min(n, s + shard_size)) for s in range(0, n, shard_size)]
    subset = solve.cold_subset(n, opts.cold_fraction, seed)
    nbrs = solve.neighbour_graph(system, P, opts.neighbours)
    if not partial:
        wave = np.zeros(n, dtype=np.int64)
    elif opts.fill == "waves":
        graph = nbrs if opts.fill_neighbours == opts.neighbours else solve.neighbour_graph(
            system, P, opts.fill_neighbours)
        wave = solve.fill_waves(subset, graph)
    else:
        wave = np.where(subset, 0, 1)
    plan = _Plan(wave, opts.fill_neighbours, opts.per_class, opts.recheck, opts.smooth)

    with backend_obj as be:
        # the state after the last phase, kept in memory from phase to phase (read from disk
        # only when resuming), and its expert labels (for the per-class candidate limit)
        state = labels = None
        phase = 0
        sweeps = []
        fills = []
        recheck_summary = None
        kinds = []
        series = 0  # sweeps since the fill or the recheck
        eval_warnings = dict.fromkeys(solve.EVAL_WARNINGS, 0)
        while True:
            summary_path = os.path.join(work, f"phase-{phase:02d}.json")
            pdir = os.path.join(work, f"phase-{phase:02d}")
            if os.path.exists(summary_path):
                with open(summary_path, encoding="utf-8") as fh:
                    summary = json.load(fh)
                state = labels = None  # loaded lazily when the next phase needs it
            else:
                if phase > 0 and state is None:
                    state = _load_phase(os.path.join(work, f"phase-{phase - 1:02d}"), shards)
                if phase > 0 and plan.needs_labels and labels is None:
                    labels = _labels(system, state)
                summary, after = _run_phase(be, phase, spec, library, P, shards, state, labels,
                                            nbrs, system, pdir, clock, progress, plan)
                atomic_write_json(summary_path, summary)
                if plan.needs_labels:
                    labels = _labels(system, after, state, labels)
                state = after
            kind = plan.kind(phase)
            kinds.append(kind)
            for key in eval_warnings:  # phases of older versions counted no Inf warnings
                eval_warnings[key] += int(summary.get(f"{key}_warnings_this_session", 0))
            if kind == "sweep":
                sweeps.append(summary)
                series += 1
            elif kind == "fill":
                fills.append(summary)
            elif kind == "recheck":
                recheck_summary = summary
                series = 0
            if kind == "sweep" and (series >= opts.max_sweeps or summary["improved"] == 0):
                if not plan.recheck or plan.recheck_phase is not None:
                    break
                plan.recheck_phase = phase + 1
            if kind == "recheck" and summary["improved"] == 0:
                break
            if opts.max_sweeps == 0 and phase == plan.n_fill:
                break
            phase += 1
        if state is None:
            state = _load_phase(os.path.join(work, f"phase-{phase:02d}"), shards)
        cold = _load_phase(os.path.join(work, "phase-00"), shards, ("converged",))
        manifest = _finalize(out, system, config, P, shards, state, sweeps, clock, backend,
                             be.workers, library, int(cold["converged"].sum()),
                             int(subset.sum()), fills, eval_warnings, kinds, recheck_summary)
    shutil.rmtree(work, ignore_errors=True)
    del manifest
    return ds_mod.load_dataset(out, system=system)


def _lock(work: str, out: str):
    """An exclusive lock on the work directory (released by the OS when the process dies)."""
    import fcntl

    fh = open(os.path.join(work, "lock"), "a+")  # noqa: SIM115
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise DatasetError(f"another `trajmoe generate` is writing {out!r}; wait for it or stop "
                           f"it first") from None
    return fh


class _Plan:
    """The phases of a run: cold starts (``wave`` 0), the fill waves 1 .. n_fill, sweeps, and,
    with ``recheck`` classes, once the sweeps stop: a recheck, then sweeps again."""

    def __init__(self, wave, fill_k, per_class, recheck=(), smooth=()):
        self.wave, self.fill_k, self.per_class = wave, fill_k, per_class
        self.recheck, self.smooth = tuple(recheck), tuple(smooth)
        self.subset = wave == 0
        self.n_fill = int(wave.max())
        self.recheck_phase = None  # known when the first sweeps stop

    @property
    def needs_labels(self) -> bool:
        return bool(self.per_class or self.recheck or self.smooth)

    def kind(self, phase: int) -> str:
        if phase == 0:
            return "cold"
        if phase <= self.n_fill:
            return "fill"
        return "recheck" if phase == self.recheck_phase else "sweep"

    def sweep(self, phase: int) -> int:
        """The sweep's number, counted over the whole run."""
        after = self.recheck_phase is not None and phase > self.recheck_phase
        return phase - self.n_fill - int(after)

    def solved_by(self, phase: int) -> np.ndarray:
        """The samples solved once ``phase`` is done."""
        return self.wave <= phase

    def fill_starts(self, system, P, state, labels) -> dict[int, set[int]]:
        """{sample: the neighbours its fill wave solved it from}, recomputed from the state
        after the fill: a wave changes only its own samples, so every wave's sources (their
        solutions and labels) are still those it saw."""
        seen: dict[int, set[int]] = {}
        for w in range(1, self.n_fill + 1):
            rows = np.flatnonzero(self.wave == w)
            pos, nb = solve.fill_pairs(system, P, self.wave < w, self.wave == w,
                                       state["converged"], rows, self.fill_k, labels,
                                       self.per_class)
            for p, j in zip(pos, nb, strict=True):
                seen.setdefault(int(rows[p]), set()).add(int(j))
        return seen


def _fill_summary(fills: list[dict]) -> dict | None:
    """The manifest's ``fill``: the fill phase's summary; of several waves, their totals and
    the list."""
    if len(fills) <= 1:
        return fills[0] if fills else None
    out = {"phase": [f["phase"] for f in fills], "kind": "fill", "failed": fills[-1]["failed"],
           "warm_solves_total": fills[-1]["warm_solves_total"]}
    for key in ("solves_this_session", "session_s", "nan_warnings_this_session",
                "inf_warnings_this_session"):
        out[key] = sum(f.get(key, 0) for f in fills)
    out["waves"] = fills
    return out


REQUEST_KEYS = ("system", "split", "n", "seed", "generator")
# what a generator setting absent from a record means (datasets made before it stay valid)
ABSENT = {"per_class": 0, "fill": "nearest", "recheck": [], "smooth": []}


def _same(a: dict, b: dict) -> bool:
    """Same request (the system itself is compared by ``dataset.check_same_system``)."""
    return all(a.get(k) == b.get(k) for k in REQUEST_KEYS)


def _recorded_shard_size(recorded: dict, config: dict, auto: bool) -> dict:
    """``config`` with the shard size that ``recorded`` (a manifest or run.json) holds, when the
    size was not asked for (``auto``) and nothing else differs: the automatic size depends on
    the worker count, and a rerun on other workers must find, or resume, the same dataset."""
    generator = recorded.get("generator")
    size = generator.get("shard_size") if isinstance(generator, dict) else None
    if not auto or not isinstance(size, int) or isinstance(size, bool) or size < 1:
        return config
    candidate = {**config, "generator": {**config["generator"], "shard_size": size}}
    return candidate if _same(recorded, candidate) else config


def _describe(recorded: dict) -> str:
    return (f"{recorded.get('system')} {recorded.get('split')} n={recorded.get('n')} "
            f"seed={recorded.get('seed')}")


def _differences(asked: dict, recorded: dict, auto_shards: bool) -> str:
    """What of the request ``asked`` differs from ``recorded``, in one line: "n is 5 here, 48
    there; max_sweeps is 6 here, 3 there". An automatic shard size is left out when other
    settings differ (it follows from n and the workers)."""
    def show(v):
        return "none" if v is None else v if isinstance(v, str) else json.dumps(v)

    found = [(k, asked.get(k), recorded.get(k)) for k in REQUEST_KEYS[:-1]
             if asked.get(k) != recorded.get(k)]
    a, r = (d.get("generator") if isinstance(d.get("generator"), dict) else {}
            for d in (asked, recorded))
    found += [(k, a.get(k, ABSENT.get(k)), r.get(k, ABSENT.get(k))) for k in sorted({*a, *r})
              if a.get(k, ABSENT.get(k)) != r.get(k, ABSENT.get(k))]
    if auto_shards and len(found) > 1:
        found = [f for f in found if f[0] != "shard_size"]
    return "; ".join(f"{k} is {show(x)} here, {show(y)} there" for k, x, y in found) or \
        "the generator's settings differ"


def _compile(system, jit: bool, progress: bool) -> str | None:
    """The system's NLP library (compiled once per machine), or None without ``jit``."""
    if not jit:
        return None
    from optimal_control.ocp import compile_library

    def announce():
        if progress:
            print(f"compiling the NLP of {system.name!r} with gcc (up to a few minutes, "
                  "once per machine)…", file=sys.stderr, flush=True)

    return compile_library(system, on_compile=announce)


def _preflight(system, P, library, workers: int, progress: bool) -> None:
    """Solve and track the first ``PREFLIGHT_STATES`` states before anything is written;
    PreflightError with the diagnosis when even the oracle cannot be tracked."""
    from optimal_control.ocp import Transcription
    from tracking.physics_check import PREFLIGHT_STATES, preflight

    if progress:
        print(f"preflight: solving and tracking {PREFLIGHT_STATES} of the states "
              "(--no-preflight skips it)…", file=sys.stderr, flush=True)
    with solve.counted_eval_warnings():
        check = preflight(system, P[:PREFLIGHT_STATES], workers=workers,
                          transcription=Transcription(system, library=library))
    if progress or not check["ok"]:
        for line in [check["summary"], *check["lines"]]:
            print(line, file=sys.stderr, flush=True)
    if not check["ok"]:
        raise PreflightError(f"{check['summary']}: the dataset would train models that cannot "
                             "be tracked; nothing was written (--no-preflight goes on)")


class _Clock:
    """Wall time accumulated over every process that worked on a run (survives kills)."""

    def __init__(self, work: str):
        self.path = os.path.join(work, "elapsed.json")
        self.base = 0.0
        if os.path.exists(self.path):
            try:
                with open(self.path, encoding="utf-8") as fh:
                    self.base = float(json.load(fh)["elapsed_s"])
            except (OSError, ValueError, KeyError):
                self.base = 0.0
        self.t0 = time.time()

    def total(self) -> float:
        return self.base + time.time() - self.t0

    def save(self):
        atomic_write_json(self.path, {"elapsed_s": self.total()})


def _shard_path(pdir: str, s: int) -> str:
    return os.path.join(pdir, f"shard-{s:05d}.parquet")


def _load_phase(pdir: str, shards, keys=STATE_KEYS, first: int = 0) -> dict:
    """The state of ``shards`` (shard numbers from ``first``) as a phase left it on disk."""
    parts = [ds_mod.parquet_to_arrays(_shard_path(pdir, first + s), list(keys))
             for s in range(len(shards))]
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def _shard_ok(path: str, rows: np.ndarray) -> bool:
    if not os.path.exists(path):
        return False
    try:
        idx = ds_mod.parquet_to_arrays(path, ["index"])["index"]
    except Exception:
        return False
    return np.array_equal(idx, rows)


def _run_phase(be, phase, spec, library, P, shards, prev, labels, nbrs, system, pdir, clock,
               progress, plan):
    """Run one phase over every shard not yet written; returns (summary, the state after it).

    Only shards with work go to the workers, those with the most first (a shorter tail). The
    others carry their state over: a hard link to the previous phase's file when it is
    unchanged, else written here."""
    os.makedirs(pdir, exist_ok=True)
    prev_dir = os.path.join(os.path.dirname(pdir), f"phase-{phase - 1:02d}")
    todo = [s for s, rows in enumerate(shards) if not _shard_ok(_shard_path(pdir, s), rows)]
    kind = plan.kind(phase)
    solved = plan.solved_by(phase)
    # the bar counts the samples this phase solves: in a cold phase only the subset, in a fill
    # wave that wave, in a recheck its classes' samples
    counted = solved & (plan.wave >= phase) if kind != "sweep" else np.ones(len(P), dtype=bool)
    parts: dict[int, dict] = {}
    if kind == "cold":
        # every shard goes to a worker (one without cold samples gets its empty state there)
        work = {s: 1 + int(plan.subset[shards[s]].sum()) for s in todo}

        def task(s, rows):
            return {"phase": 0, "kind": "cold", "spec": spec, "library": library,
                    "indices": rows, "P": P[rows], "solve_mask": plan.subset[rows]}
        desc = "cold starts" if plan.n_fill == 0 else f"cold starts (a subset of {len(P)})"
    else:
        if kind == "recheck":
            targets = np.isin(labels, plan.recheck) & prev["converged"]
            counted = targets
            pos = nb = []
            has_work = targets
            desc = f"recheck of classes {', '.join(map(str, plan.recheck))}"
        elif kind == "fill":
            source, targets = plan.wave < phase, plan.wave == phase
            pos, nb = solve.fill_pairs(system, P, source, targets, prev["converged"],
                                       np.arange(len(P)), plan.fill_k, labels, plan.per_class)
            # a target without a converged neighbour still needs the worker (its cold starts)
            has_work = targets
            desc = ("fill from cold neighbours" if plan.n_fill == 1
                    else f"fill wave {phase}/{plan.n_fill}")
        else:
            # the first sweep skips the starts the fill already solved from (unchanged since)
            seen = plan.fill_starts(system, P, prev, labels) if plan.sweep(phase) == 1 else None
            pos, nb = solve.sweep_pairs(prev, nbrs, np.arange(len(P)), labels, plan.per_class,
                                        seen, plan.smooth)
            has_work = np.zeros(len(P), dtype=bool)
            desc = f"sweep {plan.sweep(phase)}"
        pos, nb = np.asarray(pos, dtype=np.int64), np.asarray(nb, dtype=np.int64)
        shard_of = pos // len(shards[0])
        work = {s: int((shard_of == s).sum()) + int(has_work[shards[s]].any()) for s in todo}

        def task(s, rows):
            mine = shard_of == s
            t = {"phase": phase, "kind": kind, "spec": spec, "library": library,
                 "indices": rows, "P": P[rows],
                 "state": {key: prev[key][rows] for key in STATE_KEYS},
                 "candidates": solve.gather_candidates(prev, pos[mine] - rows[0], nb[mine])}
            if kind == "fill":
                t["fill_mask"] = targets[rows]
            elif kind == "recheck":
                t["recheck_mask"], t["classes"] = targets[rows], plan.recheck
            return t

        for s in [s for s in todo if not work[s]]:  # nothing to solve: the state carries over
            rows = shards[s]
            part = {key: prev[key][rows] for key in STATE_KEYS}
            # what a worker would set: a fill marks every converged sample changed, the others
            # only what improved
            part["changed"] = part["converged"].copy() if kind == "fill" else \
                np.zeros(len(rows), dtype=bool)
            path = _shard_path(pdir, s)
            if np.array_equal(part["changed"], prev["changed"][rows]):
                _link(_shard_path(prev_dir, s), path)
            else:
                write_arrays(path, {"index": rows, **part})
            parts[s] = part
    done_rows = sum(int(counted[shards[s]].sum()) for s in set(range(len(shards))) - set(todo))
    busy = sorted((s for s in todo if work[s]), key=lambda s: -work[s])
    bar = _Progress(progress, int(counted.sum()), desc, initial=done_rows)
    bar.update(sum(int(counted[shards[s]].sum()) for s in parts))
    failed = solves = 0
    eval_warnings = dict.fromkeys(solve.EVAL_WARNINGS, 0)
    t0 = time.time()
    for res in be.imap_unordered(solve.run_task, (task(s, shards[s]) for s in busy)):
        for key in eval_warnings:
            eval_warnings[key] += int(res.get(f"{key}_warnings", 0))
        s = int(res["index"][0]) // len(shards[0])
        parts[s] = {key: res[key] for key in STATE_KEYS}
        write_arrays(_shard_path(pdir, s), {"index": res["index"], **parts[s]})
        clock.save()
        failed += int((~res["converged"] & solved[res["index"]]).sum())
        solves += int((res["start_status"] != solve.NOT_TRIED).sum())  # cold solves
        if phase > 0:
            solves += int(res["n_warm"].sum() - prev["n_warm"][res["index"]].sum())
            solves -= int((prev["start_status"][res["index"]] != solve.NOT_TRIED).sum())
        bar.update(int(counted[res["index"]].sum()), failed=failed)
    bar.close()
    for s in set(range(len(shards))) - set(parts):  # written by an earlier process (a killed run)
        parts[s] = _load_phase(pdir, [shards[s]], first=s)
    state = {key: np.concatenate([parts[s][key] for s in range(len(shards))])
             for key in STATE_KEYS}
    # counts over the whole phase (also the shards done by an earlier process)
    summary = {"phase": phase, "kind": kind,
               "failed": int((~state["converged"] & solved).sum()),
               "improved": int(state["changed"].sum()) if kind in ("sweep", "recheck") else None,
               "solves_this_session": solves, "session_s": time.time() - t0,
               **{f"{key}_warnings_this_session": c for key, c in eval_warnings.items()}}
    if phase > 0:
        summary["warm_solves_total"] = int(state["n_warm"].sum())
    if kind == "sweep":
        summary["sweep"] = plan.sweep(phase)
    return summary, state


def _link(src: str, dst: str):
    """``dst`` as a hard link to ``src`` (a copy where links are not possible), atomically."""
    with atomic_path(dst) as tmp:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)


def _labels(system, state, before=None, labels=None) -> np.ndarray:
    """Expert labels of ``state``'s solutions; given the state ``before`` and its ``labels``,
    only the rows whose solution changed are labelled again."""
    if before is None or labels is None:
        return solve.state_labels(system, state)
    moved = ((state["z"] != before["z"]).any(axis=1)
             | (state["converged"] != before["converged"]))
    out = labels.copy()
    if moved.any():
        out[moved] = solve.state_labels(system, {k: state[k][moved] for k in ("z", "converged")})
    return out


def _plain(opts: dict) -> dict:
    return {k: v for k, v in opts.items() if isinstance(v, (str, int, float, bool))}


def _finalize(out, system, config, P, shards, state, sweeps, clock, backend, workers, library,
              cold_converged, cold_samples, fills, eval_warnings, kinds, recheck):
    conv = state["converged"].astype(bool)
    Z = state["z"]
    labels = np.full(len(P), -1, dtype=np.int64)
    if conv.any():
        labels[conv] = system.classes(Z[conv])
    status = solve.best_status(state)
    tf = np.where(conv, Z[:, -1], np.nan)
    entries = []
    for s, rows in enumerate(shards):
        cols = {
            "index": rows.astype(np.int64), "p": P[rows], "z": Z[rows], "cost": state["cost"][rows],
            "tf": tf[rows], "goal": state["goal"][rows], "label": labels[rows],
            "status": status[rows],
            "converged": conv[rows], "start": state["start"][rows],
            "source_phase": state["source_sweep"][rows],
            "source_neighbour": state["source_neighbour"][rows],
            "n_warm": state["n_warm"][rows], "warm_failed": state["warm_failed"][rows],
            "warm_iterations": state["warm_iterations"][rows],
            "start_status": state["start_status"][rows],
            "start_iterations": state["start_iterations"][rows],
            "start_cost": state["start_cost"][rows],
        }
        timing = {"index": rows.astype(np.int64), "start_time": state["start_time"][rows],
                  "warm_time": state["warm_time"][rows]}
        fname, tname = f"shard-{s:05d}.parquet", f"timing-{s:05d}.parquet"
        sha = write_arrays(os.path.join(out, fname), cols)
        tsha = write_arrays(os.path.join(out, tname), timing)
        entries.append({"file": fname, "rows": int(len(rows)), "first_index": int(rows[0]),
                        "sha256": sha, "timing_file": tname, "timing_sha256": tsha})
    by_status: dict[str, int] = {}
    for st in status:
        by_status[str(st)] = by_status.get(str(st), 0) + 1
    n_classes = max(system.n_experts, int(labels.max()) + 1 if conv.any() else 0)
    manifest = {
        "format": ds_mod.FORMAT, "format_version": ds_mod.FORMAT_VERSION,
        **config,
        "settings": system.settings(),
        "versions": package_versions(DATASET_PACKAGES),
        "counts": {
            "samples": int(len(P)), "converged": int(conv.sum()),
            "failed": int((~conv).sum()), "cold_samples": cold_samples,
            "cold_converged": int(cold_converged),
            "by_status": by_status,
            "by_label": [int(c) for c in np.bincount(labels[conv], minlength=n_classes)],
            "starts_per_sample": len(system.ocp.starts),
            "cold_solves": int((state["start_status"] != solve.NOT_TRIED).sum()),
            "warm_solves": int(state["n_warm"].sum()),
            # CasADi "NaN detected" and "Inf detected" warnings, counted instead of printed
            # (by the process that completed each phase)
            "nan_warnings": eval_warnings["nan"], "inf_warnings": eval_warnings["inf"],
        },
        "phases": kinds,
        "fill": _fill_summary(fills),
        "sweeps": sweeps,
        **({"recheck": recheck} if recheck is not None else {}),
        "shards": entries,
        "solver_options": {"cold": _plain({**COLD_OPTIONS, **system.ocp.ipopt_options}),
                           "warm": _plain({**WARM_OPTIONS, **system.ocp.ipopt_options})},
        "wall_time_s": round(clock.total(), 3),
        "backend": backend, "workers": int(workers), "codegen_library": library is not None,
        "host": platform.node(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    atomic_write_json(os.path.join(out, ds_mod.MANIFEST), manifest)
    return manifest
