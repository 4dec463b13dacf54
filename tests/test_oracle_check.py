"""Check (d) of ``trajmoe validate-system``: exact OCP solutions tracked in MuJoCo (oracle)."""

import dataclasses
import json

import numpy as np
import pytest

from optimal_control.registry import get_system
from tracking.physics_check import ORACLE_MIN_RATE, oracle_check, validate_system
from tracking.rollout import REASONS


def _strict_json(text: str):
    """json.loads that refuses the non-standard Infinity / NaN constants."""
    def bad(c):
        raise ValueError(f"non-standard JSON constant {c}")
    return json.loads(text, parse_constant=bad)


@pytest.mark.parametrize("name", ["pendulum", "vehicle"])
def test_cli_oracle_ok_and_json_has_the_figures(name, cli):
    res = cli("validate-system", name, "--json")
    assert res.returncode == 0, res.stdout + res.stderr
    report = _strict_json(res.stdout)
    assert report["passed"]
    o = report["extra"]["oracle"]
    assert o["ok"] is True
    assert o["n"] == 20 and o["seed"] == 0
    assert o["converged"] + o["not_converged"] == 20
    assert o["converged"] == 20 and o["not_converged_samples"] == []
    assert o["success"] == o["converged"] and o["success_rate"] == 1.0
    assert o["reasons"] == {"ok": 20} and o["failures"] == []
    assert o["summary"].startswith(f"oracle_success {o['success']}/{o['converged']}")
    assert 0 <= o["max_error"] < o["success_tolerance"]
    assert o["min_rate"] == ORACLE_MIN_RATE


def test_cli_text_prints_the_oracle_line_and_zero_disables_it(cli):
    res = cli("validate-system", "pendulum", "--oracle", "3")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "oracle_success 3/3  ok" in res.stdout
    res = cli("validate-system", "pendulum", "--oracle", "0", "--json")
    assert res.returncode == 0, res.stderr
    assert "oracle" not in _strict_json(res.stdout)["extra"]
    res = cli("validate-system", "pendulum", "--oracle", "-2")
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "--oracle" in res.stderr


def test_oracle_is_seeded_on_the_validation_split():
    s = get_system("pendulum")
    a = oracle_check(s, n=4, seed=3)
    b = oracle_check(s, n=4, seed=3)
    drop = ("seconds", "solve_seconds")
    assert {k: v for k, v in a.items() if k not in drop} == \
        {k: v for k, v in b.items() if k not in drop}
    assert a["ok"] and a["summary"] == "oracle_success 4/4"


def test_heavier_pendulum_reports_failures_without_crashing():
    """MuJoCo's pendulum 3x heavier than the planning model: the torque bound no longer
    suffices, the exact (nominal) solutions miss the upright; the check says so, it does not
    raise. (The variant keeps its name only after a rename: CasADi refuses
    'pendulum[mass_scale=3.0]' as a function name.)"""
    heavy = dataclasses.replace(get_system("pendulum").variant(mass_scale=3.0), name="heavy")
    o = oracle_check(heavy, n=6)
    assert o["ok"] is False
    assert o["converged"] == 6            # the planning model is unchanged: every solve converges
    assert o["success"] < o["converged"]
    assert len(o["failures"]) == o["converged"] - o["success"]
    assert sum(o["reasons"].values()) == o["converged"]
    for f in o["failures"]:
        assert f["reason"] in REASONS and f["reason"] != "ok"
        assert f["reason"] == "missed"
        assert f["error"] is not None and f["error"] >= heavy.success_tolerance
        assert len(f["x0"]) == 2 and len(f["final_state"]) == 2
    assert f"oracle_success {o['success']}/6" in o["summary"] and "missed" in o["summary"]
    # whole report: check (b) fails too; passed is False; JSON is strict
    r = validate_system(heavy, n=50, n_sequences=1, oracle=6)
    assert not r.passed and not r.extra["oracle"]["ok"]
    _strict_json(json.dumps(r.to_dict()))


def test_slightly_heavier_pendulum_still_reaches_the_goal():
    """20% more mass: feedback absorbs it; the oracle still succeeds."""
    heavy = dataclasses.replace(get_system("pendulum").variant(mass_scale=1.2), name="heavy")
    o = oracle_check(heavy, n=6)
    assert o["ok"] and o["success"] == 6


def test_solves_that_converge_from_no_start_are_reported_not_counted():
    """A final-time bound too short for most swing-ups: infeasible samples are listed with their
    IPOPT statuses; the oracle is judged on the converged ones."""
    s = get_system("pendulum")
    short = dataclasses.replace(s, name="short",
                                ocp=dataclasses.replace(s.ocp, tf_bounds=(0.5, 3.0)))
    o = oracle_check(short, n=10)
    assert 0 < o["not_converged"] < 10
    assert o["converged"] + o["not_converged"] == 10
    assert len(o["not_converged_samples"]) == o["not_converged"]
    for f in o["not_converged_samples"]:
        assert len(f["statuses"]) == len(s.ocp.starts)
        assert "Solve_Succeeded" not in f["statuses"]
    assert o["ok"] and o["success"] == o["converged"]
    assert f"{o['not_converged']} of 10 solves converged from no start" in o["summary"]


def test_min_rate_means_all_of_twenty():
    assert np.ceil(ORACLE_MIN_RATE * 20 - 1e-9) == 20
