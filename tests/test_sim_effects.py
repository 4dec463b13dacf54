"""Simulation effects of a robustness study: control latency and observation noise."""

import mujoco
import numpy as np
import pytest

from optimal_control import get_system
from tracking import Tracker, random_reference
from tracking.rollout import closed_loop


def _manual(model, system, x0, controls, nstep, delay):
    """The same simulation stepped one physics step at a time: the control decided at period m
    acts from physics step m * nstep + delay on."""
    data = mujoco.MjData(model)
    qpos, qvel = system.mujoco.to_mujoco(x0, np.zeros(system.nu))
    data.qpos[:], data.qvel[:] = qpos, qvel
    for k in range(len(controls) * nstep):
        decided = [m for m in range(len(controls)) if m * nstep + delay <= k]
        data.ctrl[:] = controls[decided[-1]] if decided else 0.0
        mujoco.mj_step(model, data)
    return system.mujoco.from_mujoco(data.qpos.copy(), data.qvel.copy())


@pytest.mark.parametrize("name, delay", [("pendulum", 0), ("pendulum", 3), ("pendulum", 13),
                                         ("quadrotor", 7)])  # obstacles: stepped by rollout
def test_latency_delays_each_control_by_that_many_physics_steps(name, delay):
    system = get_system(name)
    model, nstep, periods = system.model(), 10, 6
    mid = (np.asarray(system.ocp.u_lower) + np.asarray(system.ocp.u_upper)) / 2
    controls = np.array([mid * (1 + 0.3 * np.sin(1.3 * j + np.arange(system.nu)))
                         for j in range(periods)])
    x0 = system.parameters("validation", 1)
    if name == "pendulum":
        controls = np.array([[np.sin(1.3 * j)] for j in range(periods)])

    def control(j, ids, x, warned):
        return controls[min(j, periods - 1)][None, :], np.ones(len(ids), dtype=bool)

    loop = closed_loop(model, system, x0, np.zeros((1, system.nu)), control,
                       max_periods=periods, nstep=nstep, delay=delay)
    np.testing.assert_allclose(loop.final[0], _manual(model, system, x0[0], controls, nstep,
                                                      delay), rtol=0, atol=1e-12)
    if delay:  # and the delay is felt
        undelayed = _manual(model, system, x0[0], controls, nstep, 0)
        assert np.abs(loop.final[0] - undelayed).max() > 1e-6


def test_observation_noise_is_seeded_per_rollout_and_only_seen_by_the_feedback():
    system = get_system("pendulum")
    X0, Z = random_reference(system, 8, tf=(1.0, 2.0))
    nominal = Tracker(system, settle_time=0.5).rollout_batch(X0, Z, workers=1)
    noisy = Tracker(system, settle_time=0.5, obs_noise=(0.05, 0.1), noise_seed=3)
    a = noisy.rollout_batch(X0, Z, workers=1)
    b = noisy.rollout_batch(X0, Z, workers=2, chunk_size=3)  # other chunks, same noise
    np.testing.assert_array_equal(a.final_state, b.final_state)
    assert not np.allclose(a.final_state, nominal.final_state)
    other = Tracker(system, settle_time=0.5, obs_noise=(0.05, 0.1), noise_seed=4)
    assert not np.allclose(other.rollout_batch(X0, Z, workers=1).final_state, a.final_state)
    assert noisy.settings()["noise_seed"] == 3 and "latency" not in noisy.settings()
    zero = Tracker(system, settle_time=0.5, obs_noise=0.0).rollout_batch(X0, Z, workers=1)
    np.testing.assert_array_equal(zero.final_state, nominal.final_state)


def test_bad_effects_are_refused():
    system = get_system("pendulum")
    with pytest.raises(ValueError, match="latency"):
        Tracker(system, latency=-1)
    with pytest.raises(ValueError, match="obs_noise"):
        Tracker(system, obs_noise=(-0.1, 0.0))


