"""Globally optimal OCP solutions over a parameter set: cold starts, then Jacobi neighbour sweeps.

Phase 0 (cold): every sample is solved from every (goal, guess) start of ``system.ocp.starts``;
the cheapest converged solve wins. Phase s >= 1 (sweep s): every sample i is re-solved warm
(primal + multipliers) from the phase s-1 solution of each of its k nearest neighbours (in the
parameter space scaled by the sampling box) whose solution changed in phase s-1 (in sweep 1: all
of them), with the neighbour's goal; the cheapest converged result replaces sample i's when it is
cheaper by more than ``IMPROVE_RTOL``. Each phase reads only the previous phase, so the result
does not depend on the number of workers or on the order in which tasks complete. Sweeps stop
when one improves nothing (a fixed point: no neighbour's solution is cheaper) or after
``max_sweeps``.

Large sets solve only a seeded subset cold, then "fill" every other sample warm from its nearest
cold-solved samples, or (``Sampling.fill = "waves"``) in waves outward from the subset, each wave
from its nearest samples solved in the waves before, so that every warm start comes from near (a
sample joins the first wave in which one of its nearest neighbours is solved). With ``per_class`` =
m > 0 the fill and the sweeps try only the m nearest candidates of each expert class
(``System.labels``): neighbours of one class mostly lead to the same local optimum. On the
vehicle's 120,009 samples, the nearest one of its class found 1355 of the 1432 improvements of a
first sweep over all 8 neighbours, at 1.2 instead of 8 solves per sample; with m = 2 the whole set
took 580,218 warm solves instead of 1,412,738, and the two results differ on 51 samples (the
exhaustive one cheaper on 36).

Work is split into shards of consecutive sample indices; a task is (phase, shard) and is
self-contained (it carries the parameters and the neighbour solutions it needs), so the same task
runs in a local process or on a Ray worker.
"""

from __future__ import annotations

import collections
import contextlib
import os
import sys
import tempfile
import time

import numpy as np

from optimal_control.system import System

#: a warm re-solve replaces the current solution only when cheaper by this relative margin
IMPROVE_RTOL = 1e-6

NOT_TRIED = "not_tried"

# per-process cache of built transcriptions: solver objects cannot be pickled, so every worker
# builds its own, once.
_WORKER_CACHE: dict = {}


def improves(new_cost: float, cur_cost: float) -> bool:
    if not np.isfinite(new_cost):
        return False
    if not np.isfinite(cur_cost):
        return True
    return new_cost < cur_cost - IMPROVE_RTOL * max(1.0, abs(cur_cost))


def worker_transcription(spec: str, library: str | None):
    """The Transcription of system ``spec`` in this process (built on first use)."""
    key = (spec, library)
    if key not in _WORKER_CACHE:
        from optimal_control.ocp import Transcription
        from optimal_control.registry import get_system

        system = get_system(spec)
        lib = library if library and os.path.exists(library) else None
        _WORKER_CACHE[key] = Transcription(system, library=lib)
    return _WORKER_CACHE[key]


def _empty_state(n: int, tr, n_starts: int) -> dict:
    return {
        "z": np.full((n, tr.nw), np.nan),
        "lam_x": np.zeros((n, tr.nw), dtype=np.float32),
        "lam_g": np.zeros((n, tr.ng), dtype=np.float32),
        "cost": np.full(n, np.inf),
        "goal": np.full(n, -1, dtype=np.int64),
        "start": np.full(n, -1, dtype=np.int64),
        "converged": np.zeros(n, dtype=bool),
        "source_sweep": np.zeros(n, dtype=np.int64),
        "source_neighbour": np.full(n, -1, dtype=np.int64),
        "changed": np.zeros(n, dtype=bool),
        "n_warm": np.zeros(n, dtype=np.int64),
        "warm_iterations": np.zeros(n, dtype=np.int64),
        "warm_failed": np.zeros(n, dtype=np.int64),
        "warm_time": np.zeros(n),
        "start_status": np.full((n, n_starts), "", dtype=object),
        "start_iterations": np.zeros((n, n_starts), dtype=np.int64),
        "start_cost": np.full((n, n_starts), np.inf),
        "start_time": np.zeros((n, n_starts)),
    }


