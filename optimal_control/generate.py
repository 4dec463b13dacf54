"""Dataset generation: the driver behind ``trajmoe generate``.

Deterministic, resumable, parallel. The work directory ``DIR/.work`` holds ``run.json`` (what is
being generated: a rerun must ask for the same thing) and one sub-directory per phase (cold
starts, then sweeps) with one atomically written shard per task, plus ``phase-XX.json`` once a
phase is complete. A rerun after a kill skips every finished shard and phase. The final shards
and ``manifest.json`` (written last, the commit point) replace the work directory.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import sys
import time

import numpy as np

from optimal_control import dataset as ds_mod
from optimal_control import solve
from optimal_control.dataset import DatasetError, write_arrays
from optimal_control.errors import TrajmoeError
from optimal_control.files import TMP_PREFIX, atomic_path, atomic_write_json, package_versions
from optimal_control.ocp import COLD_OPTIONS, WARM_OPTIONS
from optimal_control.system import FILL_MODES

WORK = ".work"
DEFAULT_PER_CLASS = 2  # candidates per expert class in the fill and sweeps of large sets
STATE_KEYS = ("z", "lam_x", "lam_g", "cost", "goal", "start", "converged", "source_sweep",
              "source_neighbour", "changed", "n_warm", "warm_iterations", "warm_failed",
              "warm_time", "start_status", "start_iterations", "start_cost", "start_time")
# what a manifest's "versions" records, beside Python
DATASET_PACKAGES = ("trajmoe", "casadi", "mujoco", "numpy", "scipy", "pyarrow", "scikit-learn")


def default_shard_size(n: int) -> int:
    """Rows per shard: a function of n only (never of the worker count)."""
    return int(min(500, max(16, math.ceil(n / 24))))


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
             neighbours: int = 8, max_sweeps: int | None = None, shard_size: int | None = None,
             cold_fraction: float | None = None, fill_neighbours: int = 8,
             per_class: int | None = None, fill: str | None = None,
             recheck: tuple[int, ...] | None = None, smooth: tuple[int, ...] | None = None,
             jit: bool = True, progress: bool = True):
    """Generate (or resume, or find complete) the dataset of system ``spec`` into ``out``.

    ``cold_fraction``: share of the samples solved from every cold start (default: all when
    n <= ``system.sampling.cold_samples`` (10,000 unless the system says), else a seeded subset
    of that many); the others are first solved warm from their
    ``fill_neighbours`` nearest cold-solved samples (all cold starts when none converges), then
    everything is swept. ``per_class``: in the fill and the sweeps, try at most this many of the
    candidate neighbours of each expert class, nearest first (0: all; default
    ``system.sampling.per_class`` or 2 when only a subset is solved cold, else 0). ``fill``:
    ``"nearest"`` (from the cold-solved samples) or ``"waves"`` (outward from them, each wave
    from the samples solved before it; default ``system.sampling.fill``). ``max_sweeps``:
    the cap of each run of sweeps, default ``system.sampling.max_sweeps``. ``recheck``: expert
    classes whose samples get those classes' cold starts once the sweeps stop, the sweeps then
    going on (default ``system.sampling.recheck``; ``()``: none). ``smooth``: expert classes
    whose samples the sweeps re-solve only from neighbours of other classes (default
    ``system.sampling.smooth``).

    Returns the loaded Dataset. Raises TrajmoeError for user errors (unknown system, bad
    arguments, a directory that holds something else).
    """
    from optimal_control.backends import make_backend
    from optimal_control.registry import get_system

    if split not in ("train", "validation"):
        raise TrajmoeError(f"--split must be train or validation, got {split!r}")
    if n is not None and n < 1:
        raise TrajmoeError(f"--n must be >= 1, got {n}")
    if workers is None:  # local: 1 process; ray: every CPU of the cluster
        workers = 1 if backend == "local" else 0
    elif workers < 1:
        raise TrajmoeError(f"--workers must be >= 1, got {workers}")
    if neighbours < 0 or (max_sweeps is not None and max_sweeps < 0):
        raise TrajmoeError("--neighbours and --max-sweeps must be >= 0")
    if per_class is not None and per_class < 0:
        raise TrajmoeError(f"--per-class must be >= 0, got {per_class}")
    if fill is not None and fill not in FILL_MODES:
        raise TrajmoeError(f"--fill must be one of {', '.join(FILL_MODES)}, got {fill!r}")
    system = get_system(spec)
    recheck = tuple(system.sampling.recheck if recheck is None else recheck)
    smooth = tuple(system.sampling.smooth if smooth is None else smooth)
    for flag, classes in (("--recheck", recheck), ("--smooth", smooth)):
        if not all(0 <= c < system.n_experts for c in classes):
            raise TrajmoeError(f"{flag}: {system.name!r} has expert classes 0.."
                               f"{system.n_experts - 1}, got {', '.join(map(str, classes))}")
    if set(recheck) & set(smooth):
        raise TrajmoeError(f"--recheck and --smooth share classes "
                           f"{sorted(set(recheck) & set(smooth))}: a class is rugged or smooth")
    backend_obj = make_backend(backend, workers, address)  # validates before anything is written
    if max_sweeps is None:
        max_sweeps = system.sampling.max_sweeps
    P = np.asarray(system.parameters(split, n, seed), dtype=float)
    n = len(P)
    shard_size = int(shard_size or default_shard_size(n))
    if cold_fraction is None:
        cold_fraction = min(1.0, system.sampling.cold_samples / n)
    if not 0.0 < cold_fraction <= 1.0:
        raise TrajmoeError(f"--cold-fraction must be in (0, 1], got {cold_fraction}")
    partial = cold_fraction < 1.0
    if per_class is None:
        per_class = 0 if not partial else (
            DEFAULT_PER_CLASS if system.sampling.per_class is None else system.sampling.per_class)
    n_shards = math.ceil(n / shard_size)
    config = {
        "system": system.name, "system_spec": spec, "settings_hash": system.settings_hash(),
        "settings_parts": system.settings_parts(),
        "split": split, "n": n, "seed": int(seed),
        "generator": {"neighbours": int(neighbours), "max_sweeps": int(max_sweeps),
                      "shard_size": shard_size, "improve_rtol": solve.IMPROVE_RTOL,
                      "cold_fraction": float(cold_fraction),
                      "fill_neighbours": int(fill_neighbours) if partial else None,
                      "codegen": bool(jit)},
    }
    if per_class:  # absent when unlimited (datasets made before the option stay valid)
        config["generator"]["per_class"] = int(per_class)
    fill = fill or system.sampling.fill
    if partial and fill != "nearest":  # absent for the original fill, likewise
        config["generator"]["fill"] = fill
    if recheck:  # likewise
        config["generator"]["recheck"] = sorted(set(recheck))
    if smooth:  # likewise
        config["generator"]["smooth"] = sorted(set(smooth))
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
        if _same(manifest, config):
            shutil.rmtree(work, ignore_errors=True)  # a kill between manifest and cleanup
            return ds_mod.load_dataset(out, system=system)
        raise DatasetError(
            f"{out!r} already holds a different dataset ({manifest['system']} {manifest['split']} "
            f"n={manifest['n']} seed={manifest['seed']}); choose another --out or delete it")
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
        if not _same(previous, config):
            raise DatasetError(
                f"{out!r} holds an unfinished run of something else ({previous['system']} "
                f"{previous['split']} n={previous['n']} seed={previous['seed']}); rerun that "
                f"command to finish it, or choose another --out")
    elif os.path.isdir(out) and os.listdir(out):
        raise DatasetError(f"{out!r} exists and is not a trajmoe dataset directory; "
                           f"choose an empty or new --out")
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

    clock = _Clock(work)  # before the compiler: the wall time includes it
    library = None
    if jit:
        from optimal_control.ocp import compile_library

        def announce():
            if progress:
                print(f"compiling the NLP of {system.name!r} with gcc (up to a few minutes, "
                      "once per machine)…", file=sys.stderr, flush=True)

        library = compile_library(system, on_compile=announce)
    shards = [np.arange(s * shard_size, min(n, (s + 1) * shard_size)) for s in range(n_shards)]
    subset = solve.cold_subset(n, cold_fraction, seed)
    nbrs = solve.neighbour_graph(system, P, neighbours)
    if not partial:
        wave = np.zeros(n, dtype=np.int64)
    elif fill == "waves":
        graph = nbrs if fill_neighbours == neighbours else solve.neighbour_graph(
            system, P, fill_neighbours)
        wave = solve.fill_waves(subset, graph)
    else:
        wave = np.where(subset, 0, 1)
    plan = _Plan(wave, fill_neighbours, per_class, config["generator"].get("recheck", ()),
                 config["generator"].get("smooth", ()))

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
        nan_warnings = 0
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
            nan_warnings += int(summary.get("nan_warnings_this_session", 0))
            if kind == "sweep":
                sweeps.append(summary)
                series += 1
            elif kind == "fill":
                fills.append(summary)
            elif kind == "recheck":
                recheck_summary = summary
                series = 0
            if kind == "sweep" and (series >= max_sweeps or summary["improved"] == 0):
                if not plan.recheck or plan.recheck_phase is not None:
                    break
                plan.recheck_phase = phase + 1
            if kind == "recheck" and summary["improved"] == 0:
                break
            if max_sweeps == 0 and phase == plan.n_fill:
                break
            phase += 1
        if state is None:
            state = _load_phase(os.path.join(work, f"phase-{phase:02d}"), shards)
        cold = _load_phase(os.path.join(work, "phase-00"), shards, ("converged",))
        manifest = _finalize(out, system, config, P, shards, state, sweeps, clock, backend,
                             be.workers, library, int(cold["converged"].sum()),
                             int(subset.sum()), fills, nan_warnings, kinds, recheck_summary)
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
    for key in ("solves_this_session", "session_s", "nan_warnings_this_session"):
        out[key] = sum(f[key] for f in fills)
    out["waves"] = fills
    return out


def _same(a: dict, b: dict) -> bool:
    """Same request (the system itself is compared by ``dataset.check_same_system``)."""
    keys = ("system", "split", "n", "seed", "generator")
    return all(a.get(k) == b.get(k) for k in keys)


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
    failed = solves = nan_warnings = 0
    t0 = time.time()
    for res in be.imap_unordered(solve.run_task, (task(s, shards[s]) for s in busy)):
        nan_warnings += int(res.get("nan_warnings", 0))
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
               "nan_warnings_this_session": nan_warnings}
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
              cold_converged, cold_samples, fills, nan_warnings, kinds, recheck):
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
            # CasADi "NaN detected" warnings, counted instead of printed (by the process that
            # completed each phase)
            "nan_warnings": nan_warnings,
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
