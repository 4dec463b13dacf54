"""Hard systems: plans with a control margin, rollout guesses where straight lines fail, the
preflight that stops a doomed ``generate`` with its diagnosis, and the oracle's replanning row.

The acrobot tests need the example plugin (``pip install -e examples/trajmoe-acrobot``;
``.ci/run`` does it).
"""

import dataclasses
import os
import textwrap

import numpy as np
import pytest

from optimal_control.errors import PreflightError, SystemDefinitionError, TrajmoeError
from optimal_control.generate import generate
from optimal_control.ocp import Transcription
from optimal_control.registry import get_system
from tracking.physics_check import diagnose, openloop_departure, preflight
from tracking.rollout import Tracker

# a pendulum planned with the full torque of a hand-written model while MuJoCo's motor gives
# 0.3 of it, nearly time-optimal: its plans ride the bounds and MuJoCo cannot follow them
DOOMED = textwrap.dedent('''
    import dataclasses
    import casadi as ca
    from optimal_control.registry import get_system

    def dynamics(x, u):
        return ca.vertcat(x[1], u[0] - ca.sin(x[0]))

    def make_system():
        weak = get_system("pendulum[gear_scale=0.3]")
        return dataclasses.replace(weak, name="doomed", dynamics=dynamics, _cache={},
                                   ocp=dataclasses.replace(weak.ocp, control_weights=(1e-3,)))
''')


@pytest.fixture(scope="module")
def pendulum():
    return get_system("pendulum")


def _with_ocp(system, **changes):
    return dataclasses.replace(system, ocp=dataclasses.replace(system.ocp, **changes), _cache={})


def test_control_margin_shrinks_the_plans_not_the_trackers_bounds(pendulum):
    margin = _with_ocp(pendulum, control_margin=0.25)
    lo, hi = margin.ocp.plan_bounds()
    assert lo.tolist() == [-0.75] and hi.tolist() == [0.75]
    tr = Transcription(margin)
    N, nx = margin.n_knots, margin.nx
    controls = slice(N * nx, N * nx + N - 1)
    assert np.all(tr.lbx[controls] == -0.75) and np.all(tr.ubx[controls] == 0.75)
    tracker = Tracker(margin)
    assert tracker.u_lower.tolist() == [-1.0] and tracker.u_upper.tolist() == [1.0]
    # a solved plan keeps to the margin
    r = tr.solve_cold(margin.parameters("validation", 1, 0)[0], 1, margin.ocp.guesses[0])
    assert r.converged and np.abs(margin.unpack(r.z)[1]).max() <= 0.75 + 1e-8
    # no margin: the settings, and so every dataset hash, stay what they were
    assert "control_margin" not in pendulum.ocp.settings()
    assert margin.ocp.settings()["control_margin"] == 0.25
    assert margin.settings_hash() != pendulum.settings_hash()


@pytest.mark.parametrize("bad", [1.0, -0.1, "0.2", True])
def test_a_control_margin_outside_0_1_is_one_line(pendulum, bad):
    from optimal_control.registry import check_system

    with pytest.raises(SystemDefinitionError, match="control_margin") as exc:
        check_system(_with_ocp(pendulum, control_margin=bad))
    assert "\n" not in str(exc.value)


def test_an_unknown_initial_guess_strategy_is_one_line(pendulum):
    from optimal_control.registry import check_system

    with pytest.raises(SystemDefinitionError, match="'rollout'"):
        check_system(_with_ocp(pendulum, initial_guess="rollouts"))


