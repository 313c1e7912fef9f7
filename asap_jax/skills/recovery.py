"""Paper-semantics skill recovery: θ = argmin ‖X_d − f_s(θ)‖ per demonstration segment (§IV-B).

The inverse of :func:`asap_jax.skills.paper.generate`, solved for a whole batch of segments in one
jitted program by :mod:`asap_jax.skills.solver`. The paper-specific parts are:

* the **closed-form start**: given (v0, a0) the speed cubic is linear in its two free
  coefficients, fitted to the segment's speeds (or, for positions-only segments, to the chord
  distance); with ξ = x/x_e the path cubic is linear in (y_e, x_e·tan φ_e) at the demo's x
  coordinates;
* the **residual**: per-step position errors, plus weighted heading and speed errors when the
  segment has those columns, divided by sqrt(T) so the loss is a per-step mean;
* :func:`segment_demonstration`, which cuts a demonstration into the ego-frame segments that
  :func:`recover` takes.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from asap_jax.skills import numerics, paper, solver
from asap_jax.skills.solver import RecoveryConfig

__all__ = [
    "RecoveryResult",
    "make_recovery",
    "recover",
    "recover_one",
    "segment_demonstration",
]


class RecoveryResult(NamedTuple):
    """Recovered skills for a batch of segments (leading dims as the input's).

    Attributes:
        theta: (..., 4) physical parameters (y_e [m], φ_e [rad], v_e [m/s], a_e [m/s²]).
        action: (..., 4) the same in the unit box [-1, 1]^4.
        error: (...,) mean position error over the T states, in m.
        loss: (...,) final value of the least-squares loss (see :func:`recover_one`).
        trajectory: (..., T, 5) the regenerated skill.
    """

    theta: jax.Array
    action: jax.Array
    error: jax.Array
    loss: jax.Array
    trajectory: jax.Array


def _analytic_start(
    space: paper.SkillSpace, segment: jax.Array, v0: jax.Array, a0: jax.Array
) -> jax.Array:
    """Closed-form (4,) unit start from the least-squares fits of both cubics."""
    dtype = segment.dtype
    duration = space.duration_s
    t = jnp.arange(1, space.horizon + 1, dtype=dtype) * space.dt
    v0c = jnp.clip(v0, 0.0, space.max_speed_mps)
    # v(t) − v0 − a0 t = b2 t² + b3 t³ (speed column) or its integral (distance from positions).
    if segment.shape[-1] >= 4:
        basis = jnp.stack([t**2, t**3], axis=-1)
        target = segment[:, 3] - v0c - a0 * t
    else:
        basis = jnp.stack([t**3 / 3.0, t**4 / 4.0], axis=-1)
        target = numerics.chord_distance(segment[:, :2]) - v0c * t - 0.5 * a0 * t**2
    b2, b3 = solver.lstsq2(basis, target, 1e-9)
    v_e = v0c + a0 * duration + b2 * duration**2 + b3 * duration**3
    a_e = a0 + 2.0 * b2 * duration + 3.0 * b3 * duration**2

    # With ξ = x/x_e the path is y = y_e·(3ξ² − 2ξ³) + x_e·tan φ_e·(ξ³ − ξ²): linear in
    # (y_e, x_e·tan φ_e) at the demo's x coordinates, the endpoint at the travelled distance.
    x_e = jnp.maximum(numerics.chord_distance(segment[:, :2])[-1], space.min_path_length_m)
    xi = segment[:, 0] / x_e
    basis = jnp.stack([3.0 * xi**2 - 2.0 * xi**3, xi**3 - xi**2], axis=-1)
    y_e, slope_x_e = solver.lstsq2(basis, segment[:, 1], 1e-6)
    phi_e = jnp.arctan(slope_x_e / x_e)
    theta = jnp.stack([y_e, phi_e, v_e, a_e])
    theta = jnp.where(jnp.isfinite(theta), theta, 0.0)
    return paper.to_unit(space, theta)


def _residual_fn(
    space: paper.SkillSpace,
    config: RecoveryConfig,
    segment: jax.Array,
    v0: jax.Array,
    a0: jax.Array,
) -> Callable[[jax.Array], jax.Array]:
    low = jnp.asarray(space.low, segment.dtype)
    high = jnp.asarray(space.high, segment.dtype)
    num_cols = segment.shape[-1]

    def residual(u: jax.Array) -> jax.Array:
        theta = low + 0.5 * (u + 1.0) * (high - low)
        traj = paper.generate(space, theta, v0, a0)
        parts = [traj[:, :2] - segment[:, :2]]
        if num_cols >= 3 and config.heading_weight_m_per_rad > 0:
            dh = traj[:, 2] - segment[:, 2]
            dh = jnp.arctan2(jnp.sin(dh), jnp.cos(dh))
            parts.append(config.heading_weight_m_per_rad * dh[:, None])
        if num_cols >= 4 and config.speed_weight_s > 0:
            parts.append(config.speed_weight_s * (traj[:, 3] - segment[:, 3])[:, None])
        # Dividing by sqrt(T) makes the loss a per-step mean, comparable across horizons.
        return jnp.concatenate(parts, axis=-1).reshape(-1) / math.sqrt(space.horizon)

    return residual


def recover_one(
    space: paper.SkillSpace,
    config: RecoveryConfig,
    segment: jax.Array,
    v0: jax.Array,
    a0: jax.Array,
    key: jax.Array,
) -> RecoveryResult:
    """Recovers the skill of ONE segment (paper semantics); vmap for batches.

    The loss is the per-step mean of the squared position error (m²) plus, when the segment
    has those columns, (w_h·Δheading)² with w_h = ``heading_weight_m_per_rad`` (Δheading
    wrapped to (-π, π]) and (w_v·Δspeed)² with w_v = ``speed_weight_s``.

    Args:
        space: the skill space (static).
        config: recovery settings (static).
        segment: (T, C) ego-frame states after the start, C ≥ 2: [x, y(, heading, speed, ...)].
        v0: () start speed in m/s.
        a0: () start acceleration in m/s².
        key: PRNG key for the random starts.

    Returns:
        A :class:`RecoveryResult` with unbatched fields.
    """
    segment = jnp.asarray(segment)
    if segment.ndim != 2 or segment.shape[0] != space.horizon or segment.shape[1] < 2:
        raise ValueError(
            f"segment must have shape (horizon={space.horizon}, C>=2), got {segment.shape}."
        )
    dtype = jnp.result_type(segment, float)
    segment = segment.astype(dtype)
    v0 = jnp.asarray(v0, dtype)
    a0 = jnp.asarray(a0, dtype)
    chex.assert_rank(
        [v0, a0], 0, custom_message="recover_one takes one segment's () v0 and a0; vmap batches"
    )
    starts = solver.grid_and_random(key, config, 4).astype(dtype)
    if config.analytic_start:
        starts = jnp.concatenate([_analytic_start(space, segment, v0, a0)[None], starts])
    residual_fn = _residual_fn(space, config, segment, v0, a0)
    objective = solver.Objective(residual=residual_fn, weights=None, loss=lambda e: jnp.sum(e**2))
    u, loss = solver.multistart_minimise(objective, starts, config)
    theta = paper.to_physical(space, u)
    traj = paper.generate(space, theta, v0, a0)
    error = jnp.mean(jnp.linalg.norm(traj[:, :2] - segment[:, :2], axis=-1))
    return RecoveryResult(theta=theta, action=u, error=error, loss=loss, trajectory=traj)


@functools.lru_cache(maxsize=32)
def make_recovery(
    space: paper.SkillSpace, config: RecoveryConfig = RecoveryConfig()
) -> Callable[[ArrayLike, ArrayLike, ArrayLike, jax.Array], RecoveryResult]:
    """Returns ``recover_batch(segments, v0, a0, key) -> RecoveryResult``, jitted once.

    ``segments`` is (B, T, C), ``v0`` and ``a0`` are (B,); one key is split over the batch.
    Calls with the same shapes and dtypes reuse the compiled program, and the factory is
    memoised per (space, config), so every caller shares one compiled program.
    """

    def recover_batch(segments, v0, a0, key):
        segments = jnp.asarray(segments)
        chex.assert_rank(segments, 3, custom_message="segments must be (B, T, C)")
        chex.assert_shape(
            [v0, a0], (segments.shape[0],), custom_message="v0 and a0 must be (B,) like segments"
        )
        keys = jax.random.split(key, segments.shape[0])
        return jax.vmap(functools.partial(recover_one, space, config))(segments, v0, a0, keys)

    return jax.jit(recover_batch)


def recover(
    space: paper.SkillSpace,
    segments: ArrayLike,
    v0: ArrayLike,
    a0: ArrayLike,
    *,
    key: jax.Array,
    config: RecoveryConfig = RecoveryConfig(),
) -> RecoveryResult:
    """Recovers paper-semantics skills for a batch of segments (one jitted XLA program).

    Args:
        space: the skill space.
        segments: (B, T, C) ego-frame states, C ≥ 2 ([x, y(, heading, speed)]).
        v0: (B,) start speeds in m/s, or () for one shared by the batch.
        a0: (B,) start accelerations in m/s², or () for one shared by the batch.
        key: PRNG key for the random starts.
        config: recovery settings.

    Returns:
        :class:`RecoveryResult` with theta (B, 4), action (B, 4), error (B,) in m, loss (B,),
        trajectory (B, T, 5).
    """
    segments = jnp.asarray(segments)
    if segments.ndim != 3:
        raise ValueError(f"segments must have shape (B, T, C), got {segments.shape}.")
    batch = segments.shape[0]
    v0 = jnp.asarray(v0, segments.dtype)
    a0 = jnp.asarray(a0, segments.dtype)
    chex.assert_rank(
        [v0, a0], {0, 1}, custom_message="v0 and a0 must be (B,) or () (shared by the batch)"
    )
    v0 = jnp.broadcast_to(v0, (batch,))
    a0 = jnp.broadcast_to(a0, (batch,))
    return make_recovery(space, config)(segments, v0, a0, key)


def segment_demonstration(
    world_states: ArrayLike, horizon: int, dt: float = 0.1
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Cuts a demonstration into consecutive non-overlapping T-step segments.

    State i is the start of window j = i // T only for i = j·T; the window holds the next T
    states, expressed in the ego frame of that start state (paper: "sequentially splitting the
    demonstration trajectory into segments, each with a length of T").

    Args:
        world_states: (N, C ≥ 4) states at 0.1-s spacing, columns [x, y, heading, speed].
        horizon: T, steps per segment (static).
        dt: state spacing in s (for the start acceleration).

    Returns:
        segments (M, T, 4) ego-frame [x, y, heading, speed] with M = (N − 1) // T;
        v0 (M,) start speeds in m/s; a0 (M,) start accelerations in m/s² (backward difference
        of the speed, 0 for the first state); origins (M, 3) world [x, y, heading] of each start.
    """
    world_states = jnp.asarray(world_states)
    if world_states.ndim != 2 or world_states.shape[1] < 4:
        raise ValueError(f"world_states must have shape (N, C>=4), got {world_states.shape}.")
    chex.assert_type(world_states, float, custom_message="world_states must be floating point")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1 step, got {horizon}.")
    num = (world_states.shape[0] - 1) // horizon
    if num < 1:
        raise ValueError(
            f"need at least horizon + 1 = {horizon + 1} states for one segment, "
            f"got {world_states.shape[0]}."
        )
    return _segment(world_states[:, :4], horizon, num, dt)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _segment(states: jax.Array, horizon: int, num: int, dt: float):
    starts = jnp.arange(num) * horizon
    windows = states[starts[:, None] + 1 + jnp.arange(horizon)[None, :]]  # (M, T, 4)
    origins = states[starts][:, :3]
    segments = jax.vmap(paper.to_ego)(windows, origins[:, :2], origins[:, 2])
    v0 = states[starts, 3]
    prev = jnp.maximum(starts - 1, 0)
    a0 = jnp.where(starts > 0, (states[starts, 3] - states[prev, 3]) / dt, 0.0)
    return segments, v0, a0, origins
