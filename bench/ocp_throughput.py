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
    ``system.ocp.starts`` from the same initial guess, tolerance 1e-8 for both: IPOPT as the
    generator builds it (compiled C when gcc works, ``Transcription``), IPOPT and FATROP on
    CasADi's interpreted functions (the like-for-like pair). Optimality check per sample on the
    cheapest converged start: the same cost (relative 1e-6, the generator's ``IMPROVE_RTOL``),
    which is cheaper otherwise, and the same homotopy class (``system.labels``); convergence rate
    per start. FATROP needs the decision vector stage by stage (x_0, u_0, x_1, ...) and tf as a
    state carried along (tf_{k+1} = tf_k), and its gap-closing constraints as x_{k+1} - F(x_k, u_k)
    ahead of each stage's other constraints; solutions are mapped back to the paper's layout.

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
    Xg, Ug, tfg = o.initial_guess(np.asarray(x0, float), o.goals[goal], o.guesses[0], N)
    opti.set_initial(X, Xg.T)
    opti.set_initial(U, Ug.T)
    opti.set_initial(tf, tfg)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    try:
        sol = opti.solve()
        return float(sol.value(J)), True
    except RuntimeError:
        return float("inf"), False


class FatropTranscription:
    """The OCP of ``system`` in FATROP's stage-wise form (see (d) above), built once."""

    def __init__(self, system):
        import casadi as ca

        o = system.ocp
        nx, nu, N = system.nx, system.nu, o.n_knots
        self.system, self.nx, self.nu, self.N = system, nx, nu, N
        f = system.dynamics_function()
        p = ca.SX.sym("p", 2 * nx)  # x0, target
        xs = [ca.SX.sym(f"x{k}", nx + 1) for k in range(N)]  # the state, then tf
        us = [ca.SX.sym(f"u{k}", nu) for k in range(N - 1)]
        R = ca.diag(ca.DM(o.control_weights))
        w, g, equality, lbx, ubx = [], [], [], [], []
        J = o.time_weight * xs[0][nx]
        for k in range(N):
            tf_lo, tf_hi = o.tf_bounds if k == 0 else (-np.inf, np.inf)  # tf_k = tf_0
            w.append(xs[k])
            lbx += [*o.x_lower, tf_lo]
            ubx += [*o.x_upper, tf_hi]
            if k == N - 1:
                break
            w.append(us[k])
            lbx += list(o.u_lower)
            ubx += list(o.u_upper)
            x, tf, u = xs[k][:nx], xs[k][nx], us[k]
            dt = tf / (N - 1)
            g.append(xs[k + 1] - ca.vertcat(rk4(f, x, u, dt / o.substeps, o.substeps), tf))
            equality += [True] * (nx + 1)
            J = J + dt * ca.mtimes([u.T, R, u])
            if k == 0:  # stage 0's constraint: the initial state
                g.append(xs[0][:nx] - p[:nx])
                equality += [False] * nx
        g.append(xs[N - 1][:nx] - p[nx:])  # terminal target (free entries: infinite bounds)
        equality += [False] * nx
        self.ng = len(equality)
        self.lbx, self.ubx = np.array(lbx, float), np.array(ubx, float)
        self.targets, self.lbg, self.ubg = [], [], []
        for goal in o.goals:
            free = np.array([v is None for v in goal.target])
            self.targets.append(np.array([0.0 if v is None else float(v) for v in goal.target]))
            lb, ub = np.zeros(self.ng), np.zeros(self.ng)
            lb[-nx:] = np.where(free, -np.inf, 0.0)
            ub[-nx:] = np.where(free, np.inf, 0.0)
            self.lbg.append(lb)
            self.ubg.append(ub)
        nlp = {"x": ca.vertcat(*w), "p": p, "f": J, "g": ca.vertcat(*g)}
        opts = {"structure_detection": "auto", "equality": equality, "expand": True,
                "print_time": False,
                "fatrop": {"print_level": 0, "tol": 1e-8, "max_iter": 1000}}
        cwd = os.getcwd()
        with tempfile.TemporaryDirectory() as tmp:  # the interface saves a file in the cwd
            os.chdir(tmp)
            try:
                self.solver = ca.nlpsol("fatrop", "fatrop", nlp, opts)
            finally:
                os.chdir(cwd)
        stage = nx + 1 + nu
        self.x_idx = np.concatenate([k * stage + np.arange(nx) for k in range(N)])
        self.u_idx = np.concatenate([k * stage + nx + 1 + np.arange(nu) for k in range(N - 1)])
        self.tf_idx = np.arange(N) * stage + nx
        self.nw = N * (nx + 1) + (N - 1) * nu

    def solve(self, x0, goal: int, z0):
        """(converged, cost, iterations, seconds, z in the paper's layout) from guess ``z0``."""
        X, U, tf = self.system.unpack(np.asarray(z0)[None])
        w0 = np.empty(self.nw)
        w0[self.x_idx], w0[self.u_idx], w0[self.tf_idx] = X[0].ravel(), U[0].ravel(), tf[0]
        w0 = np.clip(w0, self.lbx, self.ubx)
        t0 = time.perf_counter()
        try:
            sol = self.solver(x0=w0, p=np.concatenate([np.asarray(x0, float), self.targets[goal]]),
                              lbx=self.lbx, ubx=self.ubx, lbg=self.lbg[goal], ubg=self.ubg[goal])
        except RuntimeError:
            return False, np.inf, 0, time.perf_counter() - t0, None
        elapsed = time.perf_counter() - t0
        stats = self.solver.stats()
        w = np.asarray(sol["x"]).ravel()
        ok = bool(stats.get("success")) and bool(np.all(np.isfinite(w)))
        z = self.system.pack(w[self.x_idx].reshape(self.N, self.nx),
                             w[self.u_idx].reshape(self.N - 1, self.nu), w[self.tf_idx[0]])
        return ok, float(sol["f"]) if ok else np.inf, int(stats["iter_count"]), elapsed, z


def compare_solvers(system, P):
    """Every cold start of every sample of ``P`` by each solver; see (d) in the docstring."""
    from optimal_control.ocp import Transcription, compile_library

    solvers = {"IPOPT": Transcription(system, library=compile_library(system)),
               "IPOPT-interp": Transcription(system), "FATROP-interp": FatropTranscription(system)}
    starts = system.ocp.starts
    out = {}
    for name, tr in solvers.items():
        cost = np.full((len(P), len(starts)), np.inf)
        Z = np.full((len(P), system.trajectory_dim), np.nan)
        seconds, iterations = 0.0, 0
        for i, x0 in enumerate(P):
            for s, (goal, guess) in enumerate(starts):
                z0 = solvers["IPOPT"].guess(x0, goal, guess)  # the same initial guess for all
                if name == "FATROP-interp":
                    ok, c, it, t, z = tr.solve(x0, goal, z0)
                else:
                    r = tr.solve(x0, goal, z0)
                    ok, c, it, t, z = r.converged, r.cost, r.iterations, r.time, r.z
                seconds += t
                iterations += it
                if ok:
                    cost[i, s] = c
                    if c <= cost[i].min():
                        Z[i] = z
        best = cost.min(axis=1)
        labels = np.full(len(P), -1)
        conv = np.isfinite(best)
        if conv.any():
            labels[conv] = system.labels(Z[conv])
        out[name] = {"seconds": seconds, "solves": cost.size, "iterations": iterations,
                     "start_converged": float(np.isfinite(cost).mean()), "best": best,
                     "labels": labels, "codegen": getattr(tr, "library", None) is not None}
    return out


def print_solvers(name, P, res):
    print(f"\n== {name}: IPOPT vs FATROP, every cold start of {len(P)} samples "
          f"({res['IPOPT']['solves']} solves each)")
    base = res["IPOPT"]
    print(f"{'solver':30s} {'solves/s':>9s} {'vs IPOPT':>9s} {'iter/solve':>10s} "
          f"{'ms/iter':>8s} {'starts conv.':>12s} {'samples conv.':>13s}")
    for key, label in (("IPOPT", "IPOPT (the generator's)"), ("IPOPT-interp", "IPOPT, interpreted"),
                       ("FATROP-interp", "FATROP, interpreted")):
        r = res[key]
        if key == "IPOPT" and not r["codegen"]:
            label = "IPOPT (no gcc: interpreted)"
        rate = r["solves"] / r["seconds"]
        print(f"{label:30s} {rate:9.1f} {rate / (base['solves'] / base['seconds']):8.2f}x "
              f"{r['iterations'] / r['solves']:10.1f} "
              f"{r['seconds'] / max(r['iterations'], 1) * 1e3:8.3f} "
              f"{r['start_converged']:12.3f} {np.isfinite(r['best']).mean():13.3f}")
    fr = res["FATROP-interp"]["seconds"]
    print(f"like for like (both interpreted): FATROP / IPOPT solves/s = "
          f"{res['IPOPT-interp']['seconds'] / fr:.2f}x")
    rows = []
    for a, b in (("FATROP-interp", "IPOPT"), ("FATROP-interp", "IPOPT-interp")):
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
    print("\nsystem    n  FATROP/IPOPT solves/s (generator's, interpreted)  same cost  same class"
          "  FATROP cheaper  IPOPT cheaper  starts conv. FATROP/IPOPT")
    for name, n, res, cmp in solver_rows:
        sec = {k: res[k]["solves"] / res[k]["seconds"] for k in res}
        r = cmp[0]
        print(f"{name:9s} {n:3d}  {sec['FATROP-interp'] / sec['IPOPT']:10.2f}x "
              f"{sec['FATROP-interp'] / sec['IPOPT-interp']:10.2f}x {r[3]:>22d}/{r[2]} "
              f"{r[6]:>7d}/{r[2]} {r[4]:>12d} {r[5]:>14d}   "
              f"{res['FATROP-interp']['start_converged']:.3f}/{res['IPOPT']['start_converged']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