def test_the_preflight_stops_a_doomed_run_with_its_diagnosis_and_writes_nothing(tmp_path, cli):
    plugin = tmp_path / "doomed.py"
    plugin.write_text(DOOMED)
    out = tmp_path / "data"
    res = cli("generate", f"{plugin}:make_system", "--n", "100", "--out", out, "--workers", "1",
              timeout=300)
    assert res.returncode == 2, res.stdout + res.stderr
    err = res.stderr
    assert "preflight: 5 of 5 seeded states solved; the oracle tracks" in err
    assert "nothing was written (--no-preflight goes on)" in err
    # the diagnosis: the plans saturate, leave MuJoCo's motion early, re-solving does not help
    assert "plans at the control bounds: median 9" in err  # >= 90 % of the knots
    assert "set OCP.control_margin" in err
    assert "plans leave the tolerance" in err
    assert "re-solving from the MuJoCo state did not track them either" in err
    assert not out.exists()
    # --no-preflight goes on
    res = cli("generate", f"{plugin}:make_system", "--n", "100", "--out", out, "--workers", "1",
              "--quiet", "--no-preflight", timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert (out / "manifest.json").is_file()


def test_the_preflight_passes_a_trackable_system_and_small_runs_skip_it(tmp_path, capsys):
    ds = generate("pendulum", tmp_path / "big", split="validation", n=100, seed=3,
                  progress=True)
    err = capsys.readouterr().err
    assert "preflight: 5 of 5 seeded states solved; the oracle tracks 5/5 with TVLQR" in err
    assert len(ds) == 100
    generate("pendulum", tmp_path / "small", split="validation", n=20, seed=3, progress=True)
    assert "preflight" not in capsys.readouterr().err


def test_diagnose_measures_saturation_and_the_open_loop_departure(tmp_path):
    plugin = tmp_path / "doomed.py"
    plugin.write_text(DOOMED)
    system = get_system(f"{plugin}:make_system")
    P = system.parameters("validation", 2, 0)
    check = preflight(system, P, workers=1)
    assert not check["ok"] and check["converged"] == 2
    with pytest.raises(PreflightError, match="nothing was written"):  # the Python API too
        generate(f"{plugin}:make_system", tmp_path / "data", n=100, progress=False)
    assert not (tmp_path / "data").exists()
    tr = Transcription(system)
    r = tr.solve_cold(P[0], 1, system.ocp.guesses[0])
    d = diagnose(system, P[:1], r.z[None])[0]
    assert d["at_plan_bounds"] > 0.9 and d["at_actuator_limits"] > 0.9
    assert 0 < d["openloop_leaves_at"] < d["tf"]
    # the same plan in the model that made it (full torque) stays on it longer
    strong = dataclasses.replace(system, mjcf=get_system("pendulum").mjcf, _cache={})
    t = openloop_departure(strong, P[0], r.z)
    assert t is None or t > d["openloop_leaves_at"]


def test_an_oracle_planner_row_needs_replan_every(tmp_path):
    from eval.config import ExperimentConfig

    base = textwrap.dedent('''
        system = "pendulum"
        [[models]]
        id = "snn"
        model = "snn"
        [[planners]]
        id = "oracle-replan"
        model = "oracle"
    ''')
    path = tmp_path / "c.toml"
    path.write_text(base)
    with pytest.raises(TrajmoeError, match="an 'oracle' planner needs replan_every"):
        ExperimentConfig.load(path)
    path.write_text(base + "replan_every = 0.5\n")
    assert ExperimentConfig.load(path).planners[0].model == "oracle"
    path.write_text(base.replace('model = "oracle"', 'model = "orcale"'))
    with pytest.raises(TrajmoeError, match="or be 'oracle'"):
        ExperimentConfig.load(path)


# -- the acrobot example ------------------------------------------------------------------------
acrobot_plugin = pytest.importorskip(
    "trajmoe_acrobot",
    reason="the example plugin is not installed: pip install -e examples/trajmoe-acrobot")


@pytest.fixture(scope="module")
def acrobot():
    return get_system("acrobot")


def test_rollout_guesses_converge_where_straight_lines_do_not(acrobot):
    straight = _with_ocp(acrobot, initial_guess=None, guesses=("default",))
    # measured on 12 seeded states: straight lines converged on 4 (17 % of starts), the
    # rollout guesses on all 12 (64 %); this is one where straight lines find nothing
    x0 = acrobot.parameters("validation", 2, 1)[1]
    lines = Transcription(straight)
    rollouts = Transcription(acrobot)
    for goal in range(2):
        assert not lines.solve_cold(x0, goal, "default").converged
    converged = [rollouts.solve_cold(x0, goal, g).converged
                 for goal in range(2) for g in acrobot.ocp.guesses[:2]]
    assert any(converged)
    # a guess is a seeded function of (x0, goal, name): the same twice, another name differs
    a, b = rollouts.guess(x0, 0, "rollout-0"), rollouts.guess(x0, 0, "rollout-0")
    assert np.array_equal(a, b)
    assert not np.array_equal(a, rollouts.guess(x0, 0, "rollout-1"))
    X, U, tf = acrobot.unpack(a)
    assert np.allclose(X[0], x0) and np.abs(U).max() <= 0.8 + 1e-12  # within the plan's margin


def test_the_acrobots_oracle_replans_from_the_rest_of_its_plan(acrobot):
    """Re-solving from the rest of the plan alone (``Planner(system, None)``, the oracle's
    replanning row) swings the acrobot up as well as TVLQR does, re-solving as it goes."""
    from optimal_control.planner import Planner

    # exact plans of the generator (the auto regression fixture's first training samples):
    # solving them here costs ~18 s a state
    with np.load(os.path.join(os.path.dirname(__file__), "data", "auto", "acrobot.npz")) as f:
        assert str(f["settings_hash"]) == acrobot.settings_hash()
        P, Z = f["P"][:3].astype(float), f["Z"][:3].astype(float)
    tracker = Tracker(acrobot)
    plain = tracker.rollout_batch(P, Z, workers=1)
    replanning = tracker.replace(replanner=Planner(acrobot, None, codegen=False), replan_every=1.0)
    res = replanning.rollout_batch(P, Z, workers=1)
    assert res.n_success == 3 >= plain.n_success and (res.replans > 0).all()
    assert (res.error < 0.1 * acrobot.success_tolerance).all()
