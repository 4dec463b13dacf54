"""Every System as a gymnasium environment on its MuJoCo model (the deep-RL baseline, paper §IV).

- Observation: the OCP state with each angle replaced in place by (sin, cos): the vehicle gives
  [x, y, sin θ, cos θ, v], the pendulum [sin θ, cos θ, ω].
- Action: the OCP controls, a Box within their bounds (clipped).
- Step: one control period ``control_dt`` (0.1 s) of MuJoCo physics steps with a zero-order hold
  of ``ctrl = system.mujoco.ctrl(x, u)`` at the period's start (as ``tracking.rollout`` does; for
  the vehicle the steering command u_θ·v is held over the period).
- Reward (the authors' code), on the error s = state − goal with angles wrapped:
  ``‖s‖ < goal_radius (0.1)``: +1 and the episode terminates; else ``‖s‖ < 1``: 1 − ‖s‖; else
  −(Σ Q s² + Σ R a² + 1)·dt, Q and R from the system's ``rl_task`` (``RLTask``; 0.1 everywhere
  for a system without one).
- A system with ``obstacle_geoms`` is stepped one physics step at a time: a contact ends the
  episode (terminated) with the reward ``failure_reward`` (as a non-finite state does), and
  ``info["collision"]`` says so.
- Episodes are truncated after ``max_steps`` (100) steps. Initial states are uniform in the
  selected region (a named one of ``rl_task.regions``, "full" = the sampling box, or explicit
  bounds), from the ``reset`` seed.

``info`` carries the OCP ``state``, the ``distance`` ‖s‖ and, at an episode's end,
``is_success`` by the System's own criterion ``system.succeeded`` on the final state.

Registration: ``register_envs()`` registers ``trajmoe/<Name>-v0`` (``default_env_id``) for every
installed system without building any: a system (its MJCF compiled) is built when an env is
made. ``register_envs(build=True)`` also builds them all and registers an ``rl_task.env_id``
that names another id. Importing this module calls ``register_envs()``: gymnasium ≥ 1.0 no
longer loads the ``gymnasium.envs`` entry-point group on import (0.2x did, through
``load_plugin_envs``), so ``gymnasium.make("tracking.gym_env:trajmoe/Vehicle-v0")`` (module
prefix: imports this module, which registers) is the form that works everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from optimal_control.system import RLTask, System, wrap_angle

__all__ = ["SystemEnv", "TaskSpec", "as_system", "default_env_id", "region_bounds",
           "region_names", "region_states", "register_envs"]


def as_system(system: System | str) -> System:
    """``system`` itself, or the system a registry name (or ``path/to/file.py[:factory]``)
    names, built once per process."""
    if isinstance(system, System):
        return system
    from optimal_control.registry import get_system

    return get_system(system)


def _rl_task(system: System) -> RLTask:
    """The system's RL task; a system without one gets 0.1 weights and no named regions."""
    if system.rl_task is not None:
        return system.rl_task
    return RLTask((0.1,) * system.nx, (0.1,) * system.nu,
                  env_id=default_env_id(system.name))


def default_env_id(name: str) -> str:
    """The gymnasium id of a system's env unless its RL task names another."""
    return f"trajmoe/{name.capitalize()}-v0"


def region_names(system: System | str) -> list[str]:
    return [*_rl_task(as_system(system)).regions, "full"]


def region_bounds(system: System | str, region: str = "full") -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of a named region of initial states."""
    from optimal_control.errors import TrajmoeError

    s = as_system(system)
    if region == "full":
        return np.asarray(s.sampling.lower, float), np.asarray(s.sampling.upper, float)
    known = _rl_task(s).regions
    if region not in known:
        raise TrajmoeError(
            f"unknown region {region!r} for system {s.name!r} (known: "
            f"{', '.join(region_names(s))})"
        )
    lo, hi = known[region]
    return np.asarray(lo, float), np.asarray(hi, float)


def region_states(system: System | str, region: str, n: int, seed: int = 0) -> np.ndarray:
    """The seeded evaluation states of a region: for "full" the System's validation states
    (``system.parameters("validation", n, seed)``, the MoE's), else n seeded uniform states."""
    s = as_system(system)
    if region == "full":
        return s.parameters("validation", n, seed=seed)
    lo, hi = region_bounds(s, region)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED, 1]))
    return lo + rng.random((n, s.nx)) * (hi - lo)


