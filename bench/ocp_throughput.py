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

(d) IPOPT against FATROP (a Riccati-based interior point method in CasADi's wheel), same run,
    same samples (the first ``--n-solver`` of the training split), every cold start of
    ``system.ocp.starts`` from the same initial guess, tolerance 1e-8 for both, the solvers in
    turn on each start: IPOPT as the generator builds it (compiled C when gcc works,
    ``Transcription``) against FATROP compiled by gcc (``optimal_control.fatrop``), and both
    on CasADi's interpreted functions. Optimality check per sample on the
    cheapest converged start: the same cost (relative 1e-6, the generator's ``IMPROVE_RTOL``),
    which is cheaper otherwise, and the same homotopy class (``system.labels``); convergence rate
    per start.
    Then warm solves, the generator's sweep step: every sample from the best solution of its
    nearest neighbour (IPOPT with that solution's multipliers, as the generator does; FATROP
    1.1.8 takes no multipliers, so from the primal point, with IPOPT's warm ``mu_init`` and
    bound pushes, and once with its cold options); each warm cost is compared with IPOPT's.

    python bench/ocp_throughput.py [--systems pendulum vehicle] [--n-naive 60] [--n-ours 1200]
                                   [--n-solver 50]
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
from optimal_control.generate import generate  # noqa: E402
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


#: FATROP's warm solve from a neighbour's solution: it takes no multipliers (no
#: warm_start_init_point option), so the primal point with IPOPT's warm barrier parameter and
#: bound pushes.
FATROP_WARM = {"print_level": 0, "tol": 1e-8, "max_iter": 300, "mu_init": 1e-4,
               "bound_push": 1e-6, "bound_frac": 1e-6}


def compare_solvers(system, P):
    """Every cold start of every sample of ``P`` by each solver, then a warm solve of every
    sample from its nearest neighbour's best solution (the generator's sweep step), the solvers
    in turn on each problem (a change of the machine's load hits all alike); see (d) above."""
    from scipy.spatial import cKDTree

    from optimal_control.errors import TrajmoeError
    from optimal_control.fatrop import FatropTranscription
    from optimal_control.ocp import Transcription, compile_library

    with tempfile.TemporaryDirectory() as tmp:  # a fresh compile, timed
        t0 = time.perf_counter()
        try:
            fatrop_lib = compile_library(system, directory=tmp, solver="fatrop")
        except TrajmoeError as exc:  # an OCP with path constraints
            raise SystemExit(str(exc)) from None
        fatrop_build = time.perf_counter() - t0
        fatrop = FatropTranscription(system, library=fatrop_lib)
    solvers = {"IPOPT": Transcription(system, library=compile_library(system)),
               "IPOPT-interp": Transcription(system), "FATROP-interp": FatropTranscription(system),
               "FATROP-compiled": fatrop}
    fatrop_warm = {k: tr.nlpsol("warm", FATROP_WARM) for k, tr in solvers.items()
                   if isinstance(tr, FatropTranscription)}
    starts = system.ocp.starts
    n = len(P)
    cost = {k: np.full((n, len(starts)), np.inf) for k in solvers}
    Z = {k: np.full((n, system.trajectory_dim), np.nan) for k in solvers}
    best = {k: [None] * n for k in solvers}  # (goal, z, lam_x, lam_g)
    seconds = dict.fromkeys(solvers, 0.0)
    iterations = dict.fromkeys(solvers, 0)

    def run(name, tr, x0, goal, z, lam_x=None, lam_g=None):
        """One solve from ``z``, warm with multipliers: (converged, cost, iterations, seconds,
        z, lam_x, lam_g)."""
        if name in fatrop_warm:
            r = tr.solve(x0, goal, z, solver=fatrop_warm[name] if lam_x is not None else None)
        else:
            r = tr.solve(x0, goal, z, lam_x, lam_g)
        return r.converged, r.cost, r.iterations, r.time, r.z, r.lam_x, r.lam_g

    for i, x0 in enumerate(P):
        for s, (goal, guess) in enumerate(starts):
            z0 = solvers["IPOPT"].guess(x0, goal, guess)  # the same initial guess for all
            for name, tr in solvers.items():
                ok, c, it, t, w, lx, lg = run(name, tr, x0, goal, z0)
                seconds[name] += t
                iterations[name] += it
                if ok and c < cost[name][i].min():
                    best[name][i] = (goal, w, lx, lg)
                    Z[name][i] = w
                if ok:
                    cost[name][i, s] = c
    out = {}
    for name, tr in solvers.items():
        b = cost[name].min(axis=1)
        labels = np.full(n, -1)
        conv = np.isfinite(b)
        if conv.any():
            labels[conv] = system.labels(Z[name][conv])
        out[name] = {"seconds": seconds[name], "solves": cost[name].size,
                     "iterations": iterations[name],
                     "start_converged": float(np.isfinite(cost[name]).mean()), "best": b,
                     "labels": labels, "codegen": getattr(tr, "library", None) is not None}
    out["FATROP-compiled"]["build_s"] = fatrop_build

    # warm: sample i from its nearest neighbour j (scaled box) that every solver solved
    lo, hi = np.asarray(system.sampling.lower), np.asarray(system.sampling.upper)
    scaled = (P - lo) / np.where(hi > lo, hi - lo, 1.0)
    solved = np.all([np.isfinite(out[k]["best"]) for k in solvers], axis=0)
    tree = cKDTree(scaled[solved])
    pool = np.flatnonzero(solved)
    warm_kinds = {"IPOPT": "IPOPT", "IPOPT-interp": "IPOPT-interp",
                  "FATROP-interp": "FATROP-interp", "FATROP-compiled": "FATROP-compiled",
                  "FATROP-compiled-primal": "FATROP-compiled"}  # the last: FATROP's cold options
    warm = {k: {"cost": np.full(n, np.inf), "seconds": 0.0, "iterations": 0, "solves": 0}
            for k in warm_kinds}
    for i, x0 in enumerate(P):
        _, nb = tree.query(scaled[i], k=min(2, len(pool)))
        others = [j for j in pool[np.atleast_1d(nb)] if j != i]
        if not others:
            continue
        j = others[0]
        for kind, name in warm_kinds.items():
            tr = solvers[name]
            goal, w, lx, lg = best[name][j]
            if kind == "FATROP-compiled-primal":
                ok, c, it, t, *_ = run(name, tr, x0, goal, w)
            else:
                ok, c, it, t, *_ = run(name, tr, x0, goal, w, lx, lg)
            rec = warm[kind]
            rec["seconds"] += t
            rec["iterations"] += it
            rec["solves"] += 1
            if ok:
                rec["cost"][i] = c
    out["warm"] = warm
    return out


def print_solvers(name, P, res):
    print(f"\n== {name}: IPOPT vs FATROP, every cold start of {len(P)} samples "
          f"({res['IPOPT']['solves']} solves each)")
    base = res["IPOPT"]
    print(f"{'solver':30s} {'solves/s':>9s} {'vs IPOPT':>9s} {'iter/solve':>10s} "
          f"{'ms/iter':>8s} {'starts conv.':>12s} {'samples conv.':>13s}")
    for key, label in (("IPOPT", "IPOPT (the generator's)"), ("IPOPT-interp", "IPOPT, interpreted"),
                       ("FATROP-interp", "FATROP, interpreted"),
                       ("FATROP-compiled", "FATROP, compiled (gcc)")):
        r = res[key]
        if key == "IPOPT" and not r["codegen"]:
            label = "IPOPT (no gcc: interpreted)"
        rate = r["solves"] / r["seconds"]
        print(f"{label:30s} {rate:9.1f} {rate / (base['solves'] / base['seconds']):8.2f}x "
              f"{r['iterations'] / r['solves']:10.1f} "
              f"{r['seconds'] / max(r['iterations'], 1) * 1e3:8.3f} "
              f"{r['start_converged']:12.3f} {np.isfinite(r['best']).mean():13.3f}")
    print(f"like for like, FATROP / IPOPT solves/s: both interpreted "
          f"{res['IPOPT-interp']['seconds'] / res['FATROP-interp']['seconds']:.2f}x, both "
          f"compiled {res['IPOPT']['seconds'] / res['FATROP-compiled']['seconds']:.2f}x "
          f"(FATROP's compile, not timed: {res['FATROP-compiled']['build_s']:.0f} s, "
          "once per machine)")
    warm = res["warm"]
    wb = warm["IPOPT"]
    print(f"warm: each sample from its nearest neighbour's best solution ({wb['solves']} solves "
          f"each; IPOPT with the multipliers, FATROP primal only: it takes none)")
    print(f"{'solver':30s} {'solves/s':>9s} {'vs IPOPT':>9s} {'iter/solve':>10s} "
          f"{'converged':>9s} {'same cost as IPOPT':>18s} {'cheaper':>7s} {'dearer':>6s}")
    for key, label in (("IPOPT", "IPOPT warm (the generator's)"),
                       ("IPOPT-interp", "IPOPT warm, interpreted"),
                       ("FATROP-interp", "FATROP warm, interpreted"),
                       ("FATROP-compiled", "FATROP warm, compiled"),
                       ("FATROP-compiled-primal", "FATROP cold options, compiled")):
        r = warm[key]
        rate = r["solves"] / r["seconds"]
        both = np.isfinite(r["cost"]) & np.isfinite(wb["cost"])
        c, cb = np.where(both, r["cost"], 0.0), np.where(both, wb["cost"], 0.0)
        tol = 1e-6 * np.maximum(1.0, np.abs(cb))
        print(f"{label:30s} {rate:9.1f} {rate / (wb['solves'] / wb['seconds']):8.2f}x "
              f"{r['iterations'] / max(r['solves'], 1):10.1f} "
              f"{np.isfinite(r['cost']).sum() / max(r['solves'], 1):9.3f} "
              f"{int((both & (np.abs(c - cb) <= tol)).sum()):>18d} "
              f"{int((both & (c < cb - tol)).sum()):>7d} {int((both & (c > cb + tol)).sum()):>6d}")
    rows = []
    for a, b in (("FATROP-compiled", "IPOPT"), ("FATROP-interp", "IPOPT-interp")):
        ca_, cb = res[a]["best"], res[b]["best"]
        both = np.isfinite(ca_) & np.isfinite(cb)
        tol = 1e-6 * np.maximum(1.0, np.abs(cb))
        same = both & (np.abs(ca_ - cb) <= tol)
        rows.append((a, b, int(both.sum()), int(same.sum()), int((both & (ca_ < cb - tol)).sum()),
                     int((both & (cb < ca_ - tol)).sum()),
                     int((res[a]["labels"] == res[b]["labels"])[both].sum()),
                     int((~np.isfinite(ca_) & np.isfinite(cb)).sum()),
                     int((np.isfinite(ca_) & ~np.isfinite(cb)).sum())))
        r = rows[-1]
        print(f"optimality {a} vs {b}: both solved {r[2]}/{len(P)}; same cost (rel 1e-6) {r[3]}; "
              f"{a} cheaper {r[4]}, {b} cheaper {r[5]}; same class {r[6]}/{r[2]}; "
              f"only {b} solved {r[7]}, only {a} solved {r[8]}")
    return rows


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
    ap.add_argument("--n-solver", type=int, default=50,
                    help="samples of the IPOPT vs FATROP comparison (every cold start of each)")
    args = ap.parse_args(argv)
    rows = []
    solver_rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.systems:
            system = get_system(name)
            Ps = system.parameters("train", n=args.n_solver, seed=0)
            res = compare_solvers(system, Ps)
            solver_rows.append((name, len(Ps), res, print_solvers(name, Ps, res)))
            n_full = len(system.parameters("train"))
            cf = args.cold_fraction or min(1.0, system.sampling.cold_samples / n_full)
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
    print("\nFATROP vs IPOPT (compiled: both by gcc; cold: best of the "
          "cold starts per sample)")
    print("system    n  cold solves/s compiled  interpreted  same cost  same class"
          "  FATROP cheaper  IPOPT cheaper  starts conv. F/I"
          "  warm solves/s compiled  warm conv. F/I")
    for name, n, res, cmp in solver_rows:
        sec = {k: res[k]["solves"] / res[k]["seconds"] for k in res if k != "warm"}
        w = res["warm"]
        wsec = {k: w[k]["solves"] / w[k]["seconds"] for k in w}
        wconv = {k: np.isfinite(w[k]["cost"]).sum() / max(w[k]["solves"], 1) for k in w}
        r = cmp[0]
        print(f"{name:9s} {n:3d}  {sec['FATROP-compiled'] / sec['IPOPT']:21.2f}x "
              f"{sec['FATROP-interp'] / sec['IPOPT-interp']:11.2f}x {r[3]:>7d}/{r[2]} "
              f"{r[6]:>8d}/{r[2]} {r[4]:>14d} {r[5]:>14d}   "
              f"{res['FATROP-compiled']['start_converged']:.3f}/{res['IPOPT']['start_converged']:.3f}"
              f" {wsec['FATROP-compiled'] / wsec['IPOPT']:21.2f}x "
              f"{wconv['FATROP-compiled']:.3f}/{wconv['IPOPT']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
