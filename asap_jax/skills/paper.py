"""Parameterized motion skills with the paper's semantics (Wang et al., RSS 2023, §IV-A).

One skill is fixed by the start state (v0, a0) and four end-boundary parameters
θ = (y_e [m], φ_e [rad], v_e [m/s], a_e [m/s²]). Generation has the paper's three steps:

1. **Speed profile.** A cubic v(t) on exactly the skill window [0, T·dt] with v(0)=v0, v'(0)=a0,
   v(T·dt)=v_e, v'(T·dt)=a_e. The executed speed is v clamped to [0, v_max]; the travelled
   distance S(t) is the integral of the clamped speed (composite Simpson on a sub-grid aligned to
   the simulation steps, exact for the unclamped cubic), so it never decreases.
2. **Path.** A cubic y(x) in the ego frame with y(0)=0, y'(0)=0, y(x_e)=y_e, y'(x_e)=tan φ_e.
   The endpoint's longitudinal position is the farthest distance the vehicle can reach in the
   window (the paper), ``x_e = max(S(T·dt), min_path_length_m)`` with the floor defaulting to
   the reach at the speed limit, v_max·T·dt, so by default x_e = v_max·T·dt (10 m for a 1-s
   skill). The path's geometry then does not shrink with the speed: a slow vehicle covers the
   first S(T·dt) metres of the same gentle path instead of a steep cubic squeezed into a metre
   (which would turn it sideways at walking pace). A smaller floor gives x_e = S(T·dt), the
   endpoint at the distance actually travelled. Since the arc length up to x_e is at least
   x_e ≥ S(T·dt), every travelled distance projects onto the cubic; beyond x_e the path
   continues straight with heading φ_e, so projection can never run off the path.
3. **Projection.** The distance S(t_k) is mapped to the point of the path at arc length
   S(t_k); the heading is the tangent angle there, speed and acceleration come from the profile.

Everything here is for one example; batch with ``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from asap_jax.skills import numerics
from envs import validation

__all__ = [
    "SkillSpace",
    "generate",
    "path_coefficients",
    "speed_profile",
    "to_ego",
    "to_physical",
    "to_unit",
    "to_world",
]

# Three-point Gauss–Legendre rule on [0, 1]: exact for polynomials up to degree 5, which keeps
# the tabulated arc length accurate to well below a micrometre with 16 intervals.
_GL_NODES = np.array([0.5 - math.sqrt(0.15), 0.5, 0.5 + math.sqrt(0.15)])
_GL_WEIGHTS = np.array([5.0 / 18.0, 8.0 / 18.0, 5.0 / 18.0])


def _check_range(name: str, value: tuple[float, float], unit: str) -> tuple[float, float]:
    low, high = validation.check_pair("SkillSpace", name, value, unit=unit)
    if not low < high:
        raise ValueError(
            f"SkillSpace.{name} is empty: low={low} must be strictly below high={high}."
        )
    return low, high


@dataclasses.dataclass(frozen=True)
class SkillSpace:
    """Static definition of the skill parameter space (hashable, usable as a jit static arg).

    Attributes:
        horizon: T, number of 0.1-s simulation steps one skill spans (shape-deciding).
        dt: simulation step in s.
        lateral_range_m: (low, high) of the end lateral offset y_e in m.
        heading_range_rad: (low, high) of the end heading φ_e in rad, inside (-π/2, π/2).
        speed_range_mps: (low, high) of the end speed v_e in m/s, inside [0, max_speed_mps].
        accel_range_mps2: (low, high) of the end acceleration a_e in m/s².
        max_speed_mps: v_max, the executed speed is clamped to [0, v_max] m/s.
        min_path_length_m: floor of the path endpoint x_e in m; None (default) uses the reach at
            the speed limit, max_speed_mps·horizon·dt (see module docstring).
        num_path_samples: intervals used to tabulate the arc length of the path cubic (16
            places every state within ~2e-5 m of the exact arc-length projection).
        num_speed_substeps: Simpson panels per simulation step for the distance integral.
    """

    horizon: int = 10
    dt: float = 0.1
    lateral_range_m: tuple[float, float] = (-5.0, 5.0)
    heading_range_rad: tuple[float, float] = (-math.radians(30.0), math.radians(30.0))
    speed_range_mps: tuple[float, float] = (0.0, 10.0)
    accel_range_mps2: tuple[float, float] = (-2.0, 2.0)
    max_speed_mps: float = 10.0
    min_path_length_m: float | None = None
    num_path_samples: int = 16
    num_speed_substeps: int = 2

    def __post_init__(self) -> None:
        owner = "SkillSpace"
        validation.check_int(owner, "horizon", self.horizon, lo=1, what="an integer of steps")
        validation.check_number(owner, "dt", self.dt, lo=0.0, lo_open=True, unit="s")
        units = {
            "lateral_range_m": "m",
            "heading_range_rad": "rad",
            "speed_range_mps": "m/s",
            "accel_range_mps2": "m/s²",
        }
        for name, unit in units.items():
            object.__setattr__(self, name, _check_range(name, getattr(self, name), unit))
        validation.check_number(
            owner, "max_speed_mps", self.max_speed_mps, lo=0.0, lo_open=True, unit="m/s"
        )
        validation.check_number(
            owner,
            "min_path_length_m",
            self.min_path_length_m,
            lo=0.0,
            lo_open=True,
            unit="m",
            allow_none=True,
        )
        validation.check_int(owner, "num_path_samples", self.num_path_samples, lo=2)
        validation.check_int(owner, "num_speed_substeps", self.num_speed_substeps, lo=1)
        lo, hi = self.heading_range_rad
        if lo <= -math.pi / 2 or hi >= math.pi / 2:
            raise ValueError(
                "SkillSpace.heading_range_rad must lie strictly inside (-pi/2, pi/2) rad so the "
                f"path y(x) stays a function of x, got {self.heading_range_rad!r}."
            )
        lo, hi = self.speed_range_mps
        if lo < 0 or hi > self.max_speed_mps:
            raise ValueError(
                f"SkillSpace.speed_range_mps {self.speed_range_mps!r} must lie inside "
                f"[0, max_speed_mps={self.max_speed_mps}] m/s."
            )
        if self.min_path_length_m is None:
            object.__setattr__(
                self, "min_path_length_m", float(self.max_speed_mps * self.horizon * self.dt)
            )

    @property
    def duration_s(self) -> float:
        """Length of the skill window T·dt in s."""
        return self.horizon * self.dt

    @property
    def low(self) -> np.ndarray:
        """Lower bounds of θ = (y_e, φ_e, v_e, a_e), shape (4,), SI units."""
        return np.array(
            [
                self.lateral_range_m[0],
                self.heading_range_rad[0],
                self.speed_range_mps[0],
                self.accel_range_mps2[0],
            ]
        )

    @property
    def high(self) -> np.ndarray:
        """Upper bounds of θ = (y_e, φ_e, v_e, a_e), shape (4,), SI units."""
        return np.array(
            [
                self.lateral_range_m[1],
                self.heading_range_rad[1],
                self.speed_range_mps[1],
                self.accel_range_mps2[1],
            ]
        )


def to_physical(space: SkillSpace, action: ArrayLike) -> jax.Array:
    """Maps a policy action in [-1, 1]^4 to physical skill parameters.

    Args:
        space: the skill space.
        action: (4,) unit action; clipped to [-1, 1], non-finite entries are treated as 0.

    Returns:
        (4,) θ = (y_e [m], φ_e [rad], v_e [m/s], a_e [m/s²]), affine in the clipped action.
    """
    action = jnp.asarray(action)
    chex.assert_shape(
        action, (4,), custom_message="action must be (4,) for one skill; vmap batches"
    )
    action = jnp.clip(jnp.where(jnp.isfinite(action), action, 0.0), -1.0, 1.0)
    low, high = jnp.asarray(space.low, action.dtype), jnp.asarray(space.high, action.dtype)
    return low + 0.5 * (action + 1.0) * (high - low)


def to_unit(space: SkillSpace, theta: ArrayLike) -> jax.Array:
    """Inverse of :func:`to_physical`: (4,) θ in SI units to a (4,) action in [-1, 1]."""
    theta = jnp.asarray(theta)
    chex.assert_shape(theta, (4,), custom_message="theta must be (4,) for one skill; vmap batches")
    low, high = jnp.asarray(space.low, theta.dtype), jnp.asarray(space.high, theta.dtype)
    return jnp.clip(2.0 * (theta - low) / (high - low) - 1.0, -1.0, 1.0)


def speed_profile(
    space: SkillSpace, v0: ArrayLike, a0: ArrayLike, v_e: ArrayLike, a_e: ArrayLike
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Executed speed, acceleration and distance of the skill at t_k = k·dt, k = 1..T.

    The cubic v(t) = v0 + a0 t + b2 t² + b3 t³ spans exactly [0, T·dt] (paper, "Speed Profile
    Generation"); with Δv = v_e − v0 − a0·T·dt and Δa = a_e − a0,
    b3 = (Δa·T·dt − 2Δv)/(T·dt)³ and b2 = (3Δv − Δa·T·dt)/(T·dt)².

    Args:
        space: the skill space.
        v0: () start speed in m/s (clamped to [0, v_max]).
        a0: () start acceleration in m/s².
        v_e: () end speed in m/s.
        a_e: () end acceleration in m/s².

    Returns:
        speed (T,) m/s clamped to [0, v_max]; accel (T,) m/s², zero where the clamp holds the
        speed; distance (T,) m, the integral of the clamped speed from 0 to t_k.
    """
    chex.assert_rank(
        [v0, a0, v_e, a_e], 0, custom_message="speed_profile is for one skill; vmap batches"
    )
    duration = space.duration_s
    v0 = jnp.clip(v0, 0.0, space.max_speed_mps)
    dv = v_e - v0 - a0 * duration
    da = a_e - a0
    b3 = (da * duration - 2.0 * dv) / duration**3
    b2 = (3.0 * dv - da * duration) / duration**2

    def velocity(t: jax.Array) -> jax.Array:
        return v0 + t * (a0 + t * (b2 + t * b3))

    def clamped(t: jax.Array) -> jax.Array:
        return jnp.clip(velocity(t), 0.0, space.max_speed_mps)

    # Composite Simpson with `num_speed_substeps` panels per step: panel boundaries coincide
    # with the step times, and every panel integrates a non-negative function to a
    # non-negative value, so the distance is exact for the unclamped cubic and never decreases.
    panels = space.horizon * space.num_speed_substeps
    h = space.dt / space.num_speed_substeps
    t_grid = jnp.arange(2 * panels + 1, dtype=jnp.result_type(v0, float)) * (0.5 * h)
    v_grid = clamped(t_grid)
    panel = (h / 6.0) * (v_grid[0:-1:2] + 4.0 * v_grid[1::2] + v_grid[2::2])
    distance = numerics.cumsum(panel)[space.num_speed_substeps - 1 :: space.num_speed_substeps]

    t_steps = jnp.arange(1, space.horizon + 1, dtype=t_grid.dtype) * space.dt
    raw_speed = velocity(t_steps)
    raw_accel = a0 + t_steps * (2.0 * b2 + 3.0 * t_steps * b3)
    speed = jnp.clip(raw_speed, 0.0, space.max_speed_mps)
    held = ((raw_speed <= 0.0) & (raw_accel < 0.0)) | (
        (raw_speed >= space.max_speed_mps) & (raw_accel > 0.0)
    )
    accel = jnp.where(held, 0.0, raw_accel)
    return speed, accel, distance


