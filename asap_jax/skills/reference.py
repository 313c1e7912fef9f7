"""The released ASAP-RL code's motion skill, reproduced exactly (``planning_model.py``).

Reference semantics (see ``reference/asaprl-original.md`` §2): three learned parameters
(lat1 [m], yaw1 [deg], v1 [m/s]), a fixed 30-m path sampled every 0.1 m, a 3-s speed cubic of
which only ``horizon``·0.1 s is executed, distance increments clipped to [0, 1 m] per step, and
the ``dynamic_constraint`` clip of v1 to v0 ± 2·horizon (the original passes the horizon in steps
where seconds were meant). Output: ``(horizon + 1, 4)`` points, columns [x, y, speed, yaw_deg],
the first point being the start at the origin.

Recovery for this format (the original's SLSQP problem, solved batched) is
:func:`asap_jax.skills.reference.recover`, defined in :mod:`asap_jax.skills.recovery`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

__all__ = [
    "LAT_RANGE_M",
    "MAX_STEP_DISTANCE_M",
    "PATH_LENGTH_M",
    "PATH_STEP_M",
    "SPEED_HORIZON_S",
    "STEP_S",
    "YAW_RANGE_DEG",
    "action_to_params",
    "generate",
    "params_to_action",
    "recover",
]

PATH_LENGTH_M = 30.0  # lon1, the fixed longitudinal end of the path
PATH_STEP_M = 0.1  # path sampling interval
SPEED_HORIZON_S = 3.0  # duration of the speed cubic (SpeedParam default T=3)
STEP_S = 0.1  # simulation step
MAX_STEP_DISTANCE_M = 1.0  # per-step distance clip (10 m/s)
LAT_RANGE_M = 5.0  # --lat_range 5
YAW_RANGE_DEG = 30.0
SPEED_RANGE_MPS = (0.0, 10.0)
MAX_ACCEL_MPS2 = 2.0  # dynamic_constraint max_acc, multiplied by the horizon in steps


def _num_path_points(horizon: int) -> int:
    # The executed distance is at most horizon·1 m and the arc length L[i] ≥ x_i = 0.1·i, so the
    # first 10·horizon + 2 samples bracket every query: np.interp over them equals np.interp over
    # all 300, at a third of the cost for horizon 10.
    full = round(PATH_LENGTH_M / PATH_STEP_M)
    return min(full, round(horizon * MAX_STEP_DISTANCE_M / PATH_STEP_M) + 3)


def _interp(x: jax.Array, xp: jax.Array, fp: jax.Array) -> jax.Array:
    """np.interp(x, xp, fp) for increasing xp, by comparing against every knot.

    Equal to np.interp inside [xp[0], xp[-1]] (including x == xp[j]) and clamped outside. The
    all-pairs comparison avoids the while-loop of a binary search, which is slow to compile and
    to run under vmap; the bracketing values are then plain gathers.
    """
    n = xp.shape[0]
    j = jnp.clip(jnp.sum(xp[None, :] <= x[:, None], axis=1) - 1, 0, n - 2)
    x_lo, x_hi, f_lo, f_hi = xp[j], xp[j + 1], fp[j], fp[j + 1]
    w = jnp.clip((x - x_lo) / (x_hi - x_lo), 0.0, 1.0)
    return f_lo + w * (f_hi - f_lo)


def _cumsum(values: jax.Array) -> jax.Array:
    # A constant triangular product: cheaper than a scan for these short vectors.
    n = values.shape[-1]
    return jnp.sum(values[:, None] * jnp.asarray(np.triu(np.ones((n, n))), values.dtype), axis=0)


def generate(
    lat_m: ArrayLike, yaw_deg: ArrayLike, v0: ArrayLike, v1: ArrayLike, horizon: int = 10
) -> jax.Array:
    """The original ``motion_skill_model`` for one skill (the eight steps of §2.5).

    Args:
        lat_m: () lateral end offset lat1 of the 30-m path in m.
        yaw_deg: () end heading yaw1 of the path in degrees.
        v0: () current speed in m/s.
        v1: () target speed at the end of the 3-s speed cubic in m/s.
        horizon: number of 0.1-s steps executed (static).

    Returns:
        (horizon + 1, 4) points at t = 0, 0.1, …, 0.1·horizon s with columns
        [x (m), y (m), speed (m/s), yaw_deg (deg)].
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1 step, got {horizon}.")
    dtype = jnp.result_type(lat_m, yaw_deg, v0, v1, float)
    lat_m, yaw_deg, v0, v1 = (jnp.asarray(a, dtype) for a in (lat_m, yaw_deg, v0, v1))

    # 1. dynamic_constraint, with the horizon in steps standing for seconds.
    bound = MAX_ACCEL_MPS2 * horizon
    v1 = jnp.clip(v1, v0 - bound, v0 + bound)

    # 2. path cubic on H = 30 m with y(0) = y'(0) = 0, y(H) = lat1, y'(H) = tan(yaw1).
    H = PATH_LENGTH_M
    s1 = jnp.tan(jnp.deg2rad(yaw_deg))
    c3 = (s1 * H - 2.0 * lat_m) / H**3
    c2 = (s1 - 3.0 * c3 * H**2) / (2.0 * H)

    # 3. samples every 0.1 m; yaw from the forward difference, last value repeated.
    n = _num_path_points(horizon)
    x = jnp.arange(n, dtype=dtype) * PATH_STEP_M
    y = x**2 * (c2 + c3 * x)
    dx, dy = jnp.diff(x), jnp.diff(y)
    yaw = jnp.rad2deg(jnp.arctan(dy / dx))
    yaw = jnp.concatenate([yaw, yaw[-1:]])

    # 4. cumulative polyline arc length.
    arc = jnp.concatenate([jnp.zeros((1,), dtype), _cumsum(jnp.hypot(dx, dy))])

    # 5. speed cubic over 3 s with zero end accelerations, distance at the executed steps.
    T = SPEED_HORIZON_S
    b3 = 2.0 * (v0 - v1) / T**3
    b2 = -1.5 * b3 * T
    t = jnp.arange(horizon + 1, dtype=dtype) * STEP_S
    dist = v0 * t + b2 * t**3 / 3.0 + b3 * t**4 / 4.0

    # 6. per-step increments clipped to [0, 1 m], re-accumulated from 0.
    inc = jnp.clip(jnp.diff(dist), 0.0, MAX_STEP_DISTANCE_M)
    s = jnp.concatenate([jnp.zeros((1,), dtype), _cumsum(inc)])

    # 7. linear interpolation in arc length (np.interp semantics).
    px = _interp(s, arc, x)
    py = _interp(s, arc, y)
    pyaw = _interp(s, arc, yaw)

    # 8. speed = forward-difference displacement / 0.1 s, last value repeated.
    ddx, ddy = jnp.diff(px), jnp.diff(py)
    sq = ddx**2 + ddy**2
    # Double-where keeps the gradient finite when the vehicle stands still (‖Δp‖ = 0).
    safe = jnp.where(sq > 0.0, sq, 1.0)
    step_len = jnp.where(sq > 0.0, jnp.sqrt(safe), 0.0)
    speed = step_len / STEP_S
    speed = jnp.concatenate([speed, speed[-1:]])
    return jnp.stack([px, py, speed, pyaw], axis=-1)