def run_task(task: dict) -> dict:
    """Execute one (phase, shard) task. Pure: the result depends only on the task's contents.

    ``nan_warnings`` and ``inf_warnings`` in the result count CasADi's "... failed: NaN
    detected ..." and "... failed: Inf detected ..." lines of the task's solves (counted, not
    printed: a hard OCP writes hundreds)."""
    tr = worker_transcription(task["spec"], task.get("library"))
    kind = task.get("kind", "cold" if task["phase"] == 0 else "sweep")
    run = {"cold": _run_cold, "fill": _run_fill, "recheck": _run_recheck}.get(kind, _run_sweep)
    with counted_eval_warnings() as count:
        result = run(tr, task)
    result["nan_warnings"], result["inf_warnings"] = count["nan"], count["inf"]
    return result


#: the markers of CasADi's non-finite evaluation warnings, by the key they are counted under
EVAL_WARNINGS = {"nan": "NaN detected", "inf": "Inf detected"}


@contextlib.contextmanager
def counted_eval_warnings():
    """Count CasADi's non-finite evaluation warnings ("... failed: NaN detected ..." and
    "... failed: Inf detected ...") instead of printing them; yields {"nan": n, "inf": n}.

    CasADi's Python binding writes them through ``sys.stderr``, and C++ code (IPOPT's, CasADi's
    own outside Python) to file descriptor 2, so both point at one temporary file meanwhile
    (a replaced ``sys.stderr``, as in a notebook or under pytest, does not write to the
    descriptor); every other line is passed on to stderr afterwards."""
    count = dict.fromkeys(EVAL_WARNINGS, 0)
    sys.stderr.flush()
    saved, saved_stream = os.dup(2), sys.stderr
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        # the same open file as the descriptor: one offset, the lines in their order
        sys.stderr = open(tmp.fileno(), "w", encoding="utf-8", errors="replace",  # noqa: SIM115
                          closefd=False, buffering=1)
        try:
            yield count
        finally:
            sys.stderr.close()
            sys.stderr = saved_stream
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            for line in tmp.read().decode(errors="replace").splitlines(keepends=True):
                kind = next((k for k, mark in EVAL_WARNINGS.items() if mark in line), None)
                if kind is None:
                    sys.stderr.write(line)
                else:
                    count[kind] += 1
            sys.stderr.flush()


def _run_cold(tr, task: dict) -> dict:
    system: System = tr.system
    P = np.asarray(task["P"], float)
    starts = system.ocp.starts
    st = _empty_state(len(P), tr, len(starts))
    st["start_status"][:] = NOT_TRIED
    solve_mask = task.get("solve_mask")
    for i, x0 in enumerate(P):
        if solve_mask is not None and not solve_mask[i]:
            continue
        _cold_starts(tr, st, i, x0)
        st["changed"][i] = st["converged"][i]
    st["index"] = np.asarray(task["indices"], dtype=np.int64)
    return st


def _cold_starts(tr, st: dict, i: int, x0, which=None) -> bool:
    """Cold solves of sample ``i`` from the system's starts (those in ``which``, default all);
    True when one of them made it cheaper."""
    better = False
    for s, (g, guess) in enumerate(tr.system.ocp.starts):
        if which is not None and s not in which:
            continue
        r = tr.solve_cold(x0, g, guess)
        st["start_status"][i, s] = r.status
        st["start_iterations"][i, s] = r.iterations
        st["start_cost"][i, s] = r.cost
        st["start_time"][i, s] = r.time
        if r.converged and improves(r.cost, st["cost"][i]):
            _take(st, i, r, g)
            st["start"][i] = s
            better = True
    return better


def start_classes(tr, x0) -> np.ndarray:
    """The expert class of each cold start's initial guess at ``x0``."""
    Z = np.stack([tr.guess(x0, g, guess) for g, guess in tr.system.ocp.starts])
    return np.asarray(tr.system.classes(Z), dtype=np.int64)


def _task_state(task: dict) -> tuple[np.ndarray, dict]:
    """A fill, sweep or recheck task's parameters, and a copy of its shard's state (with the
    shard's indices) for the task to update and return."""
    st = {k: np.array(v, copy=True) for k, v in task["state"].items()}
    st["index"] = np.asarray(task["indices"], dtype=np.int64)
    return np.asarray(task["P"], float), st


