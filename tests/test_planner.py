"""The Planner: a model's guesses polished by the system's NLP (real IPOPT solves)."""

import json

import numpy as np
import pytest

from optimal_control import get_system
from optimal_control.errors import TrajmoeError
from optimal_control.ocp import Transcription
from optimal_control.planner import MultiplierMemory, Planner


class Guesses:
    """A stand-in for a fitted MoE whose gate ranks fixed trajectories (one per expert) in a
    given order: what a real model's ``predict_top`` returns, without training one."""

    def __init__(self, system, Z, order):
        self.Z, self.order = np.asarray(Z), list(order)
        self.n_features_in_, self.n_outputs_ = system.nx, system.trajectory_dim
        self.n_experts_ = len(Z)
        self.metadata_ = {"system": system.name}

    def predict(self, P):
        return np.repeat(self.Z[self.order[0]][None], len(np.atleast_2d(P)), axis=0)

    def predict_proba(self, P):
        proba = np.zeros((len(np.atleast_2d(P)), len(self.Z)))
        proba[:, self.order] = np.linspace(0.9, 0.1, len(self.order)) / np.linspace(
            0.9, 0.1, len(self.order)).sum()
        return proba

    def predict_top(self, P, k):
        n = len(np.atleast_2d(P))
        experts = np.repeat(np.array(self.order[:k])[None], n, axis=0)
        return experts, self.Z[experts]


@pytest.fixture(scope="module")
def pendulum():
    system = get_system("pendulum")
    x0 = np.array([0.4, 0.2])
    tr = Transcription(system)
    # the local optima towards each upright goal; the cheaper one is the global optimum
    sols = [tr.solve_cold(x0, g, system.ocp.guesses[0]) for g in range(2)]
    assert all(s.converged for s in sols)
    return system, x0, sols


def test_a_polish_from_the_exact_solution_returns_it_in_about_two_iterations(pendulum):
    system = pendulum[0]
    tr = Transcription(system)
    iterations = []
    for x0 in np.random.default_rng(0).uniform(-2, 2, (6, 2)):
        for goal in range(2):
            exact = tr.solve_cold(x0, goal, "default")
            r = tr.polish(x0, goal, exact.z)
            assert r.converged and r.cost == pytest.approx(exact.cost, rel=1e-8)
            np.testing.assert_allclose(r.z, exact.z, atol=1e-5)
            iterations.append(r.iterations)
    # the exact solutions are IPOPT's to its tolerance: the polish re-certifies them
    assert np.median(iterations) <= 2 and max(iterations) <= 3, iterations


def test_a_neighbours_multipliers_take_the_polish_to_the_same_optimum_in_fewer_iterations(
        pendulum):
    system = pendulum[0]
    tr = Transcription(system)
    zero, lent = [], []
    for x0 in np.random.default_rng(1).uniform(-2, 2, (4, 2)):
        neighbour = tr.solve_cold(x0 + 0.05, 0, "default")
        exact = tr.solve_cold(x0, 0, "default")
        assert neighbour.converged and exact.converged
        plain = tr.polish(x0, 0, neighbour.z)
        warm = tr.polish(x0, 0, neighbour.z, lam_x=neighbour.lam_x, lam_g=neighbour.lam_g)
        for r in (plain, warm):
            assert r.converged and r.cost == pytest.approx(exact.cost, rel=1e-6)
        zero.append(plain.iterations)
        lent.append(warm.iterations)
    assert sum(lent) < sum(zero), (lent, zero)
    with pytest.raises(ValueError, match="multipliers"):
        tr.polish(x0, 0, neighbour.z, lam_x=neighbour.lam_x[:-1], lam_g=neighbour.lam_g)


def test_top_two_finds_the_optimum_where_the_top_expert_is_of_the_wrong_class(pendulum):
    system, x0, sols = pendulum
    best, worse = np.argsort([s.cost for s in sols])
    assert sols[worse].cost > sols[best].cost * 1.01  # two distinct local optima
    # the gate puts the wrong class first; its guess leads to the other local optimum
    model = Guesses(system, [sols[worse].z, sols[best].z], order=[0, 1])
    one = Planner(system, model, candidates=1, codegen=False).plan(x0)
    two = Planner(system, model, candidates=2, codegen=False).plan(x0)
    assert one.converged and one.cost == pytest.approx(sols[worse].cost, rel=1e-6)
    assert two.converged and two.cost == pytest.approx(sols[best].cost, rel=1e-6)
    assert (two.candidate, two.expert, two.goal) == (1, 1, int(best))
    assert two.total_iterations > two.iterations and not two.cold and two.seconds > 0
    # a second expert the gate gives 10 % is skipped below min_probability 0.2
    confident = Planner(system, model, candidates=2, min_probability=0.2, codegen=False)
    assert confident.plan(x0).cost == pytest.approx(one.cost, rel=1e-9)


