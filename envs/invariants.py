"""Physical invariants of a scene, as pure functions: what fuzzing and tests check.

``scene_violations`` measures one state (``jax.vmap`` it for a batch): traffic bodies that overlap
each other, traffic bodies beyond a road edge, traffic headings off the lane, and non-finite
values anywhere in the state. It is cheap enough to run on every step of a million-step fuzz:
each vehicle is tested against the next ``window`` vehicles in order of position along the
road, and ``window_complete`` says whether that window provably held every vehicle close
enough to touch.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from envs import road as road_lib
from envs.geometry import box_corners, boxes_overlap


def _non_finite(tree: Any) -> jax.Array:
    counts = [
        jnp.sum(~jnp.isfinite(leaf))
        for leaf in jax.tree_util.tree_leaves(tree)
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating)
    ]
    return sum(counts, jnp.zeros((), jnp.int32)).astype(jnp.int32)


def scene_violations(state: Any, window: int | None = 16) -> dict[str, jax.Array]:
    """Invariant measurements of one environment state.

    Args:
        state: an ``EnvState`` (unbatched).
        window: each traffic vehicle is tested against the next ``window`` vehicles by position
            along the road; ``None`` tests every pair (exact, O(N²)).

    Returns:
        A dict of scalars:
            ``traffic_overlaps``: int32, pairs of valid traffic vehicles whose bodies overlap;
            ``off_road_m``: float32, largest distance a valid traffic body reaches beyond a road
                edge in m (negative when every body is inside);
            ``max_rel_heading_rad``: float32, largest |heading - road heading| of valid traffic;
            ``non_finite``: int32, non-finite floating-point values in the whole state;
            ``window_complete``: bool, every pair close enough to overlap was tested.
    """
    t = state.traffic
    road = state.road
    n = t.s.shape[0]
    boxes = jnp.stack([t.x, t.y, t.heading, t.length, t.width], axis=-1)
    reach = 0.5 * jnp.hypot(t.length, t.width)  # no body reaches farther from its centre
    if window is None or window >= n - 1:
        pairs = boxes_overlap(boxes[:, None], boxes[None]) & t.valid[:, None] & t.valid[None]
        overlaps = jnp.sum(jnp.triu(pairs, 1))
        complete = jnp.ones((), bool)
    else:
        order = jnp.argsort(jnp.where(t.valid, t.s, jnp.inf))
        b = boxes[order]
        valid = t.valid[order]
        s = jnp.where(valid, t.s[order], jnp.inf)
        shifts = jnp.arange(1, window + 1)
        other = jnp.arange(n)[:, None] + shifts[None, :]  # (N, W) sorted positions
        in_range = other < n
        other = jnp.minimum(other, n - 1)
        pairs = boxes_overlap(b[:, None], b[other]) & valid[:, None] & valid[other] & in_range
        overlaps = jnp.sum(pairs)
        # Complete if the first vehicle past the window is farther along than any two bodies
        # can reach.
        beyond = jnp.minimum(jnp.arange(n) + window + 1, n - 1)
        has_beyond = (jnp.arange(n) + window + 1 < n) & valid & valid[beyond]
        complete = ~jnp.any(has_beyond & (s[beyond] - s < 2.0 * jnp.max(reach)))
    corners = box_corners(t.x, t.y, t.heading, t.length, t.width)  # (N, 4, 2)
    _, corner_d = road_lib.to_frenet(road, corners)
    right, left = road_lib.edges(road)
    excess = jnp.maximum(jnp.max(corner_d, axis=-1) - left, right - jnp.min(corner_d, axis=-1))
    off_road = jnp.max(jnp.where(t.valid, excess, -jnp.inf))
    rel = t.heading - road_lib.heading_at(road, t.s)
    rel = jnp.abs(jnp.arctan2(jnp.sin(rel), jnp.cos(rel)))
    return {
        "traffic_overlaps": overlaps.astype(jnp.int32),
        "off_road_m": off_road.astype(jnp.float32),
        "max_rel_heading_rad": jnp.max(jnp.where(t.valid, rel, 0.0)).astype(jnp.float32),
        "non_finite": _non_finite(state),
        "window_complete": complete,
    }
