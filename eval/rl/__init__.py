"""The deep-RL baseline of paper §IV: PPO (stable-baselines3) on a system's gym task, by
initial-state region, beside the MoE tracked from the same states (Fig. 4 and 5).

By job: ``settings`` (PPO hyper-parameters, the RL config ``eval/configs/rl.toml``),
``training`` (vectorised envs, resumable training), ``policy`` (a trained run as a batched
policy, its rollouts through the shared MuJoCo loop, its evaluation), ``report`` (results
JSON, figures, table); the experiment itself (``reproduce_rl``) is here.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from eval.rl.policy import Policy, evaluate_run, rollout_policy
from eval.rl.report import format_rl_table, write_rl_page, write_rl_report
from eval.rl.settings import PPO_HYPERPARAMS, RLConfig, default_config
from eval.rl.training import (
    TrainResult,
    latest_checkpoint,
    read_curve,
    require_rl,
    train,
    write_run_json,
)
from optimal_control.errors import TrajmoeError

__all__ = ["PPO_HYPERPARAMS", "Policy", "RLConfig", "TrainResult", "evaluate_run",
           "format_rl_table", "latest_checkpoint", "moe_region_success", "read_curve",
           "reproduce_rl", "reproduce_rl_config", "require_rl", "rollout_policy", "train",
           "write_rl_page", "write_rl_report"]


def reproduce_rl_config(config: str, out_dir: str | os.PathLike, *,
                        moe_dir: str | os.PathLike | None = None, workers: int | None = None,
                        quiet: bool = False) -> dict:
    """``trajmoe reproduce rl``: the RL experiment of ``config`` (name or path); the MoE column
    from ``moe_dir``, else the config's ``moe_model`` when it exists, else left empty."""
    settings = RLConfig.load(config)
    if moe_dir is None and settings.moe_model is not None:
        default = Path(settings.moe_model)
        if (default / "model.json").is_file():
            moe_dir = default
        elif not quiet:
            print(f"no MoE at {default} (run its experiment, or pass --moe DIR): the MoE column "
                  "stays empty", flush=True)
    return reproduce_rl(out_dir, settings=settings, quiet=quiet, moe_dir=moe_dir,
                        workers=workers or 2)


def reproduce_rl(out_dir: str | os.PathLike, *, settings: RLConfig | None = None,
                 regions=None, steps: dict | int | None = None, seed: int | None = None,
                 n_envs: int | None = None, vec: str = "dummy", progress: bool = True,
                 moe_success: dict | None = None, eval_n: dict | None = None, threads: int = 1,
                 hyperparams: dict | None = None, moe_dir: str | os.PathLike | None = None,
                 workers: int = 2, quiet: bool = False, echo=print) -> dict:
    """Train (or resume) PPO on each region, evaluate, and write Fig. 4/5 as PNG + JSON.

    ``settings``: the RL config (default ``eval/configs/rl.toml``); ``regions``, ``seed``,
    ``eval_n`` override its values. ``steps``: one budget for all regions, or per region
    (default the config's). ``moe_success``: ``{region: (successes, n)}`` shown beside PPO;
    else, with ``moe_dir`` (a saved MoE of the system), computed by tracking its trajectories
    from the same states (``moe_region_success``); left empty (null) otherwise. ``quiet`` turns
    the progress bars off. Returns the results dict (also ``rl_results.json``).
    """
    from eval import provenance

    require_rl()
    t_start, started = time.perf_counter(), provenance.utc_now()
    settings = settings or default_config()
    regions = settings.regions if regions is None else tuple(regions)
    seed = settings.seed if seed is None else seed
    progress = progress and not quiet
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, reused = [], []
    for region in regions:
        budget = steps.get(region) if isinstance(steps, dict) else steps
        if (out / region / "model.zip").is_file():
            reused.append(f"PPO {region}")
        t0 = time.perf_counter()
        tr = train(region, out=out / region, system=settings.system,
                   steps=settings.budget(region) if budget is None else budget, seed=seed,
                   n_envs=n_envs, vec=vec, progress=progress, threads=threads,
                   hyperparams=hyperparams)
        n = settings.n_eval(region) if eval_n is None else eval_n.get(region)
        ev = evaluate_run(out / region, n=n, seed=0)
        paper = settings.paper_ppo.get(region)
        rows.append({
            "region": region, "timesteps": tr.timesteps,
            "train_wall_time": float(tr.config.get("wall_time", tr.wall_time)),
            "this_call_wall_time": time.perf_counter() - t0,
            "steps_per_second": tr.config["timesteps"] / max(tr.config.get("wall_time", 0), 1e-9),
            "ppo_success": ev["success"], "n": ev["n"], "ppo_success_rate": ev["success_rate"],
            "paper_ppo": None if paper is None else list(paper),
            "moe_success": None, "moe_n": None,
            "paper_moe": None if region not in settings.paper_moe
            else list(settings.paper_moe[region]),
        })
        vs = f" (paper {paper[0]}/{paper[1]})" if paper else ""
        echo(f"ppo {region}: {ev['success']}/{ev['n']} success after {tr.timesteps} steps"
             f"{vs}; train {rows[-1]['train_wall_time']:.0f} s")
    results = {"system": settings.system, "seed": seed, "regions": rows}
    if moe_success is None and moe_dir is not None:
        moe_success = moe_region_success(
            moe_dir, out, settings=settings, regions=regions, workers=workers, quiet=quiet,
            eval_n={r: (settings.n_eval(r) if eval_n is None else eval_n.get(r))
                    for r in regions})
        results["moe_model"] = str(moe_dir)
    results = write_rl_report(out, results, moe_success=moe_success, echo=echo)
    record = provenance.run_record(started=started, wall_s=time.perf_counter() - t_start,
                                   reused=reused)
    write_rl_page(out, results, record)
    return results