@dataclass(frozen=True)
class TaskSpec:
    """What the environment computes from a System (shared by the env and batched evaluation)."""

    system: System
    goal: np.ndarray           # (nx,) target state (free entries 0, weight 0)
    mask: np.ndarray           # (nx,) 1 where the goal constrains the state
    Q: np.ndarray
    R: np.ndarray
    control_dt: float
    n_sub: int
    max_steps: int
    goal_radius: float
    shaping_radius: float

    @classmethod
    def make(cls, system: System, *, control_dt: float | None = None,
             max_steps: int | None = None, Q=None, R=None, goal_radius: float | None = None,
             shaping_radius: float = 1.0, timestep: float | None = None) -> TaskSpec:
        """Arguments left None come from the system's ``rl_task``."""
        rl = _rl_task(system)
        control_dt = rl.control_dt if control_dt is None else control_dt
        max_steps = rl.max_steps if max_steps is None else max_steps
        goal_radius = rl.goal_radius if goal_radius is None else goal_radius
        Q = np.asarray(rl.state_weights if Q is None else Q, float)
        R = np.asarray(rl.control_weights if R is None else R, float)
        if Q.shape != (system.nx,) or R.shape != (system.nu,):
            raise ValueError(f"Q needs {system.nx} entries and R {system.nu}")
        target = system.ocp.goals[0].target
        mask = np.array([t is not None for t in target], float)
        goal = np.array([0.0 if t is None else t for t in target], float)
        ts = timestep if timestep is not None else system.model().opt.timestep
        n_sub = int(round(control_dt / ts))
        if n_sub < 1 or abs(n_sub * ts - control_dt) > 1e-9:
            raise ValueError(f"control_dt {control_dt} is not a whole number of physics steps {ts}")
        return cls(system, goal, mask, Q * mask, R, float(control_dt), n_sub, int(max_steps),
                   float(goal_radius), float(shaping_radius))

    # -- batched maps (leading dimensions broadcast) -------------------------------------------
    def error(self, x: np.ndarray) -> np.ndarray:
        """s = x − goal with angles wrapped, free entries zeroed."""
        e = np.asarray(x, float) - self.goal
        for i in self.system.angle_states:
            e[..., i] = wrap_angle(e[..., i])
        return e * self.mask

    def observe(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float)
        cols = []
        for i in range(self.system.nx):
            if i in self.system.angle_states:
                cols += [np.sin(x[..., i]), np.cos(x[..., i])]
            else:
                cols.append(x[..., i])
        return np.stack(cols, axis=-1).astype(np.float32)

    @property
    def obs_dim(self) -> int:
        return self.system.nx + len(self.system.angle_states)

    def reward(self, x_next: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(reward, reached) for the state after a step and the applied control."""
        s = self.error(x_next)
        d = np.linalg.norm(s, axis=-1)
        cost = -(np.sum(self.Q * s**2, axis=-1) + np.sum(self.R * np.square(u), axis=-1)
                 + 1.0) * self.control_dt
        reached = d < self.goal_radius
        r = np.where(reached, 1.0, np.where(d < self.shaping_radius, 1.0 - d, cost))
        return r, reached

    @property
    def failure_reward(self) -> float:
        """The reward of a step that ends in a collision or a non-finite state."""
        return -1e3 * self.control_dt

    def clip(self, u: np.ndarray) -> np.ndarray:
        o = self.system.ocp
        return np.clip(np.asarray(u, float), o.u_lower, o.u_upper)


class SystemEnv(gym.Env):
    """A System on its MuJoCo model as a gymnasium Env (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, system: System | str, region: str = "full", *,
                 low=None, high=None, control_dt: float | None = None,
                 max_steps: int | None = None, Q=None, R=None, goal_radius: float | None = None,
                 shaping_radius: float = 1.0):
        self.system = as_system(system)
        self.task = TaskSpec.make(self.system, control_dt=control_dt, max_steps=max_steps, Q=Q,
                                  R=R, goal_radius=goal_radius, shaping_radius=shaping_radius)
        lo, hi = region_bounds(self.system, region) if low is None else (None, None)
        self.region = region if low is None else "custom"
        self.low = np.asarray(lo if low is None else low, float)
        self.high = np.asarray(hi if high is None else high, float)
        if self.low.shape != (self.system.nx,) or self.high.shape != (self.system.nx,):
            raise ValueError(f"region bounds need {self.system.nx} entries")
        o = self.system.ocp
        self.action_space = gym.spaces.Box(np.asarray(o.u_lower, np.float32),
                                           np.asarray(o.u_upper, np.float32), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.task.obs_dim,), np.float32)
        self.model = self.system.model()
        self.data = mujoco.MjData(self.model)
        self._t = 0
        self._x = np.zeros(self.system.nx)

    # -- state ---------------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """The OCP state of the current MuJoCo state."""
        return np.asarray(self.system.mujoco.from_mujoco(self.data.qpos.copy(),
                                                         self.data.qvel.copy()), float)

    def set_state(self, x) -> None:
        qpos, qvel = self.system.mujoco.to_mujoco(np.asarray(x, float), np.zeros(self.system.nu))
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        mujoco.mj_forward(self.model, self.data)

    def sample_initial_state(self) -> np.ndarray:
        return self.low + self.np_random.random(self.system.nx) * (self.high - self.low)

    # -- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``options={"state": x0}`` starts from a given OCP state instead of a sampled one."""
        super().reset(seed=seed)
        x0 = None if options is None else options.get("state")
        x0 = self.sample_initial_state() if x0 is None else np.asarray(x0, float)
        self.set_state(x0)
        self._t = 0
        self._x = self.state
        d = float(np.linalg.norm(self.task.error(self._x)))
        return self.task.observe(self._x), {"state": self._x.copy(), "distance": d}

    def step(self, action):
        u = self.task.clip(action)
        self.data.ctrl[:] = self.system.mujoco.ctrl(self._x, u)
        collided = False
        if self.system.obstacle_geoms:  # contacts are checked at every physics step
            for _ in range(self.task.n_sub):
                mujoco.mj_step(self.model, self.data)
                if self.data.ncon > 0:
                    collided = True
                    break
        else:
            mujoco.mj_step(self.model, self.data, nstep=self.task.n_sub)
        x = self.state
        self._t += 1
        finite = bool(np.isfinite(x).all())
        if finite and not collided:
            r, reached = self.task.reward(x, u)
            reward, terminated = float(r), bool(reached)
        else:  # a collision (or a non-finite state): the episode ends with the worst step cost
            x = np.nan_to_num(x, nan=0.0, posinf=1e6, neginf=-1e6)
            reward, terminated = self.task.failure_reward, True
        truncated = not terminated and self._t >= self.task.max_steps
        self._x = x
        d = float(np.linalg.norm(self.task.error(x)))
        info = {"state": x.copy(), "distance": d, "collision": collided}
        if terminated or truncated:
            info["is_success"] = bool(finite and not collided
                                      and self.system.succeeded(x[None])[1][0])
        return self.task.observe(x), reward, terminated, truncated, info


def register_envs(*, build: bool = False) -> None:
    """Register ``default_env_id(name)`` (e.g. ``trajmoe/Vehicle-v0``) of every installed system
    with gymnasium, without building any (each is built when its env is made); idempotent.
    ``build``: also build every system and register the ``rl_task.env_id`` of those whose RL
    task names another id.

    The function the ``gymnasium.envs`` entry point names (loaded by gymnasium < 1.0 on import);
    importing this module also calls it, so ``gym.make("tracking.gym_env:trajmoe/Vehicle-v0")``
    works with any gymnasium.
    """
    from gymnasium.envs.registration import registry

    from optimal_control.registry import default_registry

    installed = default_registry()
    ids = [(default_env_id(name), name) for name in installed.names()]
    if build:
        ids += [(entry.system.rl_task.env_id, entry.name) for entry in installed.entries()
                if entry.healthy and entry.system.rl_task is not None]
    for env_id, name in ids:
        if env_id not in registry:
            # entry point as a string so the registry stays picklable for SubprocVecEnv
            gym.register(id=env_id, entry_point="tracking.gym_env:SystemEnv",
                         kwargs={"system": name})


register_envs()
