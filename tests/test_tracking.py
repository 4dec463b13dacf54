"""TVLQR tracking in MuJoCo: success on planning-model-feasible references, failure reasons,
determinism."""

import os

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from references import solve_ocp  # noqa: E402

import tracking  # noqa: E402
from optimal_control.systems import pendulum, vehicle  # noqa: E402


@pytest.fixture(scope="module")
def pend():
    return pendulum.make_system()


@pytest.fixture(scope="module")
def car():
    return vehicle.make_system()


@pytest.fixture(scope="module")
def pend_refs(pend):
    """Exact swing-ups: to pi, to 3 pi (unwrapped) and to -pi."""
    cases = [((0.3, 0.0), 1), ((5.8, 1.0), 2), ((1.0, -1.5), 0)]
    X0 = np.array([c[0] for c in cases])
    Z = np.stack([solve_ocp(pend, np.array(x0), g) for x0, g in cases])
    return X0, Z


@pytest.fixture(scope="module")
def car_refs(car):
    cases = [((4.0, -6.0, 0.5, 1.0), 1, "forward"), ((-3.0, 5.0, -2.0, -1.0), 1, "backward")]
    X0 = np.array([c[0] for c in cases])
    Z = np.stack([solve_ocp(car, np.array(x0), g, guess) for x0, g, guess in cases])
    return X0, Z


def test_pendulum_swing_up_succeeds(pend, pend_refs):
    X0, Z = pend_refs
    res = tracking.Tracker(pend).rollout_batch(X0, Z, workers=2, record=True)
    assert res.success.all(), res.summary()
    assert list(res.reason) == ["ok"] * 3
    assert (res.error < 0.01).all()
    # the reference's own (unwrapped) upright: raw final angles pi, 3 pi, -pi
    np.testing.assert_allclose(res.final_state[:, 0], [np.pi, 3 * np.pi, -np.pi], atol=0.02)
    assert np.nanmax(res.tracking_error) < 0.05
    # time series: lengths follow tf + settle at 50 Hz
    assert res.control_period == pytest.approx(0.02)
    for i in range(3):
        n = int(res.steps[i])
        assert n == res.horizon[i] == int(np.ceil((Z[i, -1] + 2.0) / 0.02 - 1e-9))
        assert np.isfinite(res.states[i, : n + 1]).all()
        assert np.isnan(res.states[i, n + 1:]).all()
        assert (np.abs(res.controls[i, :n]) <= 1.0).all()


def test_vehicle_forward_and_backward_succeed(car, car_refs):
    X0, Z = car_refs
    res = tracking.Tracker(car).rollout_batch(X0, Z, workers=2)
    assert res.success.all(), res.summary()
    assert (res.error < 0.05).all()


def test_random_planning_references_track_closely(pend):
    # the pendulum's MuJoCo model is its planning model: tracking error stays tiny
    X0, Z = tracking.random_reference(pend, 6, seed=3, tf=(2.0, 4.0))
    res = tracking.Tracker(pend, settle_time=0.5).rollout_batch(X0, Z, record=True)
    assert np.nanmax(res.tracking_error[:, :100]) < 1e-2


def test_failures_have_reasons_and_the_batch_finishes(pend, pend_refs):
    X0, Z = pend_refs
    good_alone = tracking.Tracker(pend).rollout_batch(X0[:1], Z[:1])
    Zb = np.repeat(Z[:1], 7, axis=0)
    X0b = np.repeat(X0[:1], 7, axis=0)
    Zb[1, 10] = np.nan                       # NaN in the reference
    Zb[2, -1] = -1.0                         # negative tf
    Zb[3, 5] = 1e12                          # absurd entry
    X0b[4] = [0.3, 1e4]                      # far from the reference: diverged at once
    X0b[5] = [np.nan, 0.0]                   # NaN initial state
    X0b[6] = [0.3, 1e30]                     # absurd initial state
    res = tracking.Tracker(pend).rollout_batch(X0b, Zb, workers=2, record=True)
    assert list(res.reason) == ["ok", "invalid-reference", "invalid-reference",
                                "invalid-reference", "diverged", "invalid-initial-state",
                                "invalid-initial-state"]
    assert list(res.success) == [True] + [False] * 6
    assert np.isinf(res.error[1:]).all()
    # the others do not disturb the good rollout
    np.testing.assert_array_equal(res.final_state[0], good_alone.final_state[0])
    assert set(res.counts()) <= set(tracking.REASONS)


