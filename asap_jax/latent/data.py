"""Trajectory datasets of the latent-skill baselines: T-step ego-frame windows and start speeds.

Every trajectory is the T states *after* its start state, in the ego frame of that start state
(the start state itself is the origin, heading 0, at ``start_speed``), the convention of
``asap_jax.skills.segment_demonstration`` and of the positions ``SkillEnv`` follows:

    traj[k] = [x (m), y (m), heading (rad), speed (m/s)] after k + 1 simulation steps.

Two sources:

- **TaEc-RL** (Zhou et al. 2022), task-agnostic and ego-centric: random controls through the
  ego's kinematic bicycle (``envs.ego.bicycle_step``) from a random start speed in
  [0, v_max], so the data spans the vehicle's kinematic range with no task or road in it.
  ``sample_trajectory`` makes one; ``sample_task_agnostic`` vmaps it and is jitted.
- **SPiRL** (Pertsch et al. 2020), demonstration windows: ``demo_windows`` cuts expert
  episodes (``asap_jax.demos.Demonstrations``) into T-step windows starting at skill boundaries
  and returns, per window, where its scene is stored, so a skill prior p(z|s) can be fit on the
  observation rendered from that scene.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap_jax.skills import to_ego
from envs import validation
from envs.ego import bicycle_step
from envs.highway.state import Ego

STATE_COLUMNS = ("x", "y", "heading", "speed")  # ego frame: m, m, rad, m/s


class TrajectoryData(NamedTuple):
    """A batch of ego-frame trajectories.

    Attributes:
        traj: (N, T, 4) [x (m), y (m), heading (rad), speed (m/s)] after steps 1..T, in the ego
            frame of the start state.
        start_speed: (N,) speed of the start state in m/s.
    """

    traj: jax.Array
    start_speed: jax.Array


class DemoWindows(NamedTuple):
    """Demonstration windows and where each one's start scene is stored.

    Attributes:
        data: the windows (``TrajectoryData``, host arrays).
        episode: (M,) int32 episode of each window.
        index: (M,) int32 scene index of each window: it starts at simulation step
            ``index * demos.horizon`` and its start scene is ``demos.scenes[episode, index]``.
    """

    data: TrajectoryData
    episode: np.ndarray
    index: np.ndarray


@dataclasses.dataclass(frozen=True)
class TaskAgnosticConfig:
    """Settings of TaEc-RL's task-agnostic trajectory sampler.

    Attributes:
        num_trajectories: N, trajectories per call.
        horizon: T, simulation steps per trajectory.
        control_hold_steps: a random ``[steer, accel]`` control is held for this many steps
            (piecewise-constant controls; ``horizon`` gives one constant control).
    """

    num_trajectories: int = 8192
    horizon: int = 10
    control_hold_steps: int = 5

    def __post_init__(self):
        owner = "TaskAgnosticConfig"
        validation.check_int(owner, "num_trajectories", self.num_trajectories, lo=1)
        validation.check_int(owner, "horizon", self.horizon, lo=1, what="a number of steps")
        validation.check_int(
            owner,
            "control_hold_steps",
            self.control_hold_steps,
            lo=1,
            hi=self.horizon,
            what="a number of steps, at most horizon",
        )


def sample_trajectory(
    key: jax.Array, vehicle: Any, horizon: int, control_hold_steps: int
) -> tuple[jax.Array, jax.Array]:
    """One task-agnostic trajectory: random controls through the kinematic bicycle.

    The start speed is drawn from U[0, v_max]; the controls from U[-1, 1]^2, one per block of
    ``control_hold_steps`` steps. The ego starts at the origin with heading 0, so the states are
    already in its ego frame.

    Args:
        key: PRNG key.
        vehicle: the kinematic limits (``envs.highway.config.HighwayConfig`` or any object with
            its ``dt``, ``wheelbase_m``, ``max_steer_rad``, ``steer_gain_rad``, ``accel_gain``
            and ``ego_max_speed``), static.
        horizon: T, static.
        control_hold_steps: steps per constant control, static.

    Returns:
        ``(traj, start_speed)``: (T, 4) ego-frame states after steps 1..T and () m/s.
    """
    speed_key, control_key = jax.random.split(key)
    start_speed = jax.random.uniform(speed_key, (), jnp.float32, 0.0, vehicle.ego_max_speed)
    num_pieces = -(-horizon // control_hold_steps)
    pieces = jax.random.uniform(control_key, (num_pieces, 2), jnp.float32, -1.0, 1.0)
    controls = jnp.repeat(pieces, control_hold_steps, axis=0)[:horizon]  # (T, 2)
    zero = jnp.zeros((), jnp.float32)
    start = Ego(x=zero, y=zero, heading=zero, speed=start_speed, accel=zero, steer=zero)

    def step(ego, control):
        ego = bicycle_step(vehicle, ego, control)
        return ego, jnp.stack([ego.x, ego.y, ego.heading, ego.speed])

    _, traj = jax.lax.scan(step, start, controls)
    return traj, start_speed


@functools.partial(jax.jit, static_argnums=(1, 2))
def sample_task_agnostic(
    key: jax.Array, vehicle: Any, config: TaskAgnosticConfig
) -> TrajectoryData:
    """N task-agnostic trajectories (``sample_trajectory`` vmapped over N keys); jitted.

    The same key gives the same data.

    Args:
        key: PRNG key.
        vehicle: the kinematic limits (e.g. ``env.config``), static and hashable.
        config: sampler settings, static.

    Returns:
        ``TrajectoryData`` with traj (N, T, 4) and start_speed (N,).
    """
    keys = jax.random.split(key, config.num_trajectories)
    traj, start_speed = jax.vmap(
        lambda k: sample_trajectory(k, vehicle, config.horizon, config.control_hold_steps)
    )(keys)
    return TrajectoryData(traj=traj, start_speed=start_speed)


def demo_windows(demos: Any, horizon: int | None = None) -> DemoWindows:
    """Cut demonstrations into T-step ego-frame windows starting at skill boundaries.

    A window starts at every stored scene (steps 0, h, 2h, ... with h = ``demos.horizon``)
    whose next T states lie inside the episode (``demos.lengths``); windows therefore overlap
    when T > h and leave gaps when T < h. With T = h these are ``asap_jax.demos.segments``.

    Args:
        demos: ``asap_jax.demos.Demonstrations`` (``states`` (E, S, 5) world
            [x, y, heading, speed, accel], ``lengths`` (E,), ``horizon``).
        horizon: T, steps per window; ``demos.horizon`` if None.

    Returns:
        ``DemoWindows``: (M, T, 4) ego-frame windows, their (M,) start speeds, episodes and
        scene indices.

    Raises:
        ValueError: a horizon below 1, or no episode long enough for one window.
    """
    step = int(demos.horizon)
    horizon = step if horizon is None else horizon
    validation.check_int("demo_windows", "horizon", horizon, lo=1, what="a number of steps")
    episode, index = [], []
    for ep, length in enumerate(np.asarray(demos.lengths)):
        last_start = int(length) - 1 - horizon  # the window's last state is step start + T
        if last_start >= 0:
            n = last_start // step + 1
            episode.extend([ep] * n)
            index.extend(range(n))
    if not episode:
        raise ValueError(
            f"demo_windows: no episode has the {horizon + 1} states one {horizon}-step window "
            f"needs (longest: {int(np.max(demos.lengths))}); collect longer episodes."
        )
    episode = np.asarray(episode, np.int32)
    index = np.asarray(index, np.int32)
    steps = index[:, None] * step + np.arange(horizon + 1)[None, :]
    world = np.asarray(demos.states, np.float32)[episode[:, None], steps]  # (M, T + 1, 5)
    local = jax.vmap(to_ego)(world[:, 1:, :4], world[:, 0, :2], world[:, 0, 2])
    data = TrajectoryData(traj=np.asarray(local), start_speed=world[:, 0, 3].copy())
    return DemoWindows(data=data, episode=episode, index=index)


def take(data: TrajectoryData, idx: Any) -> TrajectoryData:
    """The trajectories at ``idx`` (an index array or a boolean mask over N)."""
    return TrajectoryData(traj=data.traj[idx], start_speed=data.start_speed[idx])
