"""``trajmoe systems`` and ``trajmoe validate-system``."""

from __future__ import annotations

import argparse
import json

from eval import args as args_
from optimal_control.errors import TrajmoeError
from optimal_control.registry import Registry, get_system

SYSTEM_HELP = "a registered system name, or a local file as path/to/file.py[:factory]"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "systems",
        help="list every registered system with its source and health",
        description="List the systems found through the `trajmoe.systems` entry points (and any "
        "--system files): source, state and control names, and health. A broken plugin is "
        "listed with its reason; the others still load.",
    )
    p.add_argument("--system", action="append", default=[], metavar="FILE.py[:FACTORY]",
                   help="also load a system from a local file (repeatable)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_systems)

    p = sub.add_parser(
        "validate-system",
        help="physics validation: MJCF vs the CasADi planning model, and oracle success",
        description="Check that (a) the MJCF compiles and matches the declared sizes, (b) the "
        "CasADi xdot agrees with MuJoCo's at seeded random (x, u) (max relative error), "
        "(c) an open-loop smooth control sequence ends at the same state in both, and (d) the "
        "exact OCP solutions (every cold start, cheapest converged) of --oracle seeded "
        "validation initial states, tracked by the default TVLQR controller in MuJoCo, reach "
        "the goal (solves that converge from no start are reported, not counted). Exit 0 "
        "within the system's declared tolerances, 1 outside them, 2 on a bad system.",
    )
    p.add_argument("system", metavar="SYSTEM", help=SYSTEM_HELP)
    p.add_argument("--n", type=int, default=1000, help="random (x, u) for check (b) [1000]")
    p.add_argument("--sequences", type=int, default=5, help="open-loop sequences for (c) [5]")
    p.add_argument("--oracle", type=int, default=20, metavar="N",
                   help="seeded validation states solved exactly and tracked for (d); 0 skips "
                   "it [20]")
    p.add_argument("--workers", type=int, default=2, help="rollout threads for (d) [2]")
    p.add_argument("--seed", type=args_.seed, default=0, help="seed of the samples [0]")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_validate)


def cmd_systems(args) -> int:
    registry = Registry()
    for spec in args.system:
        registry.load_file(spec)
    rows = []
    for e in registry.entries():
        s = e.system
        rows.append({
            "name": e.name,
            "source": e.source,
            "healthy": e.healthy,
            "error": e.error,
            "states": list(s.state_names) if s else None,
            "controls": list(s.control_names) if s else None,
            "experts": s.n_experts if s else None,
            "description": s.description if s else None,
        })
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print("no systems registered (entry-point group 'trajmoe.systems')")
    for r in rows:
        if r["healthy"]:
            print(f"{r['name']:<12} ok      states ({', '.join(r['states'])})  "
                  f"controls ({', '.join(r['controls'])})  {r['experts']} experts")
            print(f"{'':<12}         {r['description']}")
        else:
            print(f"{r['name']:<12} BROKEN  {r['error']}")
        print(f"{'':<12}         from {r['source']}")
    return 0


def _vec(v) -> str:
    return ", ".join(f"{x:.3g}" for x in v)


def cmd_validate(args) -> int:
    from tracking.physics_check import validate_system

    if args.n < 1 or args.sequences < 1:
        raise TrajmoeError("--n and --sequences must be positive integers")
    if args.oracle < 0:
        raise TrajmoeError(f"--oracle must be 0 (skip) or a positive integer, got {args.oracle}")
    if args.workers < 1:
        raise TrajmoeError(f"--workers must be a positive integer, got {args.workers}")
    system = get_system(args.system)
    report = validate_system(system, n=args.n, n_sequences=args.sequences, seed=args.seed,
                             oracle=args.oracle, workers=args.workers)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        mark = {True: "ok", False: "FAIL"}
        print(f"{report.system}: MJCF compiles (nq={report.nq}, nv={report.nv}, nu={report.nu}),"
              " sizes agree with the spec")
        print(f"  xdot, CasADi vs MuJoCo at {report.derivative_samples} random (x, u): max "
              f"relative error {report.derivative_max_rel_error:.3g} (tolerance "
              f"{report.derivative_rtol:g})  {mark[report.derivative_ok]}")
        print(f"  open loop, {report.openloop_sequences} smooth control sequences over "
              f"{report.openloop_horizon:g} s: max final-state discrepancy "
              f"{report.openloop_max_final_error:.3g} (tolerance {report.openloop_tol:g})  "
              f"{mark[report.openloop_ok]}")
        for note in report.openloop_limits:
            print(f"      {note}")
        for name, extra in report.extra.items():
            if name == "oracle":
                print(f"  oracle, exact OCP solutions of {extra['n']} seeded validation states "
                      f"tracked in MuJoCo: {extra['summary']}  {mark[extra['ok']]}")
                for f in extra["failures"][:5]:
                    err = "-" if f["error"] is None else f"{f['error']:.3g}"
                    print(f"      sample {f['sample']} x0 ({_vec(f['x0'])}): {f['reason']}, "
                          f"final error {err}")
                for f in extra["not_converged_samples"][:5]:
                    print(f"      sample {f['sample']} x0 ({_vec(f['x0'])}): no start converged "
                          f"({', '.join(sorted(set(f['statuses'])))})")
                more = len(extra["failures"]) + len(extra["not_converged_samples"]) - (
                    min(5, len(extra["failures"])) + min(5, len(extra["not_converged_samples"])))
                if more > 0:
                    print(f"      ... and {more} more (--json lists them all)")
                for line in extra.get("diagnosis", []):
                    print(f"    {line}")
                continue
            print(f"  {name}: {extra.get('summary', extra)}  {mark[extra.get('ok', True)]}")
        print("passed" if report.passed else "FAILED")
    return 0 if report.passed else 1
