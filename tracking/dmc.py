"""Every System as a dm_control ``control.Environment``, so it plugs into dm_env tooling.

The observation is the OCP state; the action is the OCP control within its bounds; the reward of
a control step is minus the OCP's running cost over it, -(time_weight + u'Ru) * dt, so an
episode's return is minus the integral part of J.
"""

from __future__ import annotations

import collections

import numpy as np

from optimal_control.system import System, headless_gl

headless_gl()
from dm_control import mujoco as dm_mujoco  # noqa: E402
from dm_control.rl import control  # noqa: E402
from dm_control.suite import base  # noqa: E402
from dm_env import specs  # noqa: E402


class SystemPhysics(dm_mujoco.Physics):
    """Physics with the System's named accessors (no caller indexes qpos by number)."""

    system: System

    def state_vector(self) -> np.ndarray:
        """The OCP state of the current MuJoCo state."""
        return np.asarray(
            self.system.mujoco.from_mujoco(self.data.qpos.copy(), self.data.qvel.copy()),
            dtype=float,
        )

    def set_state_vector(self, x, u=None) -> None:
        u = np.zeros(self.system.nu) if u is None else u
        qpos, qvel = self.system.mujoco.to_mujoco(np.asarray(x, float), np.asarray(u, float))
        with self.reset_context():
            self.data.qpos[:] = qpos
            self.data.qvel[:] = qvel


def make_physics(system: System) -> SystemPhysics:
    """The System's MJCF compiled by dm_control: from its path when it has one (so relative
    includes and assets resolve beside the file), else from the XML string."""
    if system.mjcf_path is not None:
        physics = SystemPhysics.from_xml_path(system.mjcf_path)
    else:
        physics = SystemPhysics.from_xml_string(system.mjcf)
    physics.system = system
    return physics


class SystemTask(base.Task):
    """Start from a uniform initial state in the system's validation box; no termination."""

    def __init__(self, system: System, random=None):
        self._system = system
        self._last_action = np.zeros(system.nu)
        super().__init__(random=random)

    def initialize_episode(self, physics):
        s = self._system.sampling
        x0 = self.random.uniform(s.lower, s.upper)
        physics.set_state_vector(x0)
        self._last_action = np.zeros(self._system.nu)
        super().initialize_episode(physics)

    def action_spec(self, physics):
        o = self._system.ocp
        return specs.BoundedArray(
            shape=(self._system.nu,), dtype=float, minimum=np.asarray(o.u_lower),
            maximum=np.asarray(o.u_upper), name=",".join(self._system.control_names),
        )

    def before_step(self, action, physics):
        o = self._system.ocp
        u = np.clip(np.asarray(action, float), o.u_lower, o.u_upper)
        self._last_action = u
        # the MuJoCo ctrl may depend on the state (the vehicle's steering is u_theta * v)
        physics.set_control(self._system.mujoco.ctrl(physics.state_vector(), u))

    def get_observation(self, physics):
        return collections.OrderedDict(state=physics.state_vector())

    def running_cost(self, u) -> float:
        o = self._system.ocp
        return float(o.time_weight + np.sum(np.asarray(o.control_weights) * np.square(u)))

    def get_reward(self, physics):
        return -self.running_cost(self._last_action) * self.control_timestep

    def after_step(self, physics):
        pass


def environment(system: System, *, time_limit: float = 10.0, control_timestep: float = 0.02,
                random=None) -> control.Environment:
    """A dm_control Environment of ``system`` on its MJCF (control steps hold the action)."""
    physics = make_physics(system)
    task = SystemTask(system, random=random)
    n_sub = int(round(control_timestep / physics.model.opt.timestep))
    env = control.Environment(physics, task, time_limit=time_limit, n_sub_steps=n_sub)
    task.control_timestep = env.control_timestep()
    return env
