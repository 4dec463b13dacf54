"""Write a seeded subset of a training set as a fixture of tests/test_auto_regression.py.

    python tests/data/auto/make.py quadrotor runs/quadrotor/data/train --n 2000

Stores the subset's parameters and solutions (float32), the system's expert labels of them and
where they came from, in tests/data/auto/<system name>.npz.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from optimal_control.dataset import load_dataset, read_manifest
from optimal_control.registry import get_system


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("system", help="registered system name, or path/to/file.py[:factory]")
    parser.add_argument("data", help="a training set of that system (trajmoe generate --out)")
    parser.add_argument("--n", type=int, help="samples kept (default: all converged)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the subset [0]")
    args = parser.parse_args()
    system = get_system(args.system)
    ds = load_dataset(args.data, system=system)
    solved = np.flatnonzero(ds.converged)
    if args.n is not None and args.n < len(solved):
        solved = np.sort(np.random.default_rng(args.seed).choice(solved, args.n, replace=False))
    P, Z = ds.P[solved], ds.Z[solved]
    out = os.path.join(os.path.dirname(os.path.abspath(__file__)), f"{system.name}.npz")
    manifest = read_manifest(args.data)
    np.savez_compressed(out, P=P.astype(np.float32), Z=Z.astype(np.float32),
                        labels=system.labels(Z, "expert").astype(np.int16),
                        system=system.name, settings_hash=manifest["settings_hash"],
                        source_n=len(ds.P), seed=args.seed)
    print(f"wrote {out}: {len(P)} of {len(ds.P)} samples, {os.path.getsize(out) / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