def test_fatrop_polishes_to_ipopts_optimum(pendulum):
    system, x0, sols = pendulum
    best = min(sols, key=lambda s: s.cost)
    model = Guesses(system, [s.z for s in sols], order=[0, 1])
    plan = Planner(system, model, candidates=2, solver="fatrop", codegen=False).plan(x0)
    # FATROP's polish stops at a tolerance of 1e-5 (optimal_control.fatrop.POLISH)
    assert plan.converged and plan.cost == pytest.approx(best.cost, rel=1e-5)
    np.testing.assert_allclose(plan.z, best.z, atol=1e-3)
    assert plan.iterations <= 4  # no multipliers: a few more than IPOPT's polish
    with pytest.raises(TrajmoeError, match="solver must be one of ipopt, fatrop"):
        Planner(system, model, solver="snopt", codegen=False)


def test_fatrop_polishes_an_ocp_with_path_constraints():
    # the quadrotor among its obstacles: h >= 0 at every substep, stage by stage for FATROP
    system = get_system("quadrotor")
    x0 = np.zeros(12)
    x0[:3] = (0.5, -5.5, 1.5)
    exact = Transcription(system).solve_cold(x0, 0, system.ocp.guesses[0])
    assert exact.converged
    model = Guesses(system, [exact.z], order=[0])
    plan = Planner(system, model, solver="fatrop", codegen=False).plan(x0)
    assert plan.converged and not plan.cold
    assert plan.cost == pytest.approx(exact.cost, rel=1e-5)
    h = system.path_function()
    X = system.unpack(plan.z)[0]
    assert min(float(np.min(np.asarray(h(x)))) for x in X) > -1e-6  # outside every obstacle


def test_a_batch_on_two_worker_processes_plans_as_one_does(pendulum):
    system, _, sols = pendulum
    model = Guesses(system, [s.z for s in sols], order=[1, 0])
    planner = Planner(system, model, candidates=2, codegen=False)
    states = np.random.default_rng(1).uniform(-1, 1, (6, 2))
    done = []
    one = planner.plan_batch(states)
    two = planner.plan_batch(states, workers=2, progress=done.append)
    assert [p.cost for p in two] == pytest.approx([p.cost for p in one], rel=1e-9)
    assert [p.candidate for p in two] == [p.candidate for p in one] and done[-1] == 6
    with pytest.raises(TrajmoeError, match="workers must be a whole number >= 1"):
        planner.plan_batch(states, workers=0)


class NearestSolution:
    """A stand-in model (an SNN's interface) whose guess is the solution of the nearest of
    the given training states: a nearest-neighbour warm start."""

    def __init__(self, system, P, Z):
        self.P, self.Z = P, Z
        self.n_features_in_, self.n_outputs_ = system.nx, system.trajectory_dim
        self.metadata_ = {"system": system.name}

    def predict(self, X):
        d = ((np.atleast_2d(X)[:, None] - self.P[None]) ** 2).sum(-1)
        return self.Z[d.argmin(axis=1)]


@pytest.fixture(scope="module")
def pendulum_optima(pendulum):
    """12 training states of the pendulum with their global optima (the cheaper goal)."""
    system = pendulum[0]
    tr = Transcription(system)
    P = np.random.default_rng(4).uniform(-1.5, 1.5, (12, 2))
    sols = [[tr.solve_cold(x, g, "default") for g in range(2)] for x in P]
    goals = np.array([int(np.argmin([r.cost for r in s])) for s in sols])
    assert all(s[g].converged for s, g in zip(sols, goals, strict=True))
    return P, np.array([s[g].z for s, g in zip(sols, goals, strict=True)]), goals