def action_to_params(action: ArrayLike) -> jax.Array:
    """``transform_latentvar_to_planning_para`` with ``lat_range=5``.

    Args:
        action: (3,) action in [-1, 1]^3.

    Returns:
        (3,) [lat_m = clip(5·a0, ±5), yaw_deg = clip(30·a1, ±30), v1 = clip(5·(a2 + 1), 0, 10)].
    """
    a = jnp.asarray(action)
    return jnp.stack(
        [
            jnp.clip(a[0] * LAT_RANGE_M, -LAT_RANGE_M, LAT_RANGE_M),
            jnp.clip(a[1] * YAW_RANGE_DEG, -YAW_RANGE_DEG, YAW_RANGE_DEG),
            jnp.clip((a[2] + 1.0) * 5.0, *SPEED_RANGE_MPS),
        ]
    )


def params_to_action(params: ArrayLike) -> jax.Array:
    """``transform_planning_param_to_latentvar``: (3,) [lat_m, yaw_deg, v1] to (3,) action."""
    p = jnp.asarray(params)
    return jnp.stack([p[0] / LAT_RANGE_M, p[1] / YAW_RANGE_DEG, p[2] / 5.0 - 1.0])


def recover(
    windows: ArrayLike,
    v0: ArrayLike | None = None,
    *,
    key: jax.Array | None = None,
    config=None,
) -> tuple[jax.Array, jax.Array]:
    """Batched, multi-start recovery of (lat_m, yaw_deg, v1) from reference windows.

    Minimises the original L1 cost Σ‖Δp‖₂ + Σ|Δv| + Σ|Δyaw_deg| over the ``horizon + 1``
    points within lat ∈ [−4.9, 4.9] m, yaw ∈ [−29.9, 29.9]°, v1 ∈ [0.1, 9.9] m/s. The solver
    lives in :func:`asap_jax.skills.recovery.recover_reference`, which this forwards to.

    Args:
        windows: (N, horizon + 1, 4) windows [x, y, speed, yaw_deg].
        v0: (N,) start speeds in m/s, or None to re-derive them as the original does,
            clip(sqrt(w[0, 2]² + w[0, 3]²), 0.1, 9.9).
        key: PRNG key for the random starts (default: key 0).
        config: a :class:`asap_jax.skills.recovery.RecoveryConfig` (None: the reference
            defaults, ``asap_jax.skills.recovery.REFERENCE_CONFIG``).

    Returns:
        params (N, 3) [lat_m, yaw_deg, v1 (m/s)]; cost (N,) the true L1 cost.
    """
    # Imported here because the recovery module builds on this one.
    from asap_jax.skills import recovery

    return recovery.recover_reference(windows, v0, key=key, config=config)