def test_forces_are_mujocos_xfrc_applied_held_over_each_period():
    system = get_system("pendulum")
    model, nstep, periods = system.model(), 10, 5
    x0 = np.array([[0.3, 0.0]])
    wrench = np.zeros((model.nbody, 6))
    wrench[1, 0] = 0.4  # a force along x on the pole's centre of mass

    def control(j, ids, x, warned):
        return np.zeros((len(ids), 1)), np.ones(len(ids), dtype=bool)

    loop = closed_loop(model, system, x0, np.zeros((1, 1)), control, max_periods=periods,
                       nstep=nstep, forces=lambda j, ids: np.broadcast_to(
                           wrench * (j == 2), (len(ids), *wrench.shape)))
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = system.mujoco.to_mujoco(x0[0], np.zeros(1))
    for k in range(periods * nstep):
        data.xfrc_applied[:] = wrench * (k // nstep == 2)
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(loop.final[0], system.mujoco.from_mujoco(data.qpos, data.qvel),
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("effect", [{"wind": 0.05}, {"push": 0.3}])
def test_wind_and_push_are_seeded_per_rollout_and_change_the_physics(effect):
    system = get_system("pendulum")
    X0, Z = random_reference(system, 8, tf=(1.0, 2.0))
    nominal = Tracker(system, settle_time=0.5).rollout_batch(X0, Z, workers=1)
    forced = Tracker(system, settle_time=0.5, noise_seed=1, **effect)
    a = forced.rollout_batch(X0, Z, workers=1)
    b = forced.rollout_batch(X0, Z, workers=2, chunk_size=3)
    np.testing.assert_array_equal(a.final_state, b.final_state)
    assert np.abs(a.final_state - nominal.final_state).max() > 1e-4
    reseeded = Tracker(system, settle_time=0.5, noise_seed=2, **effect)
    assert not np.allclose(reseeded.rollout_batch(X0, Z, workers=1).final_state, a.final_state)
    assert forced.settings()[next(iter(effect))] == next(iter(effect.values()))
    assert forced.settings()["noise_seed"] == 1 and "noise_seed" not in Tracker(system).settings()


def test_a_push_acts_once_at_its_drawn_time():
    system = get_system("pendulum")
    X0, Z = random_reference(system, 4, tf=(1.0, 2.0))
    tracker = Tracker(system, settle_time=0.5, push=0.5, noise_seed=0)
    forces = tracker._external_forces(np.arange(4), Z[:, -1])
    active = np.array([[np.abs(forces(j, np.arange(4))).max(axis=(1, 2)) > 0 for j in range(200)]])
    per_rollout = active[0].sum(axis=0)
    np.testing.assert_array_equal(per_rollout, 1)
    when = active[0].argmax(axis=0) * tracker.control_period
    assert (when < Z[:, -1]).all()
    # the velocity change over the period: mass x (push / period) for one period
    f = forces(int(active[0].argmax(axis=0)[0]), np.arange(1))[0, 1, :3]
    np.testing.assert_allclose(np.linalg.norm(f) * tracker.control_period, 0.5 * 1.0)
    assert abs(f[2]) < 1e-12  # perpendicular to gravity


def test_bad_forces_are_refused():
    system = get_system("pendulum")
    for effect in ({"wind": -1.0}, {"push": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(effect))):
            Tracker(system, **effect)


def test_a_policy_meets_the_same_effects_as_a_tracked_plan():
    """rollout_policy: latency delays its controls, noise is what it observes (seeded per draw
    id), a push moves the bodies; nominal episodes are unchanged by the machinery."""
    from tracking.gym_env import TaskSpec

    system = get_system("pendulum")
    task = TaskSpec.make(system, max_steps=20)
    X0 = system.parameters("validation", 6, seed=1)
    seen = []

    def policy(obs, lo, hi):
        seen.append(np.array(obs))
        return np.tanh(obs[:, :1])  # a smooth feedback of the observation

    base = Tracker(system)
    nominal = base.rollout_policy(policy, X0, task)
    first = seen[0]
    assert base.rollout_policy(policy, X0, task).final_state.tolist() == \
        nominal.final_state.tolist()
    for effect in ({"latency": 7}, {"obs_noise": 0.05}, {"push": 0.5}, {"wind": 0.2}):
        tracker = base.replace(**effect)
        seen.clear()
        a = tracker.rollout_policy(policy, X0, task, draw_ids=np.arange(10, 16))
        b = tracker.rollout_policy(policy, X0, task, draw_ids=np.arange(10, 16))
        np.testing.assert_array_equal(a.final_state, b.final_state)  # seeded by draw id
        assert np.abs(a.final_state - nominal.final_state).max() > 1e-4, effect
        assert a.settings[next(iter(effect))] == tracker.effects()[next(iter(effect))]
        if "obs_noise" in effect:  # the first observation is the state plus that noise
            noise = tracker._observation_noise(np.arange(10, 16), 1)[:, 0]
            np.testing.assert_allclose(seen[0], task.observe(X0 + noise))
            assert not np.allclose(seen[0], first)
