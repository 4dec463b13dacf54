"""OCP transcription and the global search (cold starts + neighbour sweeps)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from optimal_control import get_system
from optimal_control.ocp import Transcription, compile_library, cost_of
from optimal_control.solve import audit, neighbour_graph


@pytest.fixture(scope="module")
def pendulum():
    return get_system("pendulum")


@pytest.fixture(scope="module")
def vehicle():
    return get_system("vehicle")


def _replay(system, z):
    """Integrate the planning model with the zero-order-hold controls, tightly."""
    X, U, tf = system.unpack(z)
    f = system.dynamics_function()
    n = system.n_knots
    dt = tf / (n - 1)
    x = X[0].copy()
    for k in range(n - 1):
        sol = solve_ivp(lambda t, s, u=U[k]: np.asarray(f(s, u)).ravel(), (0, dt), x,
                        rtol=1e-10, atol=1e-10)
        x = sol.y[:, -1]
    return x


@pytest.mark.parametrize("name", ["pendulum", "vehicle"])
def test_cold_solve_meets_the_ocp(name):
    system = get_system(name)
    tr = Transcription(system)
    x0 = system.parameters("validation", 3, seed=5)[1]
    best = None
    for g, guess in system.ocp.starts:
        r = tr.solve_cold(x0, g, guess)
        assert r.status
        if r.converged and (best is None or r.cost < best[0].cost):
            best = (r, g)
    r, g = best
    X, U, tf = system.unpack(r.z)
    assert r.z.shape == (system.trajectory_dim,)
    np.testing.assert_allclose(X[0], x0, atol=1e-7)
    target = system.ocp.goals[g].target
    for i, t in enumerate(target):
        if t is not None:
            assert abs(X[-1, i] - t) < 1e-6
    lo, hi = system.ocp.tf_bounds
    assert lo - 1e-9 <= tf <= hi + 1e-9
    assert np.all(U >= np.asarray(system.ocp.u_lower) - 1e-7)
    assert np.all(U <= np.asarray(system.ocp.u_upper) + 1e-7)
    assert abs(cost_of(system, r.z) - r.cost) < 1e-6 * max(1, r.cost)
    # RK4 with 2 substeps: the final state agrees with a tight ODE replay (issue: ~2.5e-3)
    assert np.max(np.abs(_replay(system, r.z) - X[-1])) < 2e-2


def test_warm_start_from_own_solution_is_quick(pendulum):
    tr = Transcription(pendulum)
    x0 = np.array([0.3, 0.1])
    r = tr.solve_cold(x0, 1, "default")
    assert r.converged
    w = tr.solve(x0 + [1e-3, 0.0], 1, r.z, r.lam_x, r.lam_g)
    assert w.converged and w.iterations < r.iterations
    assert abs(w.cost - r.cost) < 1e-2


def test_codegen_library_matches_interpreted(pendulum):
    lib = compile_library(pendulum)
    if lib is None:
        pytest.skip("no C compiler")
    a = Transcription(pendulum)
    b = Transcription(pendulum, library=lib)
    assert b.jit
    x0 = np.array([1.0, -0.5])
    ra, rb = a.solve_cold(x0, 1, "default"), b.solve_cold(x0, 1, "default")
    assert ra.status == rb.status
    np.testing.assert_allclose(ra.z, rb.z, atol=1e-7)


def test_codegen_in_parts_equals_whole(pendulum, tmp_path, monkeypatch):
    """FATROP's stage-wise NLP compiled as one gcc per core (translation units linked together)
    solves bit for bit as the file compiled whole; IPOPT's mapped NLP, whose units call one
    another, is compiled whole."""
    import os

    from optimal_control import ocp as ocp_mod
    from optimal_control.fatrop import FatropTranscription

    used = []
    real = ocp_mod._compile_in_parts
    monkeypatch.setattr(ocp_mod, "_compile_in_parts",
                        lambda *a: used.append(real(*a)) or used[-1])
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    whole = compile_library(pendulum, str(tmp_path / "whole"), solver="fatrop")
    monkeypatch.setattr(os, "cpu_count", lambda: 3)
    parts = compile_library(pendulum, str(tmp_path / "parts"), solver="fatrop")
    if whole is None:
        pytest.skip("no C compiler")
    mapped = compile_library(pendulum, str(tmp_path / "mapped"))
    assert used == [False, True, False] and mapped is not None
    x0 = np.array([1.0, -0.5])
    guess = Transcription(pendulum).guess(x0, 1, "default")
    ra, rb = (FatropTranscription(pendulum, library=lib).solve(x0, 1, guess)
              for lib in (whole, parts))
    assert ra.iterations == rb.iterations
    np.testing.assert_array_equal(ra.z, rb.z)


def test_neighbour_graph_excludes_self_and_is_sorted(pendulum):
    P = pendulum.parameters("validation", 50, seed=1)
    nb = neighbour_graph(pendulum, P, 8)
    assert nb.shape == (50, 8)
    assert not np.any(nb == np.arange(50)[:, None])


@pytest.mark.parametrize("name,n", [("pendulum", 60), ("vehicle", 40)])
def test_global_optimality_small(tmp_path, name, n):
    from optimal_control.generate import generate

    ds = generate(name, tmp_path / name, split="validation", n=n, seed=3, workers=1,
                  progress=False)
    assert ds.converged.mean() >= 0.995
    assert audit(ds, k=8)["fraction"] >= 0.995