def test_a_multiplier_memory_takes_the_plans_to_the_same_optima_in_fewer_iterations(
        pendulum, pendulum_optima):
    system = pendulum[0]
    P, Z, goals = pendulum_optima
    memory = MultiplierMemory(system, P, Z, goals, neighbours=3)
    model = NearestSolution(system, P, Z)
    states = P[:8] + 0.04
    plain = Planner(system, model).plan_batch(states)
    lent = Planner(system, model, memory=memory).plan_batch(states)
    for a, b in zip(plain, lent, strict=True):
        assert a.converged and b.converged and not b.cold
        assert b.cost == pytest.approx(a.cost, rel=1e-6)
    assert (sum(p.total_iterations for p in lent)
            < sum(p.total_iterations for p in plain)), ([p.iterations for p in lent],
                                                          [p.iterations for p in plain])
    # the look-ups polished only the solutions they needed, once each
    assert 0 < len(memory._lam) < len(memory) and memory.fill() == len(memory)
    # on worker processes: the same multipliers, the same plans
    fresh = MultiplierMemory(system, P, Z, goals, neighbours=3)
    two = Planner(system, model, memory=fresh).plan_batch(states, workers=2)
    assert sorted(fresh._lam) == sorted(np.unique(fresh.near(states)).tolist())
    for i, (lam_x, lam_g) in fresh._lam.items():
        np.testing.assert_array_equal(lam_x, memory._lam[i][0])
        np.testing.assert_array_equal(lam_g, memory._lam[i][1])
    assert [p.cost for p in two] == pytest.approx([p.cost for p in lent], rel=1e-9)
    assert [p.iterations for p in two] == [p.iterations for p in lent]
    with pytest.raises(TrajmoeError, match="workers must be a whole number >= 1"):
        fresh.fill(workers=0)
    # re-solving: the rest of the plan (candidate 0) from zeros, the guesses from the memory
    warm = np.array([p.z for p in plain])
    again = Planner(system, model, memory=memory).replan(states, warm)
    alone = Planner(system, model).replan(states, warm)
    assert [p.cost for p in again] == pytest.approx([p.cost for p in alone], rel=1e-6)
    assert (sum(p.total_iterations for p in again)
            < sum(p.total_iterations for p in alone))


def test_a_multiplier_memory_is_refused_in_one_line_where_it_cannot_serve(
        pendulum, pendulum_optima):
    system = pendulum[0]
    P, Z, goals = pendulum_optima
    memory = MultiplierMemory(system, P, Z, goals)
    model = NearestSolution(system, P, Z)
    with pytest.raises(TrajmoeError, match="needs solver='ipopt'"):
        Planner(system, model, memory=memory, solver="fatrop")
    with pytest.raises(TrajmoeError, match="the memory holds optima of pendulum, not of vehicle"):
        Planner(get_system("vehicle"), None, memory=memory)
    with pytest.raises(TrajmoeError, match="memory must be a MultiplierMemory"):
        Planner(system, model, memory=(P, Z))
    with pytest.raises(TrajmoeError, match=r"needs \(12, \d+\) solutions and 12 goals"):
        MultiplierMemory(system, P, Z[:, :-1], goals)
    with pytest.raises(TrajmoeError, match="needs at least one converged solution"):
        MultiplierMemory(system, P[:0], Z[:0], goals[:0])
    with pytest.raises(ValueError, match="both multipliers"):
        Transcription(system).polish(P[0], int(goals[0]), Z[0], lam_x=np.zeros(len(Z[0])))
    with pytest.raises(TrajmoeError, match="converged solutions only"):
        MultiplierMemory(system, P, np.where(np.arange(len(P))[:, None] == 3, np.nan, Z), goals)


def test_a_re_solve_gives_the_models_guesses_at_most_replan_iterations(pendulum):
    system, x0, sols = pendulum
    far = Transcription(system).solve_cold(np.array([-2.5, 1.5]), 1, system.ocp.guesses[0])
    model = Guesses(system, [far.z], order=[0])  # a guess made for another state
    warm = sols[0].z
    full = Planner(system, model, codegen=False, replan_iterations=300).replan(x0[None], warm)
    capped = Planner(system, model, codegen=False, replan_iterations=2).replan(x0[None], warm)
    assert full[0].total_iterations > capped[0].total_iterations
    # the rest of the plan keeps the polish's cap: it wins, as it does uncapped
    assert capped[0].candidate == 0 and capped[0].iterations == full[0].iterations
    assert capped[0].total_iterations <= capped[0].iterations + 2
    with pytest.raises(TrajmoeError, match="replan_iterations must be a whole number >= 1"):
        Planner(system, model, codegen=False, replan_iterations=0)