def path_coefficients(y_e: ArrayLike, tan_phi_e: ArrayLike, x_e: ArrayLike) -> jax.Array:
    """Coefficients (c2, c3) of the path y(x) = c2 x² + c3 x³ with the four boundary conditions.

    Args:
        y_e: () end lateral offset in m.
        tan_phi_e: () tangent of the end heading.
        x_e: () endpoint longitudinal position in m, > 0.

    Returns:
        (2,) array [c2 in 1/m, c3 in 1/m²].
    """
    chex.assert_rank(
        [y_e, tan_phi_e, x_e], 0, custom_message="path_coefficients is for one path; vmap batches"
    )
    c2 = (3.0 * y_e - tan_phi_e * x_e) / x_e**2
    c3 = (tan_phi_e * x_e - 2.0 * y_e) / x_e**3
    return jnp.stack([c2, c3])


def _gauss_legendre(values: jax.Array) -> jax.Array:
    # Σ w_i f_i over the last axis (the three nodes), written out: XLA's CPU backend turns a
    # multiply-and-reduce against a constant vector into a batched dot whose broadcast operand
    # it materialises, several times slower under vmap and jacfwd than three fused products.
    w = _GL_WEIGHTS
    return w[0] * values[..., 0] + w[1] * values[..., 1] + w[2] * values[..., 2]