def moe_region_success(model_dir: str | os.PathLike, out_dir: str | os.PathLike, *,
                       settings: RLConfig | None = None, regions=None,
                       eval_n: dict | None = None, workers: int = 2,
                       quiet: bool = False) -> dict[str, tuple[int, int]]:
    """MoE success per region: ``eval.evaluation.evaluate`` of the model on each region's
    evaluation states (``region_states``, the same as PPO's), tracked by the tracker of the RL
    config's ``experiment`` (else the system's default tracker). The rollouts are cached in
    ``out_dir/moe/<region>.npz`` (keyed on the weights' checksum, the tracker and the states);
    ``out_dir/moe_success.json`` summarises them."""
    from eval.config import ExperimentConfig
    from eval.evaluation import evaluate
    from moe import ModelFileError, load_model
    from optimal_control.registry import get_system
    from tracking import Tracker
    from tracking.gym_env import region_states

    settings = settings or default_config()
    regions = settings.regions if regions is None else tuple(regions)
    try:
        model = load_model(model_dir)
    except ModelFileError as exc:
        raise TrajmoeError(str(exc)) from None
    system = get_system(settings.system)
    if model.n_features_in_ != system.nx or model.n_outputs_ != system.trajectory_dim:
        raise TrajmoeError(f"--moe {model_dir} is not a {system.name} model (it maps "
                           f"{model.n_features_in_} -> {model.n_outputs_})")
    tracker = (ExperimentConfig.load(settings.experiment).tracker(system)
               if settings.experiment else Tracker(system))
    # the weights' checksum that model.json records (verified by load_model above)
    document = json.loads((Path(model_dir) / "model.json").read_text(encoding="utf-8"))
    key = {"weights_sha256": document["weights"]["sha256"]}
    summary_path = Path(out_dir) / "moe_success.json"
    summary = {"model": str(Path(model_dir).resolve()), "regions": {}}
    for region in regions:
        n = (eval_n or {}).get(region) or settings.n_eval(region)
        states = region_states(system, region, n, seed=0)
        t0 = time.perf_counter()
        ev = evaluate(model, states, tracker, cache=Path(out_dir) / "moe" / f"{region}.npz",
                      key={**key, "region": region}, workers=workers)
        summary["regions"][region] = {"success": ev.n_success, "n": ev.n,
                                      "reasons": ev.rollouts.counts()}
        if not quiet:
            print(f"moe {region}: {ev.n_success}/{n} success "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    old = None
    if summary_path.is_file():
        try:
            old = json.loads(summary_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            old = None
    if old != json.loads(json.dumps(summary)):
        write_run_json(summary_path, summary)
    return {r: (v["success"], v["n"]) for r, v in summary["regions"].items()}
