"""Ego vehicle motion: a kinematic bicycle for control actions, and trajectory following."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.highway.config import HighwayConfig
from envs.highway.state import Ego


def sanitize_action(action: jax.Array) -> jax.Array:
    """Map any action to the valid box [-1, 1]^k.

    NaN becomes 0 (no steering, no acceleration), +inf becomes 1 and -inf becomes -1; everything
    is then clipped to [-1, 1]. A non-finite action therefore never reaches the state.
    """
    action = jnp.nan_to_num(jnp.asarray(action, jnp.float32), nan=0.0, posinf=1.0, neginf=-1.0)
    return jnp.clip(action, -1.0, 1.0)


def bicycle_step(config: HighwayConfig, ego: Ego, action: jax.Array) -> Ego:
    """One ``dt`` step of the kinematic bicycle driven by ``[steer, accel]`` in [-1, 1]^2.

    As the original's control baseline: steering angle δ = clip(g_δ·steer, ±δ_max), acceleration
    a = g_a·accel, v' = clip(v + a dt, 0, v_max), ψ' = ψ + v tan(δ) / L dt, then the position
    advances by v' dt along ψ'.

    Args:
        config: static config (gains, limits, wheelbase L, dt).
        ego: current ego state.
        action: (2,) [steer, accel]; sanitised with ``sanitize_action``.

    Returns:
        The next ego state.
    """
    action = sanitize_action(action)
    dt = config.dt
    steer = jnp.clip(config.steer_gain_rad * action[0], -config.max_steer_rad, config.max_steer_rad)
    accel = config.accel_gain * action[1]
    speed = jnp.clip(ego.speed + accel * dt, 0.0, config.ego_max_speed)
    heading = ego.heading + ego.speed * jnp.tan(steer) / config.wheelbase_m * dt
    heading = jnp.arctan2(jnp.sin(heading), jnp.cos(heading))
    return Ego(
        x=ego.x + speed * jnp.cos(heading) * dt,
        y=ego.y + speed * jnp.sin(heading) * dt,
        heading=heading,
        speed=speed,
        accel=(speed - ego.speed) / dt,
        steer=steer,
    )


# Largest per-axis displacement considered before the speed limit applies (m): keeps the squared
# norm far from float32 overflow while preserving the direction of any realistic target.
_MAX_TARGET_OFFSET_M = 1e4
_REACH_TOLERANCE = 1e-4


def sanitize_target(config: HighwayConfig, ego: Ego, position: jax.Array) -> jax.Array:
    """Map any target position to one the ego can reach in one ``dt``.

    As ``sanitize_action`` for actions: a NaN coordinate keeps the ego's current one, ±inf and
    far targets are clipped so that the displacement is at most ``ego_max_speed * dt`` (its
    direction kept). A non-finite or unreachable target therefore never reaches the state.

    Args:
        config: static config (dt, ego speed limit).
        ego: current ego state.
        position: (2,) world position in m.

    Returns:
        (2,) float32 finite world position within ``ego_max_speed * dt`` of the ego.
    """
    here = jnp.stack([ego.x, ego.y]).astype(jnp.float32)
    position = jnp.asarray(position, jnp.float32)
    delta = position - here
    big = _MAX_TARGET_OFFSET_M
    delta = jnp.clip(jnp.nan_to_num(delta, nan=0.0, posinf=big, neginf=-big), -big, big)
    dist = jnp.sqrt(jnp.sum(delta**2))
    reach = jnp.float32(config.ego_max_speed * config.dt)
    # Reachable targets pass unchanged (bit for bit); the tolerance absorbs float32 rounding of
    # a skill moving exactly at the speed limit.
    far = dist > reach * (1.0 + _REACH_TOLERANCE)
    clipped = here + delta * (reach / jnp.maximum(dist, 1e-30))
    kept = jnp.where(jnp.isnan(position), here, position)
    return jnp.where(far, clipped, kept)


def follow_pose(config: HighwayConfig, ego: Ego, position: jax.Array) -> Ego:
    """Move the ego to ``position`` in one step, as the original executes skills.

    The target is first sanitised (``sanitize_target``: NaN coordinates keep the ego's, the
    displacement is at most ``ego_max_speed * dt``). The heading is the direction of the
    displacement (kept when the displacement is below 1 mm), the speed is displacement / dt,
    within [0, ego_max_speed], and the acceleration the change of that speed over dt.

    Args:
        config: static config (dt, ego speed limit).
        ego: current ego state.
        position: (2,) world position in m.

    Returns:
        The next ego state.
    """
    position = sanitize_target(config, ego, position)
    here = jnp.stack([ego.x, ego.y])
    delta = position - here
    dist = jnp.sqrt(jnp.sum(delta**2) + 1e-12)
    moved = dist > 1e-3
    heading = jnp.where(moved, jnp.arctan2(delta[1], delta[0]), ego.heading)
    speed = jnp.clip(jnp.where(moved, dist, 0.0) / config.dt, 0.0, config.ego_max_speed)
    return Ego(
        x=position[0],
        y=position[1],
        heading=heading,
        speed=speed,
        accel=(speed - ego.speed) / config.dt,
        steer=jnp.zeros_like(ego.steer),
    )
