"""``trajmoe ppo train`` and ``trajmoe ppo evaluate``: the deep-RL baseline (paper §IV).

The experiment itself (all four regions, Fig. 4 and 5) is ``eval.rl.reproduce_rl``, behind
``trajmoe reproduce rl``.
"""

from __future__ import annotations

import json

from eval import args as args_
from optimal_control.errors import TrajmoeError


def register(sub) -> None:
    p = sub.add_parser(
        "ppo",
        help="the PPO baseline (paper §IV): train, evaluate",
        description="PPO (stable-baselines3, the 'rl' extra) on a System's gymnasium environment "
        "(tracking.gym_env), initial states uniform in a region.",
    )
    ps = p.add_subparsers(dest="ppo_command", metavar="ACTION", required=True)

    t = ps.add_parser(
        "train",
        help="train PPO on one region (resumable)",
        description="Train PPO on a region of initial states (the system's RL task names "
        "them; full = the sampling box). Checkpoints every --checkpoint-every steps; rerun "
        "the same command after an interruption to continue from the newest checkpoint to the "
        "budget.",
    )
    t.add_argument("--region", required=True, help="a region of the system's RL task, or full")
    t.add_argument("--steps", type=int, default=None,
                   help="budget in environment steps [the RL config's budget of the region]")
    t.add_argument("--out", default=None, metavar="DIR",
                   help="run directory (default runs/rl/<system>-<region>-s<seed>)")
    t.add_argument("--system", default=None,
                   help="registered system [the RL config's, eval/configs/rl.toml]")
    t.add_argument("--seed", type=args_.seed, default=0, help="training seed [0]")
    t.add_argument("--n-envs", type=int, default=None, help="parallel environments [8]")
    t.add_argument("--vec", default="dummy", choices=("dummy", "subproc"),
                   help="DummyVecEnv (one process) or SubprocVecEnv [dummy]")
    t.add_argument("--checkpoint-every", type=int, default=100_000, metavar="STEPS")
    t.add_argument("--threads", type=args_.positive_int, default=1, help="torch threads [1]")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_train)

    e = ps.add_parser(
        "evaluate",
        help="success of a trained policy by the System's criterion",
        description="Deterministic rollouts of a trained run from its region's evaluation "
        "states (full region: the system's validation states, the MoE's; else seeded uniform "
        "states; sizes from the RL config); success is the System's criterion on the final state.",
    )
    e.add_argument("--model", required=True, metavar="DIR", help="a `ppo train` run directory")
    e.add_argument("--n", type=int, default=None,
                   help="evaluation states [the RL config's eval_n of the region]")
    e.add_argument("--seed", type=args_.seed, default=0,
                   help="seed of the evaluation states [0]")
    e.add_argument("--threads", type=args_.positive_int, default=1,
                   help="simulation threads [1]")
    e.add_argument("--json", action="store_true", help="print JSON")
    e.set_defaults(func=cmd_evaluate)


def cmd_train(args) -> int:
    from eval.rl import train

    for name in ("steps", "n_envs", "checkpoint_every"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise TrajmoeError(f"--{name.replace('_', '-')} must be a positive integer, got {v}")
    from eval.rl.settings import default_config
    from tracking.gym_env import region_bounds

    system = args.system or default_config().system
    region_bounds(system, args.region)  # an unknown system or region: one line, before --out
    out = args_.writable_dir(args.out or f"runs/rl/{system}-{args.region}-s{args.seed}",
                             "--out")
    r = train(args.region, out=out, system=system, steps=args.steps, seed=args.seed,
              n_envs=args.n_envs, vec=args.vec, checkpoint_every=args.checkpoint_every,
              threads=args.threads, progress=not args.quiet)
    how = f"resumed at {r.resumed_from}, " if r.resumed_from is not None else ""
    if r.wall_time == 0.0:
        print(f"{out}: already trained to {r.timesteps} steps (budget {r.budget})")
    else:
        print(f"{out}: trained to {r.timesteps} steps ({how}{r.wall_time:.0f} s, "
              f"{r.steps_per_second:.0f} steps/s); evaluate with `trajmoe ppo evaluate "
              f"--model {out}`")
    return 0


def cmd_evaluate(args) -> int:
    from eval.rl import evaluate_run

    if args.n is not None and args.n < 1:
        raise TrajmoeError(f"--n must be a positive integer, got {args.n}")
    rep = evaluate_run(args.model, n=args.n, seed=args.seed, nthread=args.threads)
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        paper = rep.get("paper_ppo")
        tail = f" (paper: {paper[0]}/{paper[1]})" if paper else ""
        print(f"{rep['system']} {rep['region']}, policy at {rep['timesteps']} steps: "
              f"{rep['success']}/{rep['n']} success{tail}; median final error "
              f"{rep['median_final_error']:.3g}, mean return {rep['mean_return']:.1f}")
    return 0
