"""The quadrotor among obstacles: labels by winding, MuJoCo collisions, the obstacle constraints."""

import dataclasses

import numpy as np
import pytest

from optimal_control import SystemDefinitionError
from optimal_control.ocp import Transcription
from optimal_control.registry import get_system
from optimal_control.systems import quadrotor as quad
from tracking.gym_env import SystemEnv
from tracking.rollout import Tracker


@pytest.fixture(scope="module")
def system():
    return get_system("quadrotor")


def start(x=0.0, y=-5.5, z=1.5):
    x0 = np.zeros(12)
    x0[:3] = (x, y, z)
    return x0


def test_euler_quaternion_round_trip():
    rng = np.random.default_rng(0)
    rpy = rng.uniform([-1.2, -1.2, -np.pi], [1.2, 1.2, np.pi], size=(100, 3))
    np.testing.assert_allclose(quad.quat_to_euler(quad.euler_to_quat(rpy)), rpy, atol=1e-12)


def test_labels_of_hand_made_paths_passing_each_side(system):
    # a path through waypoints on the named side of each cylinder (left, right, back)
    for guess in system.ocp.guesses:
        for x in (-3.0, 0.0, 3.0):
            X, U, tf = quad.initial_guess(start(x), system.ocp.goals[0], guess, system.n_knots)
            label = quad.expert_labels(system, system.pack(X, U, tf)[None])[0]
            assert quad.class_name(label) == guess, (guess, x)
    # a straight path beside all three cylinders, on the +x side: passes each on its +x side
    X = np.zeros((system.n_knots, 12))
    X[:, 0] = np.linspace(3.0, 2.0, system.n_knots)
    X[:, 1] = np.linspace(-5.5, 0.0, system.n_knots)
    Z = system.pack(X, np.zeros((system.n_knots - 1, 4)), 3.0)
    assert quad.class_name(quad.expert_labels(system, Z[None])[0]) == "RRR"
    X[:, 0] = -X[:, 0]
    Z = system.pack(X, np.zeros((system.n_knots - 1, 4)), 3.0)
    assert quad.class_name(quad.expert_labels(system, Z[None])[0]) == "LLL"


def test_obstacles_come_from_the_mjcf(system):
    names = [name for name, *_ in quad.obstacles()]
    assert tuple(names) == system.obstacle_geoms and len(names) == 3
    model = system.model()
    for name, x, y, r in quad.obstacles():
        g = model.geom(name)
        assert (x, y, r) == (g.pos[0], g.pos[1], g.size[0])


@pytest.fixture(scope="module")
def solved(system):
    """The optimum from two starts (every cold start, interpreted NLP functions)."""
    tr = Transcription(system)
    P = np.array([start(-0.3), start(2.5, -6.0, 1.3)])
    Z = [min((tr.solve_cold(x0, 0, g) for g in system.ocp.guesses), key=lambda r: r.cost).z
         for x0 in P]
    return P, np.array(Z)


def test_optimal_paths_keep_their_clearance_and_track_without_collision(system, solved):
    P, Z = solved
    X, _, _ = system.unpack(Z)
    for _, cx, cy, r in quad.obstacles():
        d = np.hypot(X[..., 0] - cx, X[..., 1] - cy)
        assert d.min() >= quad.clearance(r) - 1e-6
    res = Tracker(system).rollout_batch(P, Z, workers=1)
    assert list(res.reason) == ["ok", "ok"], res.summary()


def test_a_rollout_driven_into_an_obstacle_fails_as_collision(system, solved):
    """A reference straight through the back cylinder: MuJoCo's contact ends the rollout there."""
    P, Z = solved
    X, U, tf = system.unpack(Z[0])
    x0 = start(0.0)
    X = np.zeros_like(X)
    X[:, 1] = np.linspace(-5.5, 0.0, system.n_knots)
    X[:, 2] = 1.5
    X[1:-1, 4] = 5.5 / tf
    bad = system.pack(X, np.full_like(U, quad.HOVER_THRUST), tf)
    res = Tracker(system).rollout_batch(np.array([x0, P[0]]), np.array([bad, Z[0]]), workers=1,
                                        record=True)
    assert list(res.reason) == ["collision", "ok"]
    assert not res.success[0] and res.counts() == {"collision": 1, "ok": 1}
    # it stopped where the vehicle's reach meets the back cylinder (y = -1.5, radius 0.3)
    assert -1.5 - 0.3 - quad.REACH - 0.05 < res.final_state[0, 1] < -1.5 - 0.3


def test_gym_env_ends_an_episode_at_a_collision(system):
    env = SystemEnv(system)
    x0 = start(0.0, -2.3)
    x0[4] = 3.0  # flying at the back cylinder
    env.reset(seed=0, options={"state": x0})
    for _ in range(10):
        obs, reward, terminated, truncated, info = env.step(np.full(4, quad.HOVER_THRUST))
        if terminated:
            break
    assert terminated and info["collision"] and not info["is_success"]
    assert reward == env.task.failure_reward


def test_obstacle_geoms_are_checked(system):
    with pytest.raises(SystemDefinitionError, match="does not have: nowhere"):
        dataclasses.replace(system, obstacle_geoms=("nowhere",), _cache={})
    # without the back cylinder as an obstacle, a contact with it would count as none
    with pytest.raises(SystemDefinitionError, match="can collide but neither is an obstacle"):
        dataclasses.replace(system, obstacle_geoms=system.obstacle_geoms[:2], _cache={})


def test_policy_rollout_at_a_collision_matches_the_gym_env(system):
    """The batched policy loop stops at the same physics step as the env, with its rewards."""
    from tracking.gym_env import TaskSpec

    x0 = start(0.0, -2.3)
    x0[4] = 3.0
    hover = lambda obs, lo, hi: np.full((len(obs), 4), quad.HOVER_THRUST)  # noqa: E731
    task = TaskSpec.make(system)
    res = Tracker(system).rollout_policy(hover, x0[None], task)
    env = SystemEnv(system)
    env.reset(seed=0, options={"state": x0})
    total, terminated = 0.0, False
    while not terminated:
        _, reward, terminated, _, info = env.step(np.full(4, quad.HOVER_THRUST))
        total += reward
    assert list(res.reason) == ["collision"] and info["collision"]
    assert res.returns[0] == pytest.approx(total)
    np.testing.assert_allclose(res.final_state[0], info["state"], atol=1e-9)
