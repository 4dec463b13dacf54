"""The PPO baseline: the gymnasium environment against the System, training, evaluation, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402

from optimal_control.registry import get_system  # noqa: E402
from tracking import gym_env  # noqa: E402
from tracking.gym_env import SystemEnv, region_states  # noqa: E402

Q = np.array([0.1, 0.1, 0.05, 0.1])
R = np.array([0.1, 0.1])
# small and fast: a 512-sample update
TINY = {"n_envs": 2, "n_steps": 256, "batch_size": 128, "n_epochs": 4}


@pytest.fixture(scope="module")
def vehicle():
    return get_system("vehicle")


def test_make_by_id_and_observation_layout(vehicle):
    env = gym.make("tracking.gym_env:trajmoe/Vehicle-v0", region="small")
    x0 = np.array([6.0, 7.0, 0.4, -1.2])
    obs, info = env.reset(seed=0, options={"state": x0})
    np.testing.assert_allclose(info["state"], x0, atol=1e-12)
    np.testing.assert_allclose(obs, [6.0, 7.0, np.sin(0.4), np.cos(0.4), -1.2], rtol=1e-6)
    assert env.observation_space.shape == (5,)
    np.testing.assert_array_equal(env.action_space.low, [-1.0, -5.0])
    np.testing.assert_array_equal(env.action_space.high, [1.0, 5.0])
    gym_env.register_envs()          # idempotent; the plain id works once registered
    pend = gym.make("trajmoe/Pendulum-v0")
    obs, info = pend.reset(seed=0, options={"state": [0.3, -0.7]})
    np.testing.assert_allclose(obs, [np.sin(0.3), np.cos(0.3), -0.7], rtol=1e-6)


def test_importing_the_env_module_builds_no_system():
    """Registration is by name: a system (its MJCF compiled) is built when its env is made."""
    import subprocess
    import sys

    code = ("import gymnasium, tracking.gym_env\n"
            "from optimal_control.registry import default_registry\n"
            "installed = default_registry()\n"
            "assert installed._entries == {}, sorted(installed._entries)\n"
            "assert 'trajmoe/Pendulum-v0' in gymnasium.registry\n"
            "assert 'trajmoe/Vehicle-v0' in gymnasium.registry\n"
            "gymnasium.make('trajmoe/Pendulum-v0')\n"
            "assert sorted(installed._entries) == ['pendulum'], sorted(installed._entries)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]


def test_register_envs_with_build_registers_every_rl_task_id(vehicle):
    from gymnasium.envs.registration import registry

    gym_env.register_envs(build=True)
    assert vehicle.rl_task.env_id in registry
    assert registry[vehicle.rl_task.env_id].kwargs == {"system": "vehicle"}


def test_one_step_equals_mujoco_with_the_same_ctrl(vehicle):
    env = SystemEnv("vehicle", "full")
    x0, u = np.array([3.0, -2.0, 1.0, 2.0]), np.array([0.5, -3.0])
    env.reset(seed=0, options={"state": x0})
    _, r, term, trunc, info = env.step(u)

    model = vehicle.model()
    data = mujoco.MjData(model)
    qpos, qvel = vehicle.mujoco.to_mujoco(x0, np.zeros(2))
    data.qpos[:], data.qvel[:] = qpos, qvel
    data.ctrl[:] = vehicle.mujoco.ctrl(x0, u)      # state-dependent: (u_v, u_theta * v, 0)
    mujoco.mj_step(model, data, nstep=int(round(0.1 / model.opt.timestep)))
    x1 = vehicle.mujoco.from_mujoco(data.qpos, data.qvel)
    np.testing.assert_allclose(info["state"], x1, rtol=0, atol=1e-12)
    # and the planning model agrees to first order over 0.1 s
    assert np.abs(x1 - (x0 + 0.1 * vehicle.xdot(x0, u)[0])).max() < 0.1
    # far from the goal: the cost branch on the wrapped state
    s = x1.copy()
    s[2] = (s[2] + np.pi) % (2 * np.pi) - np.pi
    assert np.linalg.norm(s) > 1
    assert r == pytest.approx(-(Q @ s**2 + R @ u**2 + 1.0) * 0.1, rel=1e-12)
    assert not term and not trunc
    # out-of-bounds actions are clipped
    env.reset(options={"state": x0})
    _, r_clip, *_ = env.step(np.array([7.0, -30.0]))
    env.reset(options={"state": x0})
    _, r_bound, *_ = env.step(np.array([1.0, -5.0]))
    assert r_clip == r_bound


def test_reward_shaping_and_termination():
    env = SystemEnv("vehicle", "full")
    # at rest inside ||s|| < 1: reward 1 - ||s||, no termination
    env.reset(options={"state": [0.3, 0.4, 0.0, 0.0]})
    _, r, term, trunc, info = env.step(np.zeros(2))
    assert info["distance"] == pytest.approx(0.5, abs=1e-9)
    assert r == pytest.approx(0.5, abs=1e-9) and not term and not trunc
    # inside ||s|| < 0.1 (angles wrapped: heading 2 pi is the goal's): +1 and the episode ends
    env.reset(options={"state": [0.05, 0.0, 2 * np.pi, 0.0]})
    _, r, term, trunc, info = env.step(np.zeros(2))
    assert r == 1.0 and term and not trunc and info["is_success"]


def test_truncation_at_100_steps_and_seeded_region_sampling():
    env = SystemEnv("vehicle", "small")
    x0s = []
    for _ in range(2):
        _, info = env.reset(seed=123)
        x0s.append(info["state"])
    np.testing.assert_array_equal(x0s[0], x0s[1])
    x0 = x0s[0]
    assert 5 <= x0[0] <= 10 and 5 <= x0[1] <= 10 and x0[2] == 0 and x0[3] == 0
    for t in range(1, 101):
        _, _, term, trunc, info = env.step(np.zeros(2))
        assert not term
        assert trunc == (t == 100)
    assert info["is_success"] is False
    X = region_states("vehicle", "medhard", 200, seed=0)
    assert X.shape == (200, 4) and (X[:, 0] >= -10).all() and (X[:, 1] >= 5).all()
    np.testing.assert_array_equal(X, region_states("vehicle", "medhard", 200, seed=0))
    np.testing.assert_array_equal(region_states("vehicle", "full", 50),
                                  get_system("vehicle").parameters("validation", 50, seed=0))


def test_batched_rollouts_equal_the_env(vehicle):
    from eval.rl import rollout_policy

    rng = np.random.default_rng(0)
    W = rng.normal(size=(5, 2)) * 0.3

    def policy(obs, lo, hi):
        return np.clip(np.tanh(obs @ W) * hi, lo, hi)

    X0 = np.array([[6.0, 7.0, 0.0, 0.0], [0.05, 0.0, 0.0, 0.0], [-8.0, 9.0, 2.0, -1.0]])
    res = rollout_policy(policy, X0, system="vehicle")
    env = SystemEnv(vehicle, "full")
    for i, x0 in enumerate(X0):
        obs, _ = env.reset(options={"state": x0})
        ret, n, done = 0.0, 0, False
        while not done:
            a = policy(obs[None].astype(float), env.action_space.low.astype(float),
                       env.action_space.high.astype(float))[0]
            obs, r, term, trunc, info = env.step(a)
            ret, n, done = ret + r, n + 1, term or trunc
        np.testing.assert_allclose(res.final_state[i], info["state"], atol=1e-5)
        assert res.steps[i] == n and res.success[i] == info["is_success"]
        assert res.returns[i] == pytest.approx(ret, rel=1e-5, abs=1e-5)
        assert res.reached[i] == term
    # a zero policy at the goal ends in one step
    res = rollout_policy(lambda obs, lo, hi: np.zeros((len(obs), 2)), X0[1:2], system="vehicle")
    assert res.reached[0] and res.steps[0] == 1 and res.success[0]


def test_train_resume_evaluate_and_cli(tmp_path, monkeypatch):
    import tempfile

    import eval.cli
    from eval.rl import evaluate_run, latest_checkpoint, read_curve, train

    system_tmp = tmp_path / "system-tmp"
    system_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(system_tmp))
    out = tmp_path / "small"
    r = train("small", out=out, steps=2048, progress=False, checkpoint_every=1024,
              hyperparams=TINY)
    assert r.timesteps == 2048 and (out / "model.zip").exists()
    assert not list(system_tmp.glob("SB3-*"))  # SB3 makes its logger folder there by default
    ck = latest_checkpoint(out)
    assert ck is not None and ck[0] == 1024   # saved at rollout starts: 0, 512, 1024, 1536
    # a kill after the last checkpoint: the final model is gone; training resumes from it
    (out / "model.zip").unlink()
    cfg = json.loads((out / "config.json").read_text())
    cfg["timesteps"] = ck[0]
    (out / "config.json").write_text(json.dumps(cfg))
    r2 = train("small", out=out, steps=3072, progress=False, checkpoint_every=1024,
               hyperparams=TINY)
    assert r2.resumed_from == 1024 and r2.timesteps == 3072
    cfg2 = json.loads((out / "config.json").read_text())
    assert cfg2["timesteps"] == 3072 and cfg2["wall_time"] > 0
    assert "1024" in cfg2["checkpoint_wall_time"]
    assert {"python", "stable-baselines3", "gymnasium", "torch"} <= set(cfg2["versions"])
    assert not [p.name for p in out.rglob(".tmp-*")]  # every file renamed into place
    curve = read_curve(out)
    steps = [c["timesteps"] for c in curve]
    assert steps == sorted(steps) and steps[-1] == 3072
    # a finished run returns at once; a different configuration is refused
    assert train("small", out=out, steps=3072, progress=False, hyperparams=TINY).wall_time == 0
    from optimal_control.errors import TrajmoeError
    with pytest.raises(TrajmoeError, match="different PPO run"):
        train("small", out=out, steps=3072, progress=False, seed=5, hyperparams=TINY)

    rep = evaluate_run(out, n=20)
    assert rep["n"] == 20 and 0 <= rep["success"] <= 20 and rep["region"] == "small"

    assert eval.cli.main(["ppo", "evaluate", "--model", str(out), "--n", "10", "--json"]) == 0
    assert eval.cli.main(["ppo", "evaluate", "--model", str(tmp_path / "nothing")]) == 2
    assert eval.cli.main(["ppo", "train", "--region", "small", "--steps", "512", "--n-envs", "2",
                          "--quiet", "--out", str(tmp_path / "cli")]) == 0
    assert (tmp_path / "cli" / "model.zip").exists()
    assert eval.cli.main(["ppo", "train", "--region", "small", "--steps", "0",
                          "--out", str(tmp_path / "x")]) == 2


def test_reproduce_rl_writes_figures(tmp_path):
    from eval.rl import reproduce_rl, write_rl_report

    lines = []
    res = reproduce_rl(tmp_path, regions=("small",), steps=1024, eval_n={"small": 10},
                       progress=False, hyperparams=TINY, echo=lines.append)
    row = res["regions"][0]
    assert row["n"] == 10 and row["paper_ppo"] == [200, 200] and row["moe_success"] is None
    for name in ("fig4_learning_curve.png", "fig5_success.png", "fig4_learning_curve.json",
                 "fig5_success.json", "rl_results.json"):
        assert (tmp_path / name).stat().st_size > 0
    # the report page says what made it, and `trajmoe publish` takes it with its figures
    page = (tmp_path / "rl.md").read_text()
    assert "| date | commit | command | machine | wall time |" in page
    assert f"| small | 1,024 | {row['ppo_success']}/10 | 200/200 |" in page
    from eval.publish import publish

    published = publish(tmp_path, tmp_path / "docs", name="rl")
    assert "![fig5_success](rl/fig5_success.png)" in published.read_text()
    assert (tmp_path / "docs" / "rl" / "fig4_learning_curve.png").is_file()
    res = write_rl_report(tmp_path, moe_success={"small": (9, 10)}, echo=lines.append)
    assert res["regions"][0]["moe_success"] == 9
    assert "9/10" in lines[-1] and "200/200" in lines[-1]


def test_reproduce_rl_fills_the_moe_column_from_a_saved_model(tmp_path):
    from eval.rl import moe_region_success, reproduce_rl
    from moe import MoE
    from optimal_control.generate import generate

    ds = generate("vehicle", tmp_path / "data", n=24, seed=0, jit=False, progress=False)
    P, Z = ds.training_arrays()
    model = MoE(2, clustering="kmeans", classifier_hidden=(8,), regressor_hidden=(8,),
                max_epochs=3, random_state=0).fit(P, Z)
    model.save(tmp_path / "moe")
    res = reproduce_rl(tmp_path / "rl", regions=("small",), steps=1024, eval_n={"small": 4},
                       progress=False, hyperparams=TINY, moe_dir=tmp_path / "moe",
                       workers=1, quiet=True, echo=lambda s: None)
    row = res["regions"][0]
    assert row["moe_n"] == 4 and 0 <= row["moe_success"] <= 4
    cache = tmp_path / "rl" / "moe_success.json"
    saved = json.loads(cache.read_text())
    assert saved["regions"]["small"]["n"] == 4
    assert sum(saved["regions"]["small"]["reasons"].values()) == 4
    mtime = cache.stat().st_mtime_ns
    again = moe_region_success(tmp_path / "moe", tmp_path / "rl", regions=("small",),
                               eval_n={"small": 4}, workers=1, quiet=True)
    assert again == {"small": (row["moe_success"], 4)} and cache.stat().st_mtime_ns == mtime


RL_EXPERIMENT = """
system = "pendulum"
workers = 1
[data]
train_n = 60
validation_n = 8
[rl]
steps = 1024
n_envs = 2
[[models]]
id = "snn"
model = "snn"
hidden = [10]
max_epochs = 5
"""


def test_an_experiment_config_with_an_rl_table_adds_a_ppo_row(tmp_path, cli):
    from eval.config import ExperimentConfig
    from eval.experiment import run_experiment

    path = tmp_path / "exp.toml"
    path.write_text(RL_EXPERIMENT)
    cfg = ExperimentConfig.load(path)
    first = run_experiment(cfg, tmp_path / "run", quiet=True)
    ppo = first.rows[-1]
    assert ppo["id"] == "ppo-full" and ppo["n"] == 8 and ppo["timesteps"] >= 1024
    assert ppo["validation_error"] is None and ppo["oracle_success"] == first.rows[0]["n"]
    assert sum(ppo["reasons"].values()) == 8 and "ppo-full" in first.errors
    md = (tmp_path / "run" / "pendulum.md").read_text()
    assert "| ppo-full | — | — |" in md
    again = run_experiment(cfg, tmp_path / "run", quiet=True)  # trained and evaluated: reused
    assert again.rows[-1]["success"] == ppo["success"]
    assert again.rows[-1]["fit_seconds"] == ppo["fit_seconds"]
    # the PPO row in a robustness study: its episodes in the perturbed physics, cached
    from eval.robustness import run_robustness

    study_path = tmp_path / "study.toml"
    study_path.write_text(RL_EXPERIMENT + """