def _path_slope(c2: jax.Array, c3: jax.Array, x: jax.Array) -> jax.Array:
    return x * (2.0 * c2 + 3.0 * c3 * x)


def generate(space: SkillSpace, theta: ArrayLike, v0: ArrayLike, a0: ArrayLike) -> jax.Array:
    """Generates one motion skill in the ego frame (paper, "Motion Skill Generation").

    Args:
        space: the skill space (static).
        theta: (4,) (y_e [m], φ_e [rad], v_e [m/s], a_e [m/s²]); clamped onto the space's box.
        v0: () start speed in m/s.
        a0: () start acceleration in m/s².

    Returns:
        (T, 5) states at t_k = k·dt, k = 1..T, columns [x (m), y (m), heading (rad),
        speed (m/s), accel (m/s²)], in the ego frame of the start pose (x forward, y left).
    """
    theta = jnp.asarray(theta)
    chex.assert_shape(
        theta, (4,), custom_message="theta must be (4,) (y_e, φ_e, v_e, a_e); vmap for batches"
    )
    dtype = jnp.result_type(theta, float)
    theta = jnp.clip(theta.astype(dtype), space.low.astype(dtype), space.high.astype(dtype))
    v0 = jnp.asarray(v0, dtype)
    a0 = jnp.asarray(a0, dtype)
    chex.assert_rank([v0, a0], 0, custom_message="v0 and a0 are () for one skill; vmap batches")
    y_e, phi_e, v_e, a_e = theta[0], theta[1], theta[2], theta[3]

    # 1. speed profile and travelled distance.
    speed, accel, distance = speed_profile(space, v0, a0, v_e, a_e)

    # 2. path cubic with the endpoint at the farthest reachable distance.
    x_e = jnp.maximum(distance[-1], space.min_path_length_m)
    tan_phi = jnp.tan(phi_e)
    c2, c3 = path_coefficients(y_e, tan_phi, x_e)

    # 3. arc-length table at the sample nodes (Gauss–Legendre per interval).
    n = space.num_path_samples
    step = x_e / n
    x_nodes = jnp.arange(n + 1, dtype=dtype) * step
    gl_x = x_nodes[:-1, None] + step * jnp.asarray(_GL_NODES, dtype)[None, :]
    seg_len = step * _gauss_legendre(jnp.sqrt(1.0 + _path_slope(c2, c3, gl_x) ** 2))
    arc = jnp.concatenate([jnp.zeros((1,), dtype), numerics.cumsum(seg_len)])  # (n + 1,) m

    # 4. invert the arc length: pick the interval, interpolate, then one Newton step on the
    # exact arc length inside the interval (quadratic convergence: ~2e-5 m with 16 intervals).
    idx = jnp.searchsorted(arc[1:-1], distance, side="left", method="scan")  # (T,) in [0, n - 1]
    arc_lo = arc[idx]
    frac = jnp.clip((distance - arc_lo) / seg_len[idx], 0.0, 1.0)
    x_lo = x_nodes[idx]
    x_guess = x_lo + frac * step
    partial_x = x_lo[:, None] + (x_guess - x_lo)[:, None] * jnp.asarray(_GL_NODES, dtype)[None, :]
    partial = (x_guess - x_lo) * _gauss_legendre(
        jnp.sqrt(1.0 + _path_slope(c2, c3, partial_x) ** 2)
    )
    slope_guess = _path_slope(c2, c3, x_guess)
    x_proj = x_guess + (distance - arc_lo - partial) / jnp.sqrt(1.0 + slope_guess**2)
    x_proj = jnp.clip(x_proj, 0.0, x_e)

    # 5. straight continuation with the end heading for any distance past the path table.
    excess = jnp.maximum(distance - arc[-1], 0.0)
    slope = _path_slope(c2, c3, x_proj)
    heading = jnp.arctan(slope)
    x = x_proj + excess * jnp.cos(phi_e)
    y = x_proj**2 * (c2 + c3 * x_proj) + excess * jnp.sin(phi_e)
    return jnp.stack([x, y, heading, speed, accel], axis=-1)


