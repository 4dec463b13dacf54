"""Cold solves per knot, side by side in one run: where a long-horizon system's solve time goes.

For each system and solver: the NLP compiled by gcc into a fresh directory (the compile time,
once per machine in normal use), then every cold start of ``system.ocp.starts`` at the first
``--n`` seeded validation states, solved by the compiled NLP (IPOPT as the generator does;
FATROP, the stage-wise Riccati solver, on the same starts). Prints per system and solver the
compile time, the median wall time of building a guess and of a solve, a solve's time per
knot, the iterations and time per iteration, and the share of starts that converged; then the
ratio of each row's time per knot to the first system's with the first solver (the baseline).

    python bench/cold_solves.py [--systems pendulum acrobot] [--solvers ipopt fatrop] [--n 10]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from optimal_control.fatrop import FatropTranscription  # noqa: E402
from optimal_control.ocp import Transcription, compile_library  # noqa: E402
from optimal_control.registry import get_system  # noqa: E402
from optimal_control.solve import counted_eval_warnings  # noqa: E402


def measure(name: str, solver: str, n: int) -> dict:
    system = get_system(name)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        library = compile_library(system, directory=tmp, solver=solver)
        compile_s = time.perf_counter() - t0
        if solver == "fatrop":  # IPOPT's transcription makes the same cold guesses
            tr, guesser = FatropTranscription(system, library=library), Transcription(system)
        else:
            tr = guesser = Transcription(system, library=library)
        guess_s, solve_s, iters, ok = [], [], [], []
        with counted_eval_warnings():
            for x0 in system.parameters("validation", n, 0):
                for goal, guess in system.ocp.starts:
                    t0 = time.perf_counter()
                    w0 = guesser.guess(x0, goal, guess)
                    guess_s.append(time.perf_counter() - t0)
                    r = tr.solve(x0, goal, w0)
                    solve_s.append(r.time)
                    iters.append(r.iterations)
                    ok.append(r.converged)
    solve = float(np.median(solve_s))
    it = float(np.median(iters))
    return {"system": name, "solver": solver, "knots": system.n_knots,
            "substeps": system.ocp.substeps,
            "starts": len(solve_s), "compile_s": compile_s, "guess_s": float(np.median(guess_s)),
            "solve_s": solve, "per_knot_ms": 1e3 * solve / system.n_knots, "iterations": it,
            "per_iteration_ms": 1e3 * float(np.sum(solve_s)) / max(float(np.sum(iters)), 1.0),
            "converged": float(np.mean(ok))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="+", default=["pendulum", "acrobot"])
    ap.add_argument("--solvers", nargs="+", default=["ipopt", "fatrop"],
                    choices=["ipopt", "fatrop"])
    ap.add_argument("--n", type=int, default=10, help="seeded validation states per system")
    args = ap.parse_args(argv)
    rows = [measure(name, solver, args.n) for name in args.systems for solver in args.solvers]
    base = rows[0]["per_knot_ms"]
    print(f"cold solves: every cold start at {args.n} seeded validation states, compiled NLP, "
          "one thread\n")
    print("| system | solver | knots x substeps | starts | compile (s) | guess (ms) | solve (ms) | "
          "per knot (ms) | iterations | per iteration (ms) | converged | per knot vs "
          f"{rows[0]['system']} ({rows[0]['solver']}) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['system']} | {r['solver']} | {r['knots']} x {r['substeps']} | {r['starts']} | "
              f"{r['compile_s']:.1f} | {1e3 * r['guess_s']:.1f} | {1e3 * r['solve_s']:.0f} | "
              f"{r['per_knot_ms']:.2f} | {r['iterations']:.0f} | {r['per_iteration_ms']:.2f} | "
              f"{r['converged']:.0%} | {r['per_knot_ms'] / base:.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
