"""Per-lane neighbour search: lane occupancy, sorted lane links, leaders and followers.

The search sorts the scene once by longitudinal position and links each lane's occupants
(``lane_links``), so the leader and follower of every vehicle in any lane are gathers
(``neighbours``): no Python loop over vehicles and no pairwise table. M is the number of
vehicles in the scene (the traffic plus the ego), L the number of lane slots.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.road import Road
from envs.sorting import stable_argsort

FAR_M = 1e4  # m, stands for "no vehicle": beyond any road length


class Neighbours(NamedTuple):
    """Nearest vehicle ahead and behind each vehicle, in one lane per vehicle.

    Attributes:
        leader: (M,) int32 index of the leader, or -1.
        leader_gap: (M,) bumper gap to the leader in m (``FAR_M`` without one).
        follower: (M,) int32 index of the follower, or -1.
        follower_gap: (M,) bumper gap to the follower in m (``FAR_M`` without one).
    """

    leader: jax.Array
    leader_gap: jax.Array
    follower: jax.Array
    follower_gap: jax.Array


class LaneLinks(NamedTuple):
    """Per-lane "next occupant" links over the vehicles sorted by longitudinal position.

    With the order fixed once per step, the leader of any vehicle in any lane is one gather away:
    O(M L) work after one stable sort (``envs.sorting.stable_argsort``), instead of an O(M² L)
    pairwise table.

    Attributes:
        order: (M,) vehicle indices by increasing s (absent vehicles last).
        rank: (M,) position of each vehicle in ``order``.
        next_pos: (M, L) sorted position of the nearest occupant of lane l strictly after
            position k, or M.
        prev_pos: (M, L) sorted position of the nearest occupant strictly before k, or -1.
    """

    order: jax.Array
    rank: jax.Array
    next_pos: jax.Array
    prev_pos: jax.Array


def sort_by_position(s: jax.Array, present: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(order, rank)`` of vehicles by increasing ``s`` (m); absent vehicles go last."""
    return stable_argsort(jnp.where(present, s, jnp.inf))


def lane_links(order: jax.Array, rank: jax.Array, occupied: jax.Array) -> LaneLinks:
    """Build ``LaneLinks`` for the lane membership ``occupied``, (M, L) bool."""
    m, num_lanes = occupied.shape
    occ = occupied[order]
    pos = jnp.arange(m, dtype=jnp.int32)[:, None]
    after = jax.lax.cummin(jnp.where(occ, pos, m), axis=0, reverse=True)
    before = jax.lax.cummax(jnp.where(occ, pos, -1), axis=0)
    next_pos = jnp.concatenate([after[1:], jnp.full((1, num_lanes), m, jnp.int32)])
    prev_pos = jnp.concatenate([jnp.full((1, num_lanes), -1, jnp.int32), before[:-1]])
    return LaneLinks(order, rank, next_pos, prev_pos)


def neighbours(links: LaneLinks, s: jax.Array, length: jax.Array, lane: jax.Array) -> Neighbours:
    """Leader and follower of every vehicle among the occupants of its query lane.

    Args:
        links: lane links of the scene.
        s: (M,) longitudinal centre positions, m.
        length: (M,) body lengths, m.
        lane: (M,) int32 lane to search for each vehicle.

    Returns:
        ``Neighbours``; a vehicle is never its own neighbour, gaps are bumper to bumper.
    """
    m = s.shape[0]
    lane = jnp.clip(lane, 0, links.next_pos.shape[1] - 1)[:, None]
    k_next = jnp.take_along_axis(links.next_pos[links.rank], lane, axis=1)[:, 0]
    k_prev = jnp.take_along_axis(links.prev_pos[links.rank], lane, axis=1)[:, 0]
    leader = jnp.where(k_next < m, links.order[jnp.minimum(k_next, m - 1)], -1)
    follower = jnp.where(k_prev >= 0, links.order[jnp.maximum(k_prev, 0)], -1)

    def gap(j, sign):
        jj = jnp.maximum(j, 0)
        return jnp.where(j >= 0, sign * (s[jj] - s) - 0.5 * (length + length[jj]), FAR_M)

    return Neighbours(leader, gap(leader, 1.0), follower, gap(follower, -1.0))


def nearer_leader(a: Neighbours, b: Neighbours) -> Neighbours:
    """Per vehicle, the closer of two leaders (followers are kept from ``a``)."""
    use_b = b.leader_gap < a.leader_gap
    return a._replace(
        leader=jnp.where(use_b, b.leader, a.leader),
        leader_gap=jnp.where(use_b, b.leader_gap, a.leader_gap),
    )


def lane_occupancy(
    road: Road,
    d: jax.Array,
    width: jax.Array,
    lane: jax.Array,
    max_lanes: int,
    *,
    half_extent: jax.Array | None = None,
) -> jax.Array:
    """Lanes each vehicle occupies: those its body overlaps, plus the lane it changes into.

    Args:
        road: the road.
        d: (M,) lateral centre offsets, m.
        width: (M,) body widths, m.
        lane: (M,) int32 lanes the vehicles drive in or change into.
        max_lanes: static number of lane slots.
        half_extent: (M,) lateral half extent of each body in m; a body turned by ψ off the
            lane reaches ``0.5 (width cos ψ + length |sin ψ|)`` to either side. Defaults to
            ``width / 2`` (bodies aligned with the lane).

    Returns:
        (M, max_lanes) bool.
    """
    lanes = jnp.arange(max_lanes)
    lo = lanes * road.lane_width
    hi = lo + road.lane_width
    half = 0.5 * width if half_extent is None else half_extent
    margin = 0.2  # m, a body that only grazes a lane line does not occupy the next lane
    touch = (d[:, None] + half[:, None] - margin > lo[None, :]) & (
        d[:, None] - half[:, None] + margin < hi[None, :]
    )
    return (touch | (lane[:, None] == lanes[None, :])) & (lanes[None, :] < road.num_lanes)
