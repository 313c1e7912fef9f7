"""Road geometry behind a small interface.

Everything outside this module (traffic, ego events, reward, raster) talks to the road through
Frenet coordinates: ``s`` is the arc length along the route centreline reference (m) and ``d`` is
the lateral offset to the left of the road's right edge (m). Lanes are numbered from the right,
lane ``i`` spanning ``d in [i * w, (i + 1) * w]``.

Only straight roads exist today; a curved block, roundabout or intersection implements the same
functions (``to_frenet``, ``to_world``, ``heading_at``) and nothing else changes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Road:
    """A straight multi-lane road along the world +x axis, starting at x = 0.

    Attributes:
        num_lanes: () int32, lanes in use this episode (≤ the config's ``max_lanes``).
        lane_width: () float32, lane width in m.
        length: () float32, road length in m.
        block_ends: (num_blocks + 1,) float32, longitudinal end of each block in m (the first
            entry is the first block). Used for drawing and bookkeeping only.
    """

    num_lanes: jax.Array
    lane_width: jax.Array
    length: jax.Array
    block_ends: jax.Array

    @property
    def width(self) -> jax.Array:
        """Total road width in m, ()."""
        return self.num_lanes * self.lane_width


def to_frenet(road: Road, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World (x, y) in m, shape (..., 2) -> Frenet (s, d), each (...)."""
    del road  # a straight road along +x starting at the origin
    return xy[..., 0], xy[..., 1]


def to_world(road: Road, s: jax.Array, d: jax.Array) -> jax.Array:
    """Frenet (s, d) in m -> world (x, y), shape (..., 2)."""
    del road
    return jnp.stack([s, d], axis=-1)


def heading_at(road: Road, s: jax.Array) -> jax.Array:
    """Heading of the road reference line at arc length ``s`` (rad), same shape as ``s``."""
    del road
    return jnp.zeros_like(s)


def lane_center(road: Road, lane: jax.Array) -> jax.Array:
    """Lateral offset of the centre of lane ``lane`` (m)."""
    return (lane.astype(jnp.float32) + 0.5) * road.lane_width


def lane_index(road: Road, d: jax.Array) -> jax.Array:
    """Lane index (int32) containing lateral offset ``d``, clipped to the road's lanes."""
    idx = jnp.floor(d / road.lane_width).astype(jnp.int32)
    return jnp.clip(idx, 0, road.num_lanes - 1)


def edges(road: Road) -> tuple[jax.Array, jax.Array]:
    """Lateral offsets (m) of the right and left road edges."""
    return jnp.zeros_like(road.lane_width), road.width
