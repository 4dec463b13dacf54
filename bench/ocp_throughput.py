"""OCP data throughput, side by side in one run, for both built-in systems.

(a) the naive way: a CasADi Opti problem rebuilt for every (sample, goal), cold start from the
    system's initial guess (its first guess only: one start per goal), best converged goal kept;
(b) trajmoe's generator (NLP built once per worker, codegen, cold starts + warm neighbour
    sweeps) with 1 worker; (c) the same with 2 workers.

Prints samples/s and solves/s of each, the ratios (b)/(a) and (c)/(a), and the optimality
agreement: on the samples (a) solved, how often (a) found a cheaper solution than (b) (and the
reverse). (b) and (c) run on the first ``--n-ours`` samples of the training split with the cold
subset the full training set would use (``--cold-fraction``; the default matches
``trajmoe generate SYSTEM``), (a) on the first ``--n-naive`` of them.

    python bench/ocp_throughput.py [--systems pendulum vehicle] [--n-naive 60] [--n-ours 1200]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from optimal_control import get_system  # noqa: E402
from optimal_control.generate import AUTO_COLD_SAMPLES, generate  # noqa: E402
from optimal_control.system import rk4  # noqa: E402


def naive_solve(system, x0, goal):
    """Build an Opti problem for one (sample, goal) and solve it cold."""
    import casadi as ca

    o = system.ocp
    nx, nu, N = system.nx, system.nu, o.n_knots
    f = system.dynamics_function()
    opti = ca.Opti()
    X = opti.variable(nx, N)
    U = opti.variable(nu, N - 1)
    tf = opti.variable()
    dt = tf / (N - 1)
    h = dt / o.substeps
    J = o.time_weight * tf
    for k in range(N - 1):
        x, u = X[:, k], U[:, k]
        x = rk4(f, x, u, h, o.substeps)
        opti.subject_to(X[:, k + 1] == x)
        J = J + dt * ca.sumsqr(ca.sqrt(ca.DM(o.control_weights)) * u)
    opti.minimize(J)
    opti.subject_to(X[:, 0] == x0)
    for i, t in enumerate(o.goals[goal].target):
        if t is not None:
            opti.subject_to(X[i, N - 1] == t)
    for i in range(nx):
        if np.isfinite(o.x_lower[i]):
            opti.subject_to(X[i, :] >= o.x_lower[i])
        if np.isfinite(o.x_upper[i]):
            opti.subject_to(X[i, :] <= o.x_upper[i])
    for i in range(nu):
        opti.subject_to(opti.bounded(o.u_lower[i], U[i, :], o.u_upper[i]))
    opti.subject_to(opti.bounded(o.tf_bounds[0], tf, o.tf_bounds[1]))
    Xg, Ug, tfg = o.cold_start(np.asarray(x0, float), o.goals[goal], o.guesses[0], N)
    opti.set_initial(X, Xg.T)
    opti.set_initial(U, Ug.T)
    opti.set_initial(tf, tfg)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    try:
        sol = opti.solve()
        return float(sol.value(J)), True
    except RuntimeError:
        return float("inf"), False


def run_naive(system, P):
    costs = np.full(len(P), np.inf)
    t0 = time.perf_counter()
    solves = 0
    for i, x0 in enumerate(P):
        for g in range(len(system.ocp.goals)):
            c, ok = naive_solve(system, x0, g)
            solves += 1
            if ok and c < costs[i]:
                costs[i] = c
    return costs, time.perf_counter() - t0, solves


def run_ours(name, n, workers, cold_fraction, tmp):
    out = os.path.join(tmp, f"{name}-{workers}")
    t0 = time.perf_counter()
    ds = generate(name, out, split="train", n=n, seed=0, workers=workers,
                  cold_fraction=cold_fraction, progress=False)
    el = time.perf_counter() - t0
    c = ds.manifest["counts"]
    return ds, el, c["cold_solves"] + c["warm_solves"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="+", default=["pendulum", "vehicle"])
    ap.add_argument("--n-naive", type=int, default=60)
    ap.add_argument("--n-ours", type=int, default=1200)
    ap.add_argument("--cold-fraction", type=float, default=None,
                    help="default: what `trajmoe generate SYSTEM` uses for the full training set")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.systems:
            system = get_system(name)
            n_full = len(system.parameters("train"))
            cf = args.cold_fraction or min(1.0, AUTO_COLD_SAMPLES / n_full)
            n_ours = min(args.n_ours, n_full)
            # compile the codegen library outside the timed runs (it is cached per machine)
            from optimal_control.ocp import compile_library

            compile_library(system)
            ds1, t1, s1 = run_ours(name, n_ours, 1, cf, tmp)
            ds2, t2, s2 = run_ours(name, n_ours, 2, cf, tmp)
            P = ds1.P[: args.n_naive]
            naive_cost, ta, sa = run_naive(system, P)
            ours = np.where(ds1.converged[: len(P)], ds1.cost[: len(P)], np.inf)
            tol = 1e-6 * np.maximum(1.0, np.abs(ours))
            naive_cheaper = int(np.sum(naive_cost < ours - tol))
            ours_cheaper = int(np.sum(ours < naive_cost - tol))
            same = bool(np.array_equal(ds1.Z, ds2.Z, equal_nan=True))
            ra, rb, rc = len(P) / ta, n_ours / t1, n_ours / t2
            rows.append((name, n_ours, cf, len(P), ra, sa / ta, rb, s1 / t1, rc, s2 / t2,
                         naive_cheaper, ours_cheaper, same,
                         float(ds1.converged.mean()), float(np.isfinite(naive_cost).mean())))
            print(f"\n== {name}: (a) naive on {len(P)} samples, (b)/(c) on {n_ours} samples "
                  f"(cold subset {cf:.4f})")
            print(f"(a) naive Opti per sample : {ra:8.2f} samples/s  {sa / ta:8.1f} solves/s  "
                  f"({ta:.1f} s, {sa} solves, converged {np.isfinite(naive_cost).mean():.3f})")
            print(f"(b) trajmoe, 1 worker     : {rb:8.2f} samples/s  {s1 / t1:8.1f} solves/s  "
                  f"({t1:.1f} s, {s1} solves, converged {ds1.converged.mean():.4f})")
            print(f"(c) trajmoe, 2 workers    : {rc:8.2f} samples/s  {s2 / t2:8.1f} solves/s  "
                  f"({t2:.1f} s, {s2} solves)")
            print(f"ratios samples/s: (b)/(a) = {rb / ra:.2f}   (c)/(a) = {rc / ra:.2f}")
            print(f"ratios solves/s : (b)/(a) = {s1 / t1 / (sa / ta):.2f}   "
                  f"(c)/(a) = {s2 / t2 / (sa / ta):.2f}")
            print(f"optimality: (a) cheaper than (b) on {naive_cheaper}/{len(P)} samples; "
                  f"(b) cheaper than (a) on {ours_cheaper}/{len(P)}; (b) == (c) bytes: {same}")
            if name == "vehicle":
                est = 120_009 / rc
                print(f"full vehicle training set at (c)'s rate: {est / 60:.1f} min")
    print("\nsystem    n   (c)/(a) samples/s   (c)/(a) solves/s   naive cheaper")
    for r in rows:
        print(f"{r[0]:9s} {r[1]:5d}  {r[8] / r[4]:10.2f}  {r[9] / r[5]:17.2f}   {r[10]}/{r[3]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