def _rotation(angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def _check_frame_args(
    name: str, states: jax.Array, origin_xy: jax.Array, origin_heading: jax.Array
) -> None:
    chex.assert_rank(states, 2, custom_message=f"{name} takes (T, C) states; vmap batches")
    chex.assert_type(states, float, custom_message=f"{name} needs floating-point states")
    chex.assert_shape(origin_xy, (2,), custom_message=f"{name}: origin_xy must be (2,)")
    chex.assert_rank(origin_heading, 0, custom_message=f"{name}: origin_heading must be ()")


def to_world(ego_traj: ArrayLike, origin_xy: ArrayLike, origin_heading: ArrayLike) -> jax.Array:
    """Maps ego-frame states to the world frame.

    Args:
        ego_traj: (T, C) states with C ≥ 2, columns [x, y, heading (rad), ...] in the ego frame.
        origin_xy: (2,) world position of the ego origin in m.
        origin_heading: () world heading of the ego x axis in rad.

    Returns:
        (T, C) world states: positions rotated and translated, heading (if present) plus
        origin_heading; remaining columns (speed, accel) unchanged.
    """
    ego_traj = jnp.asarray(ego_traj)
    origin_xy = jnp.asarray(origin_xy, ego_traj.dtype)
    origin_heading = jnp.asarray(origin_heading, ego_traj.dtype)
    _check_frame_args("to_world", ego_traj, origin_xy, origin_heading)
    xy = ego_traj[:, :2] @ _rotation(origin_heading).T + origin_xy
    out = ego_traj.at[:, :2].set(xy)
    if ego_traj.shape[-1] > 2:
        out = out.at[:, 2].add(origin_heading)
    return out


def to_ego(world_states: ArrayLike, origin_xy: ArrayLike, origin_heading: ArrayLike) -> jax.Array:
    """Inverse of :func:`to_world`: (T, C) world states to the ego frame of the given origin.

    Headings are wrapped to [-π, π) so a trajectory near the ±π seam stays continuous in the ego
    frame as long as it turns by less than π.
    """
    world_states = jnp.asarray(world_states)
    origin_xy = jnp.asarray(origin_xy, world_states.dtype)
    origin_heading = jnp.asarray(origin_heading, world_states.dtype)
    _check_frame_args("to_ego", world_states, origin_xy, origin_heading)
    rel = world_states[:, :2] - origin_xy
    out = world_states.at[:, :2].set(rel @ _rotation(origin_heading))
    if world_states.shape[-1] > 2:
        rel_heading = world_states[:, 2] - origin_heading
        out = out.at[:, 2].set(jnp.mod(rel_heading + jnp.pi, 2.0 * jnp.pi) - jnp.pi)
    return out