def _run_recheck(tr, task: dict) -> dict:
    """Samples of the rugged classes (``recheck_mask``): the cold starts not tried yet whose
    initial guess is in one of ``classes``. Changed: the samples they made cheaper."""
    P, st = _task_state(task)
    st["changed"][:] = False
    classes = np.asarray(task["classes"])
    for i in np.flatnonzero(task["recheck_mask"]):
        which = set(np.flatnonzero(np.isin(start_classes(tr, P[i]), classes)
                                   & (st["start_status"][i] == NOT_TRIED)).tolist())
        if which and _cold_starts(tr, st, int(i), P[i], which):
            st["source_sweep"][i] = int(task["phase"])
            st["source_neighbour"][i] = -1
            st["changed"][i] = True
    return st


def _run_fill(tr, task: dict) -> dict:
    """Samples outside the cold subset: warm solves from the nearest cold-solved samples (all
    cold starts as a fallback when none converges). Afterwards every converged sample counts as
    changed, so the first sweep tries all neighbours."""
    P, st = _task_state(task)
    _solve_candidates(tr, st, P, task["candidates"], int(task["phase"]))
    for i in np.flatnonzero(np.asarray(task["fill_mask"]) & ~st["converged"]):
        _cold_starts(tr, st, int(i), P[i])
    st["changed"][:] = st["converged"]
    return st


def _run_sweep(tr, task: dict) -> dict:
    """Re-solve each sample of the shard from its candidate neighbours' solutions."""
    P, st = _task_state(task)
    # candidate rows: position in shard, neighbour index, goal, z, lam_x, lam_g
    st["changed"][:] = _solve_candidates(tr, st, P, task["candidates"], int(task["phase"]))
    return st


def _solve_candidates(tr, st: dict, P: np.ndarray, cand: dict, phase: int) -> np.ndarray:
    """Warm solves of the candidate rows into ``st`` (cheaper converged results replace the
    current ones); returns the mask of samples that improved."""
    improved = np.zeros(len(P), dtype=bool)
    for c in range(len(cand["pos"])):
        i = int(cand["pos"][c])
        g = int(cand["goal"][c])
        r = tr.solve(P[i], g, cand["z"][c], cand["lam_x"][c].astype(float),
                     cand["lam_g"][c].astype(float))
        st["n_warm"][i] += 1
        st["warm_iterations"][i] += r.iterations
        st["warm_time"][i] += r.time
        if not r.converged:
            st["warm_failed"][i] += 1
        elif improves(r.cost, st["cost"][i]):
            _take(st, i, r, g)
            st["start"][i] = -1
            st["source_sweep"][i] = phase
            st["source_neighbour"][i] = int(cand["neighbour"][c])
            improved[i] = True
    return improved


def _take(st: dict, i: int, r, goal: int) -> None:
    st["z"][i] = r.z
    st["lam_x"][i] = r.lam_x
    st["lam_g"][i] = r.lam_g
    st["cost"][i] = r.cost
    st["goal"][i] = goal
    st["converged"][i] = True


# -- neighbours ------------------------------------------------------------------------------
def neighbour_graph(system: System, P: np.ndarray, k: int) -> np.ndarray:
    """(n, min(k, n-1)) indices of each sample's k nearest neighbours (itself excluded), in the
    parameter space scaled by the sampling box; ties broken by index."""
    from scipy.spatial import cKDTree

    n = len(P)
    k = min(k, n - 1)
    if k <= 0:
        return np.zeros((n, 0), dtype=np.int64)
    lo, hi = np.asarray(system.sampling.lower), np.asarray(system.sampling.upper)
    scale = np.where(hi > lo, hi - lo, 1.0)
    Q = (np.asarray(P, float) - lo) / scale
    tree = cKDTree(Q)
    d, idx = tree.query(Q, k=min(k + 2, n))
    out = np.empty((n, k), dtype=np.int64)
    for i in range(n):
        order = sorted((round(float(dd), 12), int(j))
                       for dd, j in zip(d[i], idx[i], strict=True) if j != i)
        out[i] = [j for _, j in order[:k]]
    return out