def test_mujoco_instability_is_a_failure_not_a_crash(pend, pend_refs):
    X0, Z = pend_refs
    model = pend.model()
    model.opt.gravity[:] = [0.0, 0.0, -1e200]      # MuJoCo warns (bad qacc) and resets
    res = tracking.Tracker(pend, model=model, divergence_limit=np.inf).rollout_batch(X0, Z)
    assert list(res.reason) == ["diverged"] * 3 and not res.success.any()
    assert (res.steps == 1).all()
    np.testing.assert_array_equal(res.final_state, X0)     # the last state read, not the reset
    # a huge initial speed is caught by the divergence limit before any step
    res = tracking.Tracker(pend, divergence_limit=10.0).rollout_batch(
        np.array([[0.3, 500.0]]), Z[:1])
    assert res.reason[0] == "diverged" and res.steps[0] == 0


def test_initial_angle_is_taken_modulo_2pi(pend, pend_refs):
    X0, Z = pend_refs
    tr = tracking.Tracker(pend)
    a = tr.rollout_batch(X0, Z)
    b = tr.rollout_batch(X0 + [[2 * np.pi, 0.0]] * 3 - [[0, 0], [4 * np.pi, 0], [0, 0]], Z)
    assert b.success.all()
    np.testing.assert_allclose(a.final_state, b.final_state, atol=1e-9)


def test_deterministic_and_independent_of_batching(car, car_refs):
    X0, Z = car_refs
    rng = np.random.default_rng(0)
    X0 = np.repeat(X0, 3, axis=0) + rng.normal(0, 0.1, (6, 4))
    Z = np.repeat(Z, 3, axis=0)
    tr = tracking.Tracker(car)
    a = tr.rollout_batch(X0, Z, workers=2, record=True)
    seen = []
    b = tracking.Tracker(car).rollout_batch(X0, Z, workers=1, chunk_size=4, record=True,
                                            progress=seen.append)
    assert seen == [4, 6]                               # cumulative
    c = tr.rollout(X0[4], Z[4])
    assert a.final_state.tobytes() == b.final_state.tobytes()
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.controls, b.controls)
    assert c.final_state.tobytes() == a.final_state[4:5].tobytes()
    assert list(a.reason) == list(b.reason)


def test_results_select_and_concatenate(pend, pend_refs):
    X0, Z = pend_refs
    res = tracking.Tracker(pend).rollout_batch(X0, Z, record=True)
    sub = res.select([2, 0])
    assert len(sub) == 2 and sub.reason[0] == res.reason[2]
    np.testing.assert_array_equal(sub.final_state, res.final_state[[2, 0]])
    both = tracking.RolloutResults.concatenate([res.select([0]), res.select([1, 2])])
    np.testing.assert_array_equal(both.final_state, res.final_state)
    assert "3/3" in res.summary()


def test_tracker_validates_its_inputs(pend):
    with pytest.raises(ValueError, match="Q must be"):
        tracking.Tracker(pend, Q=np.eye(3))
    with pytest.raises(ValueError, match="control_rate"):
        tracking.Tracker(pend, control_rate=0)
    tr = tracking.Tracker(pend)
    with pytest.raises(ValueError, match="75 entries"):
        tr.rollout_batch(np.zeros((1, 2)), np.zeros((1, 74)))
    with pytest.raises(ValueError, match="2 entries"):
        tr.rollout_batch(np.zeros((1, 3)), np.zeros((1, 75)))
    assert tr.physics_per_control == 10


def _reasons_assigned_in_rollouts() -> set[str]:
    """Every string tracking/rollout.py stores in a ``reason`` array (or names it from)."""
    import ast
    import inspect

    import tracking.rollout

    found = set()
    for node in ast.walk(ast.parse(inspect.getsource(tracking.rollout))):
        if not isinstance(node, ast.Assign):
            continue
        names = {t.id if isinstance(t, ast.Name) else getattr(t.value, "id", None)
                 for t in node.targets if isinstance(t, (ast.Name, ast.Subscript))}
        if "reason" in names:
            found |= {c.value for c in ast.walk(node.value)
                      if isinstance(c, ast.Constant) and isinstance(c.value, str) and c.value}
    return found


def test_every_reason_a_rollout_can_give_is_in_REASONS():
    found = _reasons_assigned_in_rollouts()
    assert {"ok", "missed", "collision", "invalid-reference"} <= found  # the reading works
    assert found <= set(tracking.REASONS), found - set(tracking.REASONS)


def test_a_collision_rollout_ends_with_a_known_reason():
    """A reference straight through the quadrotor's back cylinder: reason ``collision``."""
    from optimal_control.systems import quadrotor as quad

    system = quad.make_system()
    tf = 4.0
    X = np.zeros((system.n_knots, system.nx))
    X[:, 1] = np.linspace(-5.5, 0.0, system.n_knots)
    X[:, 2] = 1.5
    X[1:-1, 4] = 5.5 / tf
    Z = system.pack(X, np.full((system.n_knots - 1, system.nu), quad.HOVER_THRUST), tf)
    res = tracking.Tracker(system).rollout_batch(X[:1], Z[None], workers=1)
    assert list(res.reason) == ["collision"]
    assert set(res.counts()) <= set(tracking.REASONS)