[robustness]
models = ["ppo-full"]
families = ["mass", "push"]
grid = 1
draws = 0
[robustness.ranges]
push = { in_range = [0, 0.5], extreme = [0, 3.0] }
""")
    study = ExperimentConfig.load(study_path)
    report = run_robustness(study, tmp_path / "run", quiet=True)
    assert report["sources"] == ["oracle", "ppo-full"]
    assert report["splits"]["ppo-full"]["nominal"]["success"] == ppo["success"]
    assert report["splits"]["ppo-full"]["extreme"]["n"] == 2 * 8
    pushed = [r for r in report["per_value"] if r["source"] == "ppo-full" and r["family"] == "push"]
    assert all(r["tracker_effects"]["push"] == r["value"] for r in pushed)
    assert any((tmp_path / "run" / "robustness" / "rollouts" / "ppo-full").glob("push-*.npz"))
    path.write_text(RL_EXPERIMENT.replace("n_envs = 2", "n_envs = 2\nregions = [\"nope\"]"))
    res = cli("run", path, "--out", tmp_path / "bad")
    assert res.returncode == 2 and "unknown region 'nope'" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_a_ppo_run_of_an_edited_system_is_refused_not_reused(tmp_path):
    """The run's identity holds the system's hashes: after an MJCF edit under the same name and
    file, the old policy is not handed back."""
    from eval.rl import train
    from optimal_control import registry
    from optimal_control.errors import TrajmoeError

    plugin = tmp_path / "edited.py"
    body = "from optimal_control import get_system\n\ndef make_system():\n    return {}\n"
    plugin.write_text(body.format('get_system("vehicle")'))
    spec, out = f"{plugin}:make_system", tmp_path / "run"
    first = train("small", out=out, system=spec, steps=512, progress=False, hyperparams=TINY)
    assert first.timesteps == 512
    plugin.write_text(body.format('get_system("vehicle").variant(mass_scale=1.5)'))
    registry._file_registry.cache_clear()  # a new process would read the edited file
    try:
        with pytest.raises(TrajmoeError, match="different PPO run .*the system's mjcf"):
            train("small", out=out, system=spec, steps=512, progress=False, hyperparams=TINY)
    finally:
        registry._file_registry.cache_clear()
