"""The global optimum online: a learned model's guesses polished by the system's NLP.

``Planner(system, model, candidates=k)`` asks the model for the trajectories of the gate's ``k``
most probable experts (a MoE's ``predict_top``; an SNN gives one), solves the system's compiled
NLP from each (``Transcription.polish``: IPOPT warm started, towards the goal the guess's final
knot is nearest to) and returns the best converged solution. When none converges, the system's
cold starts run (every goal, every guess), and the plan says so. The model is duck-typed
(``predict``, optionally ``predict_top``), so this module imports no learning code.
``Planner(system, None)`` has no model: it plans by cold starts alone, and as a tracker's
replanner it re-solves from the rest of the plan alone (the oracle's replanning); with a model,
a re-solve also polishes its guesses, each for at most ``replan_iterations``. IPOPT or
FATROP (``solver="fatrop"``: ``optimal_control.fatrop``) polishes; the cold starts are
IPOPT's. ``plan_batch(states, workers=n)`` polishes on ``n`` processes, each building the
system's NLP once; the model is queried once, in the caller.

``Planner(..., memory=MultiplierMemory.from_dataset(train))``: each guess also starts from the
multipliers of a nearby training optimum (Lembono et al.'s memory of motion) instead of zeros,
which saves the iterations in which IPOPT's multipliers grow (the quadrotor: 10 → 4-6).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from optimal_control.errors import TrajmoeError
from optimal_control.system import System, nearest_goal_labels

__all__ = ["MultiplierMemory", "Plan", "Planner"]


@dataclass
class Plan:
    """One planned state: the best solution ``z`` and its ``cost`` (inf when nothing
    converged), its ``goal``, which ``candidate`` won (its rank among the model's guesses, -1
    for a cold start) and that candidate's ``expert`` (-1 without experts), the winner's solver
    ``iterations`` and those of every solve (``total_iterations``), the wall ``seconds`` of the
    whole plan (the model's query and the solves; in a batch, the solves), and ``cold``: the
    cold starts ran because no guess converged."""

    z: np.ndarray
    cost: float
    converged: bool
    goal: int
    candidate: int
    expert: int
    iterations: int
    total_iterations: int
    seconds: float
    cold: bool
    status: str


class MultiplierMemory:
    """Training optima with their multipliers, for polishes that start from a neighbour's.

    For a state ``x0`` and a guess ``z``, ``multipliers(x0, z)`` gives the multipliers of the
    training solution nearest to ``z`` among the solutions of ``x0``'s ``neighbours`` nearest
    training states (states scaled by the system's sampling box, as the generator's neighbour
    sweeps are). A dataset keeps no multipliers, so each is that solution polished from itself
    (IPOPT at that optimum; ~15 ms a solution on the quadrotor), the first time it is asked for
    or ahead of time with ``fill(states)``; a solution whose polish fails lends none.

    Args:
        system: the System of the training set.
        states, solutions, goals: the training optima, (n, nx), (n, m) and (n,) goal indices.
        neighbours: how many nearest training states may lend a guess their multipliers.
        codegen: polish with the system's compiled NLP (as the Planner does).
    """

    def __init__(self, system: System, states, solutions, goals, *, neighbours: int = 10,
                 codegen: bool = True):
        from scipy.spatial import cKDTree

        P, Z = np.asarray(states, float), np.asarray(solutions, float)
        goals = np.asarray(goals, dtype=np.int64)
        if len(P) == 0:
            raise TrajmoeError(f"a memory of {system.name} needs at least one converged "
                               "solution, got none")
        if P.ndim != 2 or P.shape[1] != system.nx:
            raise TrajmoeError(f"a memory of {system.name} needs states of {system.nx} entries, "
                               f"got shape {P.shape}")
        if Z.shape != (len(P), system.trajectory_dim) or goals.shape != (len(P),):
            raise TrajmoeError(f"a memory of {len(P)} states needs ({len(P)}, "
                               f"{system.trajectory_dim}) solutions and {len(P)} goals, got "
                               f"{Z.shape} and {goals.shape}")
        if not (np.isfinite(P).all() and np.isfinite(Z).all()):
            raise TrajmoeError("a memory holds converged solutions only (finite states and "
                               "solutions)")
        if not (isinstance(neighbours, int | np.integer) and neighbours >= 1):
            raise TrajmoeError(f"neighbours must be a whole number >= 1, got {neighbours!r}")
        self.system, self.P, self.Z, self.goals = system, P, Z, goals
        self.neighbours = min(int(neighbours), len(P))
        lo, hi = np.asarray(system.sampling.lower), np.asarray(system.sampling.upper)
        self._lo, self._scale = lo, np.where(hi > lo, hi - lo, 1.0)
        self._tree = cKDTree((P - lo) / self._scale)
        self._codegen, self._tr, self._hash = bool(codegen), None, None  # both made when needed
        self._lam: dict[int, tuple[np.ndarray, np.ndarray] | None] = {}

    @classmethod
    def from_dataset(cls, dataset, **kwargs) -> MultiplierMemory:
        """The memory of a loaded dataset's converged samples."""
        ok = dataset.converged
        return cls(dataset.system, dataset.P[ok], dataset.Z[ok], dataset.meta["goal"][ok],
                   **kwargs)

    def __len__(self) -> int:
        return len(self.P)

    def settings(self) -> dict:
        """What the multipliers it lends depend on: its solutions (a hash) and neighbours."""
        if self._hash is None:
            import hashlib

            h = hashlib.sha256()
            for a in (self.P, self.Z, self.goals):
                h.update(np.ascontiguousarray(a).tobytes())
            self._hash = h.hexdigest()[:16]
        return {"solutions": len(self.P), "hash": self._hash, "neighbours": self.neighbours}

    def needed(self, states) -> np.ndarray:
        """The training solutions whose multipliers the plans of ``states`` can ask for."""
        return np.unique(self.near(states))

    def near(self, states) -> np.ndarray:
        """(n, neighbours) indices of each state's nearest training states, nearest first."""
        Q = (np.atleast_2d(np.asarray(states, float)) - self._lo) / self._scale
        return self._tree.query(Q, k=self.neighbours)[1].reshape(len(Q), self.neighbours)

    def fill(self, states=None, *, workers: int = 1, progress=None) -> int:
        """Computes the multipliers the plans of ``states`` can ask for (None: every training
        solution's) ahead of time, on ``workers`` processes (a system that worker processes
        cannot rebuild by its registered name: here); returns how many of the memory's
        solutions lend multipliers so far. ``progress(k)``: k solutions done."""
        if not (isinstance(workers, int | np.integer) and workers >= 1):
            raise TrajmoeError(f"workers must be a whole number >= 1, got {workers!r}")
        todo = [int(i) for i in (np.arange(len(self.P)) if states is None
                                 else self.needed(states)) if int(i) not in self._lam]
        spec = _rebuild_spec(self.system) if workers > 1 and len(todo) > 1 else None
        if spec is None:
            for k, i in enumerate(todo):
                self._of(i)
                if progress is not None:
                    progress(k + 1)
        else:
            from optimal_control.backends import LocalBackend

            chunks = np.array_split(np.array(todo), min(len(todo), 8 * workers))
            tasks = (((*spec, self._codegen), idx, self.P[idx], self.Z[idx], self.goals[idx])
                     for idx in chunks)
            done = 0
            with LocalBackend(workers) as backend:
                for idx, lams in backend.imap_unordered(_polish_solutions, tasks):
                    self._lam.update(zip(idx.tolist(), lams, strict=True))
                    done += len(idx)
                    if progress is not None:
                        progress(done)
        return sum(v is not None for v in self._lam.values())

    def multipliers(self, x0, z) -> tuple[np.ndarray, np.ndarray] | None:
        """``(lam_x, lam_g)`` for polishing the guess ``z`` from ``x0``, or None when none of
        the nearby solutions lends any."""
        near = self.near(x0)[0]
        for i in near[np.argsort(np.sum((self.Z[near] - z) ** 2, axis=1), kind="stable")]:
            lam = self._of(int(i))
            if lam is not None:
                return lam
        return None

    def _of(self, i: int) -> tuple[np.ndarray, np.ndarray] | None:
        if i not in self._lam:
            if self._tr is None:
                from optimal_control.ocp import Transcription, compile_library

                self._tr = Transcription(self.system, library=compile_library(self.system)
                                         if self._codegen else None)
            self._lam[i] = _multipliers_at(self._tr, self.P[i], self.goals[i], self.Z[i])
        return self._lam[i]


def _multipliers_at(tr, x0, goal, z) -> tuple[np.ndarray, np.ndarray] | None:
    """IPOPT's multipliers at the optimum ``z``: the polish from itself (None: it failed)."""
    r = tr.polish(x0, int(goal), z)
    return (r.lam_x, r.lam_g) if r.converged else None


def _rebuild_spec(system: System) -> tuple | None:
    """What a worker process rebuilds ``system`` from (its registered name, and its settings'
    hash to check it is the same system); None when the registry's is another."""
    from optimal_control.registry import get_system

    try:
        if get_system(system.name).settings_hash() != system.settings_hash():
            return None
    except TrajmoeError:
        return None
    return system.name, system.settings_hash()


class Planner:
    """Plans of ``system`` from ``model``'s guesses (see the module docstring).

    Args:
        system: the System whose OCP is solved.
        model: a fitted estimator of that system (``predict(P) -> Z``; a MoE's
            ``predict_top(P, k)`` gives its top-k experts' guesses), or None: no guesses.
        candidates: how many of the gate's most probable experts warm start the solver,
            1 … the model's experts (an SNN: 1).
        min_probability: of those, the ones after the first whose gate probability is below
            this are skipped (0: every candidate is polished).
        solver: the polish's, ``"ipopt"`` or ``"fatrop"``; the cold starts are IPOPT's.
        codegen: solve with the system's NLP compiled by gcc (cached per machine; falls back
            to CasADi's interpreted functions without a compiler).
        cold_fallback: run the system's cold starts when no guess converges.
        replan_iterations: in a re-solve (``replan``), the solver iterations the model's
            guesses get (the rest of the plan keeps the polish's cap): away from the training
            states a guess can take hundreds of iterations and rarely beats the rest of the
            plan, and a re-solve later than its replanning period is of no use online.
        memory: a ``MultiplierMemory`` of this system: each of the model's guesses starts
            from a nearby training optimum's multipliers (IPOPT only).
    """

    def __init__(self, system: System, model, *, candidates: int = 1,
                 min_probability: float = 0.0, solver: str = "ipopt", codegen: bool = True,
                 cold_fallback: bool = True, replan_iterations: int = 50,
                 memory: MultiplierMemory | None = None):
        from optimal_control.ocp import SOLVERS, Transcription, compile_library

        if model is not None:
            self._check_model(system, model)
        most = getattr(model, "n_experts_", 1) if hasattr(model, "predict_top") else 1
        if not (isinstance(candidates, int | np.integer) and 1 <= candidates <= most):
            raise TrajmoeError(f"candidates must be a whole number in [1, {most}] (the model's "
                               f"experts), got {candidates!r}")
        if not (0.0 <= float(min_probability) <= 1.0):
            raise TrajmoeError(f"min_probability must be in [0, 1], got {min_probability!r}")
        if solver not in SOLVERS:
            raise TrajmoeError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        if not (isinstance(replan_iterations, int | np.integer) and replan_iterations >= 1):
            raise TrajmoeError(f"replan_iterations must be a whole number >= 1, got "
                               f"{replan_iterations!r}")
        if memory is not None:
            if not isinstance(memory, MultiplierMemory):
                raise TrajmoeError(f"memory must be a MultiplierMemory, got "
                                   f"{type(memory).__name__}")
            if memory.system.name != system.name:
                raise TrajmoeError(f"the memory holds optima of {memory.system.name}, not of "
                                   f"{system.name}")
            if memory.system.settings_hash() != system.settings_hash():
                raise TrajmoeError(f"the memory holds optima of {system.name} with other "
                                   "settings (another variant of its model?)")
            if solver != "ipopt":
                raise TrajmoeError("a multiplier memory needs solver='ipopt' (FATROP takes no "
                                   "multipliers)")
        self.memory = memory
        self.replan_iterations = int(replan_iterations)
        self.system, self.model, self.candidates = system, model, int(candidates)
        self.min_probability = float(min_probability)
        self.solver, self.codegen, self.cold_fallback = solver, bool(codegen), bool(cold_fallback)
        library = compile_library(system) if codegen else None
        self.transcription = self.cold_transcription = Transcription(system, library=library)
        if solver == "fatrop":  # FATROP polishes; the cold starts stay IPOPT's (see fatrop.py)
            from optimal_control.fatrop import FatropTranscription

            library = compile_library(system, solver="fatrop") if codegen else None
            self.transcription = FatropTranscription(system, library=library)

    @staticmethod
    def _check_model(system: System, model) -> None:
        n_in, n_out = getattr(model, "n_features_in_", None), getattr(model, "n_outputs_", None)
        if (n_in, n_out) != (system.nx, system.trajectory_dim):
            raise TrajmoeError(f"the model maps {n_in} -> {n_out} values but {system.name} "
                               f"needs {system.nx} -> {system.trajectory_dim}: a model of "
                               "another system?")
        trained_on = getattr(model, "metadata_", {}).get("system")
        if trained_on is not None and trained_on != system.name:
            raise TrajmoeError(f"the model was trained on {trained_on!r}, not {system.name!r}")

    def guesses(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(experts (n, k), guesses (n, k, m))``: the model's candidates for each state, the
        ones below ``min_probability`` (after the first) as NaN."""
        states = self.check_states(states)
        if self.model is None:
            return (np.zeros((len(states), 0), dtype=np.int64),
                    np.zeros((len(states), 0, self.system.trajectory_dim)))
        if not hasattr(self.model, "predict_top"):
            Z = np.asarray(self.model.predict(states), dtype=float)
            return np.full((len(states), 1), -1), Z[:, None, :]
        experts, Z = self.model.predict_top(states, self.candidates)
        if self.min_probability > 0 and self.candidates > 1:
            proba = np.take_along_axis(self.model.predict_proba(states), experts, axis=1)
            low = proba < self.min_probability
            low[:, 0] = False
            Z = np.where(low[..., None], np.nan, Z)
        return experts, Z

    def plan(self, x0) -> Plan:
        """The plan of one state ``x0`` (nx,); its ``seconds`` include the polishes that fill
        a memory with the multipliers it asks for the first time."""
        t0 = time.perf_counter()
        x0 = self.check_states(x0)[0]
        experts, Z = self.guesses(x0[None])
        return self._polish(x0, experts[0], Z[0], t0, lams=self._multipliers(x0, Z[0]))

    def plan_batch(self, states, *, workers: int = 1, progress=None) -> list[Plan]:
        """The plans of ``states`` (n, nx), the model's guesses in one batch; ``workers``
        processes polish them (1, or a system that worker processes cannot rebuild by its
        registered name: one after another, here), after filling a memory with the
        multipliers they need (``MultiplierMemory.fill``, not in the plans' ``seconds``);
        ``progress(k)``: k plans done."""
        states = self.check_states(states)
        if not (isinstance(workers, int | np.integer) and workers >= 1):
            raise TrajmoeError(f"workers must be a whole number >= 1, got {workers!r}")
        experts, Z = self.guesses(states)
        if self.memory is not None:  # the multipliers the look-ups need, ahead of the timing
            self.memory.fill(states, workers=workers)
        spec = self._worker_spec() if workers > 1 and len(states) > 1 else None
        if spec is None:
            out = []
            for i, x0 in enumerate(states):
                t0 = time.perf_counter()
                out.append(self._polish(x0, experts[i], Z[i], t0,
                                        lams=self._multipliers(x0, Z[i])))
                if progress is not None:
                    progress(i + 1)
            return out
        from optimal_control.backends import LocalBackend

        lams = [self._multipliers(x0, Z[i]) for i, x0 in enumerate(states)]
        chunks = np.array_split(np.arange(len(states)), min(len(states), 4 * workers))
        tasks = ((spec, idx, states[idx], experts[idx], Z[idx], [lams[i] for i in idx])
                 for idx in chunks)
        out, done = [None] * len(states), 0
        with LocalBackend(workers) as backend:
            for idx, plans in backend.imap_unordered(_polish_chunk, tasks):
                for i, plan in zip(idx, plans, strict=True):
                    out[i] = plan
                done += len(idx)
                if progress is not None:
                    progress(done)
        return out

    def _worker_spec(self) -> tuple | None:
        """What a worker process rebuilds this planner's solver from: the system's spec (its
        name, checked to rebuild the same system) and the solver's settings; None when the
        system is not registered as it is."""
        spec = _rebuild_spec(self.system)
        return None if spec is None else (*spec, self.solver, self.codegen, self.cold_fallback)

    def replan(self, states, warm) -> list[Plan]:
        """Re-solves from ``states`` (n, nx) of rollouts under way: each from ``warm`` (n, m),
        the rest of the plan it follows (candidate 0), and from the model's guesses (candidates
        1 … k, at most ``replan_iterations`` solver iterations each, from a memory's
        multipliers; the rest of the plan from zeros); no cold starts (a rollout whose re-solve
        fails keeps its plan). The replanner of a ``tracking.Tracker``."""
        t0 = time.perf_counter()
        states = self.check_states(states)
        warm = np.asarray(warm, dtype=float).reshape(len(states), -1)
        experts, Z = self.guesses(states)
        experts = np.concatenate([np.full((len(states), 1), -1), experts], axis=1)
        Z = np.concatenate([warm[:, None], Z], axis=1)
        share = (time.perf_counter() - t0) / len(states)  # the model's batch, per state
        out = []
        for i, x0 in enumerate(states):
            t1 = time.perf_counter() - share
            lams = self._multipliers(x0, Z[i][1:])
            out.append(self._polish(x0, experts[i], Z[i], t1, cold=False,
                                    guess_iterations=self.replan_iterations,
                                    lams=None if lams is None else [None, *lams]))
        return out

    def settings(self) -> dict:
        """What its plans depend on: the model (its class and saved metadata), the candidates,
        the solver and a memory's solutions."""
        meta = getattr(self.model, "metadata_", {})
        drop = ("fit_seconds", "dataset_dir")  # neither changes the model
        out = {"model": "none" if self.model is None else type(self.model).__name__,
               "model_metadata": {k: meta[k] for k in sorted(meta) if k not in drop},
               "candidates": self.candidates, "min_probability": self.min_probability,
               "cold_fallback": self.cold_fallback, "solver": self.solver,
               "replan_iterations": self.replan_iterations}
        if self.memory is not None:  # absent otherwise: the keys of earlier plans still hold
            out["memory"] = self.memory.settings()
        return out

    # -----------------------------------------------------------------------------------------
    def check_states(self, states) -> np.ndarray:
        """``states`` as a float array (n >= 1, nx); TrajmoeError naming what is wrong."""
        X = np.atleast_2d(np.asarray(states, dtype=float))
        if X.ndim != 2 or X.shape[1] != self.system.nx or len(X) == 0:
            raise TrajmoeError(f"a state of {self.system.name} has {self.system.nx} entries, "
                               f"got shape {np.shape(states)}")
        if not np.isfinite(X).all():
            raise TrajmoeError("states must be finite")
        return X

    def _multipliers(self, x0, Z) -> list | None:
        """The memory's multipliers for each guess of ``Z`` (k, m) (None where it lends none
        or the guess is missing); None without a memory."""
        if self.memory is None:
            return None
        return [self.memory.multipliers(x0, z) if np.isfinite(z).all() else None for z in Z]

    def _polish(self, x0, experts, Z, t0: float, cold: bool = True,
                guess_iterations: int | None = None, lams=None) -> Plan:
        """The best converged polish of the guesses ``Z`` (k, m) from ``x0``, each from its
        multipliers in ``lams`` (None: zeros); with ``guess_iterations``, ``Z[0]`` is the rest
        of a plan and the others (the model's) get that many iterations."""
        tr, best, total = self.transcription, None, 0
        for rank, z in enumerate(Z):
            if not np.isfinite(z).all():
                continue
            goal = int(nearest_goal_labels(self.system, z[None])[0])
            lam = lams[rank] if lams is not None and lams[rank] is not None else ()
            r = tr.polish(x0, goal, z, guess_iterations if rank > 0 else None, *lam)
            total += r.iterations
            if r.converged and (best is None or r.cost < best[0].cost):
                best = (r, goal, rank, int(experts[rank]))
        cold = best is None and self.cold_fallback and cold
        if cold:
            for goal in range(len(self.system.ocp.goals)):
                for guess in self.system.ocp.guesses:
                    r = self.cold_transcription.solve_cold(x0, goal, guess)
                    total += r.iterations
                    if r.converged and (best is None or r.cost < best[0].cost):
                        best = (r, goal, -1, -1)
        seconds = time.perf_counter() - t0
        if best is None:
            return Plan(np.full(tr.nw, np.nan), float("inf"), False, -1, -1, -1, 0, total,
                        seconds, cold, "no start converged")
        r, goal, rank, expert = best
        return Plan(r.z, r.cost, True, goal, rank, expert, r.iterations, total, seconds, cold,
                    r.status)


_WORKER_PLANNERS: dict[tuple, Planner] = {}


def _polish_chunk(task) -> tuple[np.ndarray, list[Plan]]:
    """A worker's share of ``Planner.plan_batch``: its states polished from their guesses by a
    model-free planner built once per process."""
    spec, idx, states, experts, Z, lams = task
    planner = _WORKER_PLANNERS.get(spec)
    if planner is None:
        from optimal_control.registry import get_system

        name, _, solver, codegen, cold_fallback = spec
        planner = _WORKER_PLANNERS[spec] = Planner(get_system(name), None, solver=solver,
                                                   codegen=codegen, cold_fallback=cold_fallback)
    return idx, [planner._polish(x0, experts[i], Z[i], time.perf_counter(), lams=lams[i])
                 for i, x0 in enumerate(states)]


_WORKER_TRANSCRIPTIONS: dict[tuple, object] = {}


def _polish_solutions(task) -> tuple[np.ndarray, list]:
    """A worker's share of ``MultiplierMemory.fill``: the multipliers at its training optima,
    from the system's NLP built once per process."""
    spec, idx, P, Z, goals = task
    tr = _WORKER_TRANSCRIPTIONS.get(spec)
    if tr is None:
        from optimal_control.ocp import Transcription, compile_library
        from optimal_control.registry import get_system

        system = get_system(spec[0])
        tr = _WORKER_TRANSCRIPTIONS[spec] = Transcription(
            system, library=compile_library(system) if spec[2] else None)
    return idx, [_multipliers_at(tr, P[i], goals[i], Z[i]) for i in range(len(idx))]
