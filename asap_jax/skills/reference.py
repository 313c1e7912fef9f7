"""The released ASAP-RL code's motion skill, reproduced exactly (``planning_model.py``).

Reference semantics (see ``reference/asaprl-original.md`` §2): three learned parameters
(lat1 [m], yaw1 [deg], v1 [m/s]), a fixed 30-m path sampled every 0.1 m, a 3-s speed cubic of
which only ``horizon``·0.1 s is executed, distance increments clipped to [0, 1 m] per step, and
the ``dynamic_constraint`` clip of v1 to v0 ± 2·horizon (the original passes the horizon in steps
where seconds were meant). Output: ``(horizon + 1, 4)`` points, columns [x, y, speed, yaw_deg],
the first point being the start at the origin.

The inverse sits beside the generator: :func:`recover_reference` solves the original's SLSQP
problem, min Σ‖Δp‖₂ + Σ|Δv| + Σ|Δyaw_deg| over (lat1, yaw1, v1) within the original bounds, for a
batch of windows in one jitted program (:mod:`asap_jax.skills.solver`). Plain LM on the
Charbonnier-smoothed residuals stalls on this non-smooth cost (mean L1 cost 1.6 on exact round
trips); iteratively reweighted LM, with weights 1/sqrt(g² + ε²) per cost term g, converges
(mean L1 cost 0.002, median 3e-5). The true L1 cost is what is reported.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from asap_jax.skills import numerics, solver

__all__ = [
    "LAT_RANGE_M",
    "MAX_STEP_DISTANCE_M",
    "PATH_LENGTH_M",
    "PATH_STEP_M",
    "REFERENCE_CONFIG",
    "REFERENCE_HIGH",
    "REFERENCE_LOW",
    "SPEED_HORIZON_S",
    "STEP_S",
    "YAW_RANGE_DEG",
    "action_to_params",
    "generate",
    "make_reference_recovery",
    "params_to_action",
    "recover_reference",
    "reference_cost",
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

# Bounds of the original's SLSQP (shrunk by 0.1 so arctanh of the normalised action is finite).
REFERENCE_LOW = np.array([-4.9, -29.9, 0.1])  # lat_m, yaw_deg, v1 (m/s)
REFERENCE_HIGH = np.array([4.9, 29.9, 9.9])

# Defaults of the reference-semantics recovery: its lat/yaw are only weakly identifiable from
# the executed third of the 30-m path, so it gets a fresh Jacobian every LM iteration (two LM
# iterations per Jacobian raised the mean round-trip L1 cost from 0.002 to 0.006), a second
# grid level over v1 and two refined starts (one refined start of a 3 × 3 grid, even with 10
# iterations, raised the benchmark's mean L1 cost on round trips from 0.048 to 0.063).
REFERENCE_CONFIG = solver.RecoveryConfig(
    num_grid_speed=2, num_refine=2, lm_steps=8, lm_jacobian_every=1
)


def _num_path_points(horizon: int) -> int:
    # The executed distance is at most horizon·1 m and the arc length L[i] ≥ x_i = 0.1·i, so the
    # first 10·horizon + 2 samples bracket every query: np.interp over them equals np.interp over
    # all 300, at a third of the cost for horizon 10.
    full = round(PATH_LENGTH_M / PATH_STEP_M)
    return min(full, round(horizon * MAX_STEP_DISTANCE_M / PATH_STEP_M) + 3)


def _bracket(xp: jax.Array, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """np.interp's bracket of each query x in increasing knots xp: (index j, weight w).

    np.interp(x, xp, fp) = fp[j] + w·(fp[j + 1] − fp[j]) for any fp on the same knots, clamped
    outside [xp[0], xp[-1]]. The search is ``searchsorted``'s fixed-length bisection
    (⌈log2 n⌉ gathers); under vmap on the CPU it is several times faster than comparing every
    query with every knot, whose boolean-count reduction XLA vectorises poorly.
    """
    n = xp.shape[0]
    j = jnp.clip(jnp.searchsorted(xp, x, side="right", method="scan") - 1, 0, n - 2)
    x_lo, x_hi = xp[j], xp[j + 1]
    return j, jnp.clip((x - x_lo) / (x_hi - x_lo), 0.0, 1.0)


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
    chex.assert_rank(
        [lat_m, yaw_deg, v0, v1],
        0,
        custom_message="generate takes () lat_m, yaw_deg, v0 and v1 for one skill; vmap batches",
    )

    # 1. dynamic_constraint, with the horizon in steps standing for seconds.
    bound = MAX_ACCEL_MPS2 * horizon
    v1 = jnp.clip(v1, v0 - bound, v0 + bound)

    # 2. path cubic on H = 30 m with y(0) = y'(0) = 0, y(H) = lat1, y'(H) = tan(yaw1).
    H = PATH_LENGTH_M
    s1 = jnp.tan(jnp.deg2rad(yaw_deg))
    c3 = (s1 * H - 2.0 * lat_m) / H**3
    c2 = (s1 - 3.0 * c3 * H**2) / (2.0 * H)

    # 3. samples every 0.1 m.
    def sample_x(i: jax.Array) -> jax.Array:
        return i.astype(dtype) * PATH_STEP_M

    def path_y(x: jax.Array) -> jax.Array:
        return x**2 * (c2 + c3 * x)

    n = _num_path_points(horizon)
    x = sample_x(jnp.arange(n))
    dx, dy = jnp.diff(x), jnp.diff(path_y(x))

    # 4. cumulative polyline arc length. dx = 0.1 m > 0, so the plain root is safe, and its
    # derivative is far cheaper under jacfwd than jnp.hypot's guarded one.
    arc = jnp.concatenate([jnp.zeros((1,), dtype), numerics.cumsum(jnp.sqrt(dx * dx + dy * dy))])

    # 5. speed cubic over 3 s with zero end accelerations, distance at the executed steps.
    T = SPEED_HORIZON_S
    b3 = 2.0 * (v0 - v1) / T**3
    b2 = -1.5 * b3 * T
    t = jnp.arange(horizon + 1, dtype=dtype) * STEP_S
    dist = v0 * t + b2 * t**3 / 3.0 + b3 * t**4 / 4.0

    # 6. per-step increments clipped to [0, 1 m], re-accumulated from 0.
    inc = jnp.clip(jnp.diff(dist), 0.0, MAX_STEP_DISTANCE_M)
    s = jnp.concatenate([jnp.zeros((1,), dtype), numerics.cumsum(inc)])

    # 7. linear interpolation in arc length (np.interp semantics) of x, y and the sampled yaw
    # (forward difference, last value repeated). The two samples bracketing each query are
    # evaluated where they are instead of gathered from the sample arrays: the same formulas
    # (equal up to rounding), but a Jacobian then carries tangents of 2·(horizon + 1) samples
    # instead of n, which makes the batched recovery about 1.5× faster.
    def sample_yaw(i: jax.Array) -> jax.Array:
        i = jnp.minimum(i, n - 2)
        x_a, x_b = sample_x(i), sample_x(i + 1)
        return jnp.rad2deg(jnp.arctan((path_y(x_b) - path_y(x_a)) / (x_b - x_a)))

    j, w = _bracket(arc, s)

    def lerp(lo: jax.Array, hi: jax.Array) -> jax.Array:
        return lo + w * (hi - lo)

    x_lo, x_hi = sample_x(j), sample_x(j + 1)
    px = lerp(x_lo, x_hi)
    py = lerp(path_y(x_lo), path_y(x_hi))
    pyaw = lerp(sample_yaw(j), sample_yaw(j + 1))

    # 8. speed = forward-difference displacement / 0.1 s, last value repeated.
    ddx, ddy = jnp.diff(px), jnp.diff(py)
    sq = ddx**2 + ddy**2
    # safe_sqrt keeps the gradient finite when the vehicle stands still (‖Δp‖ = 0).
    step_len = numerics.safe_sqrt(sq)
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
    chex.assert_shape(a, (3,), custom_message="action must be (3,) for one skill; vmap batches")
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
    chex.assert_shape(
        p, (3,), custom_message="params must be (3,) [lat_m, yaw_deg, v1]; vmap batches"
    )
    return jnp.stack([p[0] / LAT_RANGE_M, p[1] / YAW_RANGE_DEG, p[2] / 5.0 - 1.0])


def reference_cost(generated: ArrayLike, window: ArrayLike) -> jax.Array:
    """The original's L1 cost for one window: Σ‖Δp‖₂ + Σ|Δv| + Σ|Δyaw_deg| over all points.

    Args:
        generated: (K, 4) [x, y, speed, yaw_deg] from :func:`generate`.
        window: (K, 4) the demonstrated window in the same format.

    Returns:
        () cost (m + m/s + deg, summed as in the original).
    """
    generated, window = jnp.asarray(generated), jnp.asarray(window)
    chex.assert_shape(
        [generated, window], (None, 4), custom_message="reference_cost takes (K, 4) windows"
    )
    chex.assert_equal_shape([generated, window])
    diff = generated - window
    return (
        jnp.sum(jnp.linalg.norm(diff[:, :2], axis=-1))
        + jnp.sum(jnp.abs(diff[:, 2]))
        + jnp.sum(jnp.abs(diff[:, 3]))
    )


def _original_v0(window: jax.Array) -> jax.Array:
    # The original mixes speed (m/s) and yaw (deg) of point 0 here; reproduced on purpose.
    return jnp.clip(jnp.sqrt(window[0, 2] ** 2 + window[0, 3] ** 2), 0.1, 9.9)


def _analytic_start(window: jax.Array, v0: jax.Array) -> jax.Array:
    dtype = window.dtype
    horizon = window.shape[0] - 1
    t = jnp.arange(1, horizon + 1, dtype=dtype) * STEP_S
    T = SPEED_HORIZON_S
    # With b3 = 2(v0 − v1)/T³ and b2 = −1.5·b3·T: S(t) − v0·t = (v0 − v1)·g(t), linear in v1.
    g = (2.0 / T**3) * (t**4 / 4.0 - 0.5 * T * t**3)
    dist = numerics.chord_distance(window[1:, :2])
    dv = jnp.sum((dist - v0 * t) * g) / jnp.maximum(jnp.sum(g * g), 1e-12)
    v1 = v0 - dv
    x, y = window[1:, 0], window[1:, 1]
    H = PATH_LENGTH_M
    # Fit in x/H so the 2×2 normal equations stay well conditioned.
    c = solver.lstsq2(jnp.stack([(x / H) ** 2, (x / H) ** 3], axis=-1), y, 1e-6)
    lat = c[0] + c[1]
    yaw = jnp.rad2deg(jnp.arctan((2.0 * c[0] + 3.0 * c[1]) / H))
    params = jnp.stack([lat, yaw, v1])
    params = jnp.where(jnp.isfinite(params), params, 0.0)
    return _to_unit(params)


def _to_unit(params: jax.Array) -> jax.Array:
    low = jnp.asarray(REFERENCE_LOW, params.dtype)
    high = jnp.asarray(REFERENCE_HIGH, params.dtype)
    return jnp.clip(2.0 * (params - low) / (high - low) - 1.0, -1.0, 1.0)


def _from_unit(u: jax.Array) -> jax.Array:
    low = jnp.asarray(REFERENCE_LOW, u.dtype)
    high = jnp.asarray(REFERENCE_HIGH, u.dtype)
    return low + 0.5 * (u + 1.0) * (high - low)


def _recover_one(
    config: solver.RecoveryConfig, window: jax.Array, v0: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    horizon = window.shape[0] - 1
    eps2 = config.l1_smoothing**2

    def residual(u: jax.Array) -> jax.Array:
        p = _from_unit(u)
        gen = generate(p[0], p[1], v0, p[2], horizon)
        return (gen - window).reshape(-1)  # (K·4,) [dx, dy, dv, dyaw_deg] per point

    def group_sq(e: jax.Array) -> jax.Array:
        # The position error enters as one Euclidean norm per point, speed and yaw as |·|.
        d = e.reshape(-1, 4) ** 2
        pos = d[:, 0] + d[:, 1]
        return jnp.stack([pos, pos, d[:, 2], d[:, 3]], axis=-1).reshape(-1)

    def weights(e: jax.Array) -> jax.Array:
        return 1.0 / jnp.sqrt(group_sq(e) + eps2)

    def smoothed_l1(e: jax.Array) -> jax.Array:
        d = e.reshape(-1, 4) ** 2
        return jnp.sum(jnp.sqrt(d[:, 0] + d[:, 1] + eps2) + jnp.sqrt(d[:, 2:] + eps2).sum(-1))

    objective = solver.Objective(residual=residual, weights=weights, loss=smoothed_l1)
    starts = solver.grid_and_random(key, config, 3).astype(window.dtype)
    # The original's two SLSQP starts (0 m, ±15°, 5 m/s) are always among the candidates.
    original = _to_unit(jnp.asarray([[0.0, 15.0, 5.0], [0.0, -15.0, 5.0]], window.dtype))
    starts = jnp.concatenate([original, starts])
    if config.analytic_start:
        starts = jnp.concatenate([_analytic_start(window, v0)[None], starts])
    cfg = dataclasses.replace(config, num_refine=min(config.num_refine, starts.shape[0]))
    u, _ = solver.multistart_minimise(objective, starts, cfg)
    params = _from_unit(u)
    cost = reference_cost(generate(params[0], params[1], v0, params[2], horizon), window)
    # As in the original, dynamic_constraint is applied to the returned solution.
    bound = MAX_ACCEL_MPS2 * horizon
    params = params.at[2].set(jnp.clip(params[2], v0 - bound, v0 + bound))
    return params, cost


def make_reference_recovery(
    config: solver.RecoveryConfig | None = None,
) -> Callable[[ArrayLike, ArrayLike | None, jax.Array], tuple[jax.Array, jax.Array]]:
    """Returns ``recover_batch(windows, v0, key) -> (params, cost)``, jitted once per shape.

    ``windows`` is (N, horizon + 1, 4); ``v0=None`` re-derives the start speeds from the windows
    as the original does, in a separate small program, so both forms share one compiled solver.
    ``config=None`` means :data:`REFERENCE_CONFIG`. Memoised per config.
    """
    return _make_reference_recovery(REFERENCE_CONFIG if config is None else config)


@functools.lru_cache(maxsize=32)
def _make_reference_recovery(config: solver.RecoveryConfig):

    @jax.jit
    def solve(windows, v0, key):
        keys = jax.random.split(key, windows.shape[0])
        return jax.vmap(functools.partial(_recover_one, config))(windows, v0, keys)

    def recover_batch(windows, v0, key):
        windows = jnp.asarray(windows)
        if windows.ndim != 3 or windows.shape[-1] != 4 or windows.shape[1] < 2:
            raise ValueError(f"windows must have shape (N, horizon + 1, 4), got {windows.shape}.")
        windows = windows.astype(jnp.result_type(windows, float))
        if v0 is None:
            v0 = _derived_v0(windows)
        v0 = jnp.asarray(v0, windows.dtype)
        chex.assert_rank(v0, {0, 1}, custom_message="v0 must be (N,) like windows, or ()")
        v0 = jnp.broadcast_to(v0, windows.shape[:1])
        return solve(windows, v0, key)

    recover_batch.solve = solve
    return recover_batch


@jax.jit
def _derived_v0(windows: jax.Array) -> jax.Array:
    return jax.vmap(_original_v0)(windows)


def recover_reference(
    windows: ArrayLike,
    v0: ArrayLike | None = None,
    *,
    key: jax.Array | None = None,
    config: solver.RecoveryConfig | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Recovers reference-semantics parameters (the original's SLSQP problem, batched).

    Minimises the original L1 cost (:func:`reference_cost`) within the original bounds
    lat ∈ [−4.9, 4.9] m, yaw ∈ [−29.9, 29.9]°, v1 ∈ [0.1, 9.9] m/s, from the original's two
    starts plus the starts of ``config``.

    Args:
        windows: (N, K, 4) windows [x, y, speed, yaw_deg], K = horizon + 1 (start included).
        v0: (N,) start speeds in m/s, or None to re-derive them as the original does,
            clip(sqrt(w[0, 2]² + w[0, 3]²), 0.1, 9.9).
        key: PRNG key for the random starts (default: key 0).
        config: recovery settings (None: :data:`REFERENCE_CONFIG`).

    Returns:
        params (N, 3) [lat_m, yaw_deg, v1 (m/s)], with v1 clipped by ``dynamic_constraint`` as
        the original does; cost (N,) the true (unsmoothed) L1 cost.
    """
    if key is None:
        key = jax.random.key(0)
    return make_reference_recovery(config)(windows, v0, key)
