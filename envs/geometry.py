"""Oriented-box geometry: corners and separating-axis overlap tests."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def box_corners(
    x: jax.Array, y: jax.Array, heading: jax.Array, length: jax.Array, width: jax.Array
) -> jax.Array:
    """Corners of an oriented rectangle, counter-clockwise from front-left.

    Args:
        x, y: centre in m.
        heading: rad, direction of the length axis.
        length, width: full extents in m.

    Returns:
        (..., 4, 2) corner coordinates in m.
    """
    c, s = jnp.cos(heading), jnp.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    signs = jnp.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    lon = signs[:, 0] * hl[..., None]  # (..., 4)
    lat = signs[:, 1] * hw[..., None]
    cx = x[..., None] + lon * c[..., None] - lat * s[..., None]
    cy = y[..., None] + lon * s[..., None] + lat * c[..., None]
    return jnp.stack([cx, cy], axis=-1)


def boxes_overlap(box_a: jax.Array, box_b: jax.Array) -> jax.Array:
    """Whether two oriented rectangles overlap with positive area (separating-axis test).

    Rectangles that only touch along an edge or at a corner do not overlap.

    Args:
        box_a, box_b: (..., 5) arrays [x, y, heading, length, width] in m and rad; broadcast.

    Returns:
        (...) bool.
    """
    d = box_b[..., :2] - box_a[..., :2]
    ca, sa = jnp.cos(box_a[..., 2]), jnp.sin(box_a[..., 2])
    cb, sb = jnp.cos(box_b[..., 2]), jnp.sin(box_b[..., 2])
    hla, hwa = 0.5 * box_a[..., 3], 0.5 * box_a[..., 4]
    hlb, hwb = 0.5 * box_b[..., 3], 0.5 * box_b[..., 4]
    # Unit axes: each box's length axis u and width axis v.
    axes = (
        (ca, sa),
        (-sa, ca),
        (cb, sb),
        (-sb, cb),
    )
    separated = jnp.zeros(jnp.broadcast_shapes(d.shape[:-1], hla.shape), bool)
    for ax, ay in axes:
        dist = jnp.abs(d[..., 0] * ax + d[..., 1] * ay)
        ra = hla * jnp.abs(ca * ax + sa * ay) + hwa * jnp.abs(-sa * ax + ca * ay)
        rb = hlb * jnp.abs(cb * ax + sb * ay) + hwb * jnp.abs(-sb * ax + cb * ay)
        # A small tolerance keeps exactly touching boxes apart despite rounding.
        separated = separated | (dist >= ra + rb - 1e-6)
    return ~separated