def cold_subset(n: int, fraction: float, seed: int) -> np.ndarray:
    """Boolean mask of the samples solved from every cold start: all when fraction >= 1, else a
    seeded subset of round(fraction * n) samples (at least 1)."""
    if fraction >= 1.0:
        return np.ones(n, dtype=bool)
    m = max(1, int(round(fraction * n)))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7, n]))
    mask = np.zeros(n, dtype=bool)
    mask[rng.permutation(n)[:m]] = True
    return mask


def fill_waves(subset: np.ndarray, nbrs: np.ndarray) -> np.ndarray:
    """Wave of every sample when filling outward from ``subset`` (wave 0) over the neighbour
    graph ``nbrs``: a sample joins wave w when one of its neighbours is in an earlier wave;
    samples the graph never reaches form the last wave."""
    wave = np.where(subset, 0, -1)
    w = 0
    while (wave < 0).any():
        w += 1
        reached = (wave < 0) & ((wave[nbrs] >= 0) & (wave[nbrs] < w)).any(axis=1)
        wave[reached if reached.any() else wave < 0] = w
    return wave


def fill_pairs(system: System, P: np.ndarray, source: np.ndarray, targets: np.ndarray,
               converged: np.ndarray, rows: np.ndarray, k: int, labels=None,
               per_class: int = 0) -> tuple[list[int], list[int]]:
    """The fill's candidates for the samples ``rows`` in ``targets``, as (positions in ``rows``,
    neighbour indices): their k nearest samples in ``source`` that converged (at most
    ``per_class`` of each label when per_class > 0), nearest first."""
    from scipy.spatial import cKDTree

    lo, hi = np.asarray(system.sampling.lower), np.asarray(system.sampling.upper)
    scale = np.where(hi > lo, hi - lo, 1.0)
    src = np.flatnonzero(source & converged)
    pos, nb = [], []
    if len(src):
        tree = cKDTree((P[src] - lo) / scale)
        kk = min(k, len(src))
        for p, i in enumerate(rows):
            if not targets[i]:
                continue
            d, j = tree.query((P[i] - lo) / scale, k=kk)
            d, j = np.atleast_1d(d), np.atleast_1d(j)
            order = sorted(zip(np.round(d, 12).tolist(), src[j].tolist(), strict=True))
            for jj in _limit_per_class([jj for _, jj in order], labels, per_class):
                pos.append(p)
                nb.append(int(jj))
    return pos, nb


def _limit_per_class(neighbours, labels, per_class: int):
    """The neighbours (nearest first), keeping at most ``per_class`` of each label (all when
    per_class is 0)."""
    if not per_class:
        return list(neighbours)
    seen: collections.Counter = collections.Counter()
    out = []
    for j in neighbours:
        if seen[labels[j]] < per_class:
            seen[labels[j]] += 1
            out.append(j)
    return out


def gather_candidates(state: dict, pos, nb) -> dict:
    """The candidate rows (positions, neighbours) with the neighbours' goals, solutions and
    multipliers: what a fill or sweep task solves from."""
    nb_arr = np.asarray(nb, dtype=np.int64)
    return {
        "pos": np.asarray(pos, dtype=np.int64),
        "neighbour": nb_arr,
        "goal": state["goal"][nb_arr] if len(nb_arr) else np.zeros(0, dtype=np.int64),
        "z": state["z"][nb_arr],
        "lam_x": state["lam_x"][nb_arr],
        "lam_g": state["lam_g"][nb_arr],
    }


def sweep_pairs(state: dict, nbrs: np.ndarray, rows: np.ndarray, labels=None,
                per_class: int = 0, seen=None, smooth=()) -> tuple[list[int], list[int]]:
    """A sweep's candidates for the samples ``rows``, as (positions in ``rows``, neighbour
    indices): neighbours (nearest first) that converged and changed, at most ``per_class`` of
    each label when per_class > 0. ``seen``: {sample: the neighbours whose current solutions
    it was already solved from}; those are dropped (after the per-class choice, which they
    still count in): the same start gives the same result. ``smooth``: classes whose samples
    are re-solved only from neighbours of other classes (also after the per-class choice)."""
    pos, nb = [], []
    live_mask = np.asarray(state["changed"], bool) & np.asarray(state["converged"], bool)
    smooth = set(smooth)
    for p, i in enumerate(rows):
        live = [int(j) for j in nbrs[i] if live_mask[j]]
        done = seen.get(int(i), ()) if seen else ()
        own = labels[i] if smooth and labels[i] in smooth else None
        for j in _limit_per_class(live, labels, per_class):
            if j not in done and (own is None or labels[j] != own):
                pos.append(p)
                nb.append(j)
    return pos, nb