def test_no_converged_guess_falls_back_to_the_cold_starts(pendulum):
    system, x0, sols = pendulum
    model = Guesses(system, [np.full(system.trajectory_dim, np.nan)], order=[0])
    plan = Planner(system, model, codegen=False).plan(x0)
    assert plan.cold and plan.converged and plan.candidate == -1
    assert plan.cost == pytest.approx(min(s.cost for s in sols), rel=1e-6)
    bare = Planner(system, model, codegen=False, cold_fallback=False).plan(x0)
    assert not bare.converged and bare.cost == np.inf and not bare.cold


@pytest.mark.parametrize("make, message", [
    (lambda s: Guesses(get_system("vehicle"), np.zeros((1, 149)), [0]), "another system"),
    (lambda s: Guesses(s, np.zeros((2, s.trajectory_dim)), [0, 1]), None),
])
def test_a_model_of_another_system_is_refused(pendulum, make, message):
    system = pendulum[0]
    if message is None:
        with pytest.raises(TrajmoeError, match="candidates must be a whole number in \\[1, 2\\]"):
            Planner(system, make(system), candidates=3, codegen=False)
        return
    with pytest.raises(TrajmoeError, match=message):
        Planner(system, make(system), codegen=False)


def test_a_state_of_the_wrong_size_is_refused(pendulum):
    system, x0, sols = pendulum
    planner = Planner(system, Guesses(system, [sols[0].z], [0]), codegen=False)
    for bad in (np.zeros(3), np.zeros((0, 2)), np.array([np.nan, 0.0])):
        with pytest.raises(TrajmoeError):
            planner.plan(bad)


def test_cli_plan_writes_the_plans_and_refuses_bad_input_in_one_line(tmp_path, cli):
    from moe import SNN

    system = get_system("pendulum")
    rng = np.random.default_rng(0)
    tr = Transcription(system)
    P = rng.uniform(-1, 1, (12, 2))
    Z = np.array([tr.solve_cold(p, 1, "default").z for p in P])
    SNN(hidden=(8,), max_epochs=5, random_state=0).fit(P, Z).save(
        tmp_path / "snn", metadata={"system": "pendulum"})
    np.save(tmp_path / "states.npy", P[:3])
    out = tmp_path / "plans.npz"
    ok = cli("plan", "--model", tmp_path / "snn", "--states", tmp_path / "states.npy",
             "--out", out, "--no-codegen", "--json")
    assert ok.returncode == 0, ok.stderr
    with np.load(out) as f:
        assert f["z"].shape == (3, system.trajectory_dim) and f["converged"].all()
    # with a memory of a (tiny) training set: the same optima in fewer iterations
    from optimal_control import generate_dataset

    generate_dataset("pendulum", str(tmp_path / "train"), n=12, progress=False)
    lent = cli("plan", "--model", tmp_path / "snn", "--states", tmp_path / "states.npy",
               "--memory", tmp_path / "train", "--out", tmp_path / "lent.npz", "--no-codegen",
               "--json")
    assert lent.returncode == 0, lent.stderr
    plain, lent = json.loads(ok.stdout), json.loads(lent.stdout)
    assert lent["memory"] == str(tmp_path / "train") and lent["converged"] == 3
    assert lent["cold_fallbacks"] == plain["cold_fallbacks"] == 0
    assert lent["median_iterations"] < plain["median_iterations"], (lent, plain)
    with np.load(out) as a, np.load(tmp_path / "lent.npz") as b:
        np.testing.assert_allclose(b["cost"], a["cost"], rtol=1e-6)
    for flags, message in (
        (("--candidates", "0"), "candidates must be a whole number in [1, 1]"),
        (("--workers", "0"), "--workers must be >= 1, got 0"),
        (("--states", tmp_path / "wide.npy"), "a state of pendulum has 2 entries"),
        (("--memory", tmp_path / "train", "--solver", "fatrop"), "needs solver='ipopt'"),
        (("--memory", tmp_path), "manifest"),
    ):
        np.save(tmp_path / "wide.npy", np.zeros((2, 3)))
        args = ["plan", "--model", tmp_path / "snn", *flags]
        if "--states" not in flags:
            args += ["--states", tmp_path / "states.npy"]
        res = cli(*args, "--no-codegen")
        assert res.returncode == 2 and message in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
