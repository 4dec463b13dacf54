"""IPOPT on the planning model derived from the MJCF against the former hand-written one.

The same OCP (the system's own), the same validation samples and cold starts, one run: every
(sample, goal, guess) is solved with both models, alternating which goes first so that machine
load falls on both alike. Prints per model the converged solves, IPOPT iterations and solve
time, the time ratio derived / hand-written, and how far the two models' solutions are apart.

    python bench/derived_dynamics.py [--systems cartpole pendulum] [--n 30] [--codegen]

``--codegen`` solves with the gcc-compiled NLP libraries ``trajmoe generate`` uses (compiled
once per machine and cached; the first run compiles them), else CasADi's interpreted functions.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from optimal_control import get_system  # noqa: E402
from optimal_control.ocp import Transcription, compile_library  # noqa: E402
from tests import hand_models  # noqa: E402


def transcription(system, codegen: bool) -> Transcription:
    library = compile_library(system) if codegen else None
    return Transcription(system, library=library)


def bench(name: str, n: int, codegen: bool) -> None:
    derived = get_system(name)
    hand = dataclasses.replace(derived, dynamics=getattr(hand_models, f"{name}_dynamics"),
                               _cache={})
    t0 = time.perf_counter()
    models = {"derived": transcription(derived, codegen), "hand": transcription(hand, codegen)}
    build = time.perf_counter() - t0
    P = derived.parameters("validation", n=n, seed=0)
    stats = {k: {"time": 0.0, "iters": 0, "ok": 0} for k in models}
    dz, solves = 0.0, 0
    for i, x0 in enumerate(P):
        for goal, guess in derived.ocp.starts:
            order = list(models) if (i + goal) % 2 == 0 else list(models)[::-1]
            res = {}
            for k in order:
                r = models[k].solve_cold(x0, goal, guess)
                res[k] = r
                stats[k]["time"] += r.time
                stats[k]["iters"] += r.iterations
                stats[k]["ok"] += r.converged
            solves += 1
            if res["derived"].converged and res["hand"].converged:
                dz = max(dz, float(np.max(np.abs(res["derived"].z - res["hand"].z))))
    mode = "codegen (gcc)" if codegen else "interpreted"
    print(f"{name}: {n} validation samples x {len(derived.ocp.starts)} cold starts = {solves} "
          f"solves per model, {mode}, build {build:.1f} s")
    for k, s in stats.items():
        print(f"  {k:8s} converged {s['ok']}/{solves}  iterations {s['iters']}  "
              f"solve time {s['time']:.3f} s ({1e3 * s['time'] / max(s['iters'], 1):.3f} ms/iter)")
    ratio = stats["derived"]["time"] / stats["hand"]["time"]
    print(f"  time ratio derived / hand-written: {ratio:.3f}; "
          f"max |z_derived - z_hand| over solves both converged: {dz:.2e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="+", default=["cartpole", "pendulum"])
    ap.add_argument("--n", type=int, default=30, help="validation samples per system [30]")
    ap.add_argument("--codegen", action="store_true", help="compiled NLP libraries (gcc)")
    args = ap.parse_args()
    for name in args.systems:
        bench(name, args.n, args.codegen)


if __name__ == "__main__":
    main()