def state_labels(system: System, state: dict) -> np.ndarray:
    """Expert label of every converged solution in ``state`` (-1 where none converged)."""
    conv = np.asarray(state["converged"], bool)
    labels = np.full(len(conv), -1, dtype=np.int64)
    if conv.any():
        labels[conv] = system.classes(state["z"][conv])
    return labels


def best_status(state: dict) -> np.ndarray:
    """Per sample: 'Solve_Succeeded' when converged, else the most common start status."""
    out = np.empty(len(state["cost"]), dtype=object)
    for i in range(len(out)):
        if state["converged"][i]:
            out[i] = "Solve_Succeeded"
        else:
            c = collections.Counter(v for v in state["start_status"][i] if v != NOT_TRIED)
            out[i] = (sorted(c.items(), key=lambda kv: (-kv[1], kv[0]))[0][0] if c
                      else "no_converged_neighbour")
    return out


def now() -> float:
    return time.perf_counter()


def audit(ds, indices=None, k: int = 8, progress: bool = False, workers: int = 1,
          jit: bool = True, chunk: int = 25) -> dict:
    """Global-optimality check of a loaded dataset: for each sample (all, or ``indices``), try
    every cold start and a warm re-solve (primal only) from the stored solution of each of its k
    nearest neighbours; count the samples where one of them is cheaper (by IMPROVE_RTOL) than the
    stored cost. ``workers`` processes share the samples (``chunk`` per task; the result does
    not depend on either); ``jit``: the NLP compiled as the generator compiles it. Returns
    {"checked", "optimal", "fraction", "cheaper": [indices]}."""
    from optimal_control.backends import LocalBackend
    from optimal_control.ocp import Transcription, compile_library

    system = ds.system
    library = compile_library(system) if jit else None
    nb = neighbour_graph(system, ds.P, k)
    idx = np.arange(len(ds)) if indices is None else np.asarray(indices)
    spec = ds.manifest.get("system_spec", ds.manifest["system"])

    def tasks():
        for start in range(0, len(idx), chunk):
            rows = idx[start:start + chunk]
            yield {"spec": spec, "library": library, "indices": rows, "P": ds.P[rows],
                   "cost": np.where(ds.converged[rows], ds.cost[rows], np.inf),
                   "neighbours": [[(int(ds.goal[j]), ds.Z[j]) for j in nb[i] if ds.converged[j]]
                                  for i in rows]}

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(idx), desc="audit", unit="sample")
    cheaper = []
    with LocalBackend(workers) as be:
        if workers == 1:  # inline, on the loaded System (which may not resolve by its spec)
            tr = Transcription(system, library=library)
            results = (audit_task(task, tr) for task in tasks())
        else:
            results = be.imap_unordered(audit_task, tasks())
        for found, n_done in results:
            cheaper += found
            if bar is not None:
                bar.update(n_done)
    if bar is not None:
        bar.close()
    n = len(idx)
    return {"checked": int(n), "optimal": int(n - len(cheaper)),
            "fraction": float((n - len(cheaper)) / max(1, n)), "cheaper": sorted(cheaper)}


def audit_task(task: dict, tr=None) -> tuple[list[int], int]:
    """The samples of one audit task that a cold start or a neighbour's solution makes cheaper,
    and how many samples it checked."""
    tr = tr or worker_transcription(task["spec"], task["library"])
    zx, zg = np.zeros(tr.nw), np.zeros(tr.ng)
    found = []
    with counted_eval_warnings():
        for i, p, cost, nbrs in zip(task["indices"], task["P"], task["cost"],
                                    task["neighbours"], strict=True):
            better = False
            for g, guess in tr.system.ocp.starts:
                r = tr.solve_cold(p, g, guess)
                better |= bool(r.converged and improves(r.cost, cost))
            for goal, z in nbrs:
                r = tr.solve(p, goal, z, zx, zg)
                better |= bool(r.converged and improves(r.cost, cost))
            if better:
                found.append(int(i))
    return found, len(task["indices"])
