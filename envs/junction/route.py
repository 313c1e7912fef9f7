"""Ego localization on the lane graph and its Frenet position along the route.

This is MetaDrive 0.2.4's navigation (``reference/scenarios.md`` §1.6, §3.5) for one environment,
in closed form on a ``MapBank``:

* **On a lane.** MetaDrive casts a ray under the vehicle centre onto lane surfaces that are the
  lane width plus ``SURFACE_MARGIN_M`` = 0.6 m per side (``SIDEWALK_LINE_DIST``) and keeps the
  lanes whose heading is within ±90° of the vehicle's. Here a lane contains a point when
  ``|d| ≤ w/2 + 0.6`` and ``−4 ≤ s < len + 4`` (``END_MARGIN_M``) and ``cos(lane heading −
  heading) > 0``; the 4-m end margin keeps a lane end from flickering at a road boundary.
* **Current lane** (MetaDrive's ``_get_current_lane`` preference). The centre is projected on every
  lane of route roads ``route_idx − 1 … route_idx + 2`` (at most 4 × 6 projections). The lane is
  the containing lane with the smallest ``|d|`` on route road ``route_idx``, else on
  ``route_idx + 1``, else on ``route_idx + 2``, else on ``route_idx − 1``; when none contains the
  centre, the same-direction lane of those roads nearest to the centre (distance to its
  centreline segment, ``on_lane`` false); −1 when no lane of those roads points within ±90°.
  That order is over the lanes that contain the centre *before their end* (``s ≤ len``, where
  MetaDrive's lane surface ends); a lane that contains it only by the end margin comes after all
  of them. Past the end of its road the centre therefore moves onto the next road's lane at once,
  as in MetaDrive. The extrapolated lane drifts away where the two roads bend apart: 3 m into a
  roundabout exit of radius 7.2 m (map 4 of the default bank), the exit's centre line lies
  0.68 m to the right of the ring's outer lane extrapolated, so ``out_of_route`` (beyond that
  lane's right edge, 1.67 m from its centre) fired on a car 1 m inside its exit lane.
* **Route index.** ``route_idx`` advances to ``k`` when the chosen lane contains the centre and
  lies on route road ``k > route_idx`` (so by at most 2 per call), and never moves otherwise: it
  never decreases. MetaDrive's extra condition ``s < 5 m`` (``CKPT_UPDATE_RANGE``) is dropped on
  purpose: a lane of the current road is preferred while the centre is on it, so the next road
  is only chosen once the centre has passed the current road's end, and a road shorter than
  one step's travel can be skipped in one call.
* **Route Frenet.** ``s_route = ego_route_cum[route_idx] + s`` with ``s`` projected on route road
  ``route_idx``'s middle lane ``int(n/2)`` (MetaDrive's ``navi_distance`` lane), and ``d_route`` =
  distance from lane 0's left edge toward the right (0 … n·w across the road), MetaDrive's
  ``_dist_to_route_left_right``. Both use ``route_idx`` after the update.

Every function reads ``bank.field[map_id, ...]`` only, for one environment; batch with
``jax.vmap(..., in_axes=(None, 0, ...))`` and pass the bank un-batched.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.lanegraph.bank import MapBank
from envs.lanegraph.geometry import LANE_ARC, LANE_PAD, heading_xp, pose_xp, project_xp
from envs.neighbours import FAR_M

SURFACE_MARGIN_M = 0.6  # MetaDrive's SIDEWALK_LINE_DIST: lane surface beyond each line, m
END_MARGIN_M = 4.0  # a lane contains points up to this far before its start and past its end, m
ROUTE_WINDOW = (-1, 0, 1, 2)  # route roads projected on, relative to route_idx
_WINDOW_RANK = (3, 0, 1, 2)  # preference of each window road (0 = first choice)


class RouteLocation(NamedTuple):
    """Where the ego is on its route (one environment; every field is a scalar).

    Attributes:
        route_idx: () int32 index into ``bank.ego_route[map_id]`` of the current route road; it
            only moves forward.
        lane: () int32 lane id the ego is localized on (a lane of a route road containing the
            centre, else the nearest same-direction lane of the route roads around it), −1 if none.
        s: () float32 arc length on ``lane`` in m (0 when ``lane`` is −1).
        d: () float32 lateral offset on ``lane`` in m, positive to the left (0 when ``lane`` is −1).
        on_lane: () bool, ``lane`` contains the centre (``lane_surface``).
        s_route: () float32 distance along the route in m: ``ego_route_cum[route_idx]`` plus the arc
            length projected on the middle lane ``int(n/2)`` of route road ``route_idx``.
        d_route: () float32 lateral position across route road ``route_idx`` in m, from lane 0's
            left edge toward the right (0 … n·w inside the road).
    """

    route_idx: jax.Array
    lane: jax.Array
    s: jax.Array
    d: jax.Array
    on_lane: jax.Array
    s_route: jax.Array
    d_route: jax.Array


def lane_surface(
    kind: jax.Array,
    geom: jax.Array,
    length: jax.Array,
    width: jax.Array,
    xy: jax.Array,
    heading: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """A point against lane surfaces: MetaDrive's ray localization, in closed form.

    Args:
        kind: (...) lane kinds (``LANE_PAD`` rows never contain anything).
        geom: (..., 6) lane rows.
        length: (...) lane lengths in m.
        width: (...) lane widths in m.
        xy: (2,) the point in m.
        heading: () the vehicle heading in rad.

    Returns:
        s (...) and d (...) in m (the lane coordinates of ``xy``); ``contains`` (...) bool, the
        surface contains the point (``|d| ≤ w/2 + 0.6``, ``−4 ≤ s < len + 4``, same direction);
        ``same_direction`` (...) bool, the lane heading at ``s`` is within ±90° of ``heading``
        (false for padding); ``distance`` (...) in m from the point to the lane's centreline
        segment ``0 ≤ s ≤ len`` (``hypot(d, s beyond the ends)``).
    """
    s, d = project_xp(jnp, kind, geom, xy)
    lane_heading = heading_xp(jnp, kind, geom, s)
    same_direction = (jnp.cos(lane_heading - heading) > 0.0) & (kind != LANE_PAD)
    contains = (
        same_direction
        & (jnp.abs(d) <= 0.5 * width + SURFACE_MARGIN_M)
        & (s >= -END_MARGIN_M)
        & (s < length + END_MARGIN_M)
    )
    beyond = jnp.maximum(jnp.maximum(-s, s - length), 0.0)
    return s, d, contains, same_direction, jnp.hypot(d, beyond)


def route_frenet(
    bank: MapBank, map_id: jax.typing.ArrayLike, route_idx: jax.Array, xy: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Route coordinates of ``xy`` (2,) m on route road ``route_idx`` of map ``map_id``.

    Returns:
        ``s_route`` () in m (``ego_route_cum[route_idx]`` + arc length on the road's lane
        ``int(n/2)``) and ``d_route`` () in m (from lane 0's left edge toward the right).
    """
    road = bank.ego_route[map_id, route_idx]
    n = bank.road_n[map_id, road]
    mid = bank.road_lanes[map_id, road, n // 2]
    lane0 = bank.road_lanes[map_id, road, 0]
    lanes = jnp.stack([mid, lane0])
    s, d = project_xp(jnp, bank.lane_kind[map_id, lanes], bank.lane_geom[map_id, lanes], xy)
    s_route = bank.ego_route_cum[map_id, route_idx] + s[0]
    d_route = 0.5 * bank.lane_width[map_id, lane0] - d[1]
    return s_route, d_route


def localize(
    bank: MapBank,
    map_id: jax.typing.ArrayLike,
    route_idx: jax.typing.ArrayLike,
    xy: jax.Array,
    heading: jax.Array,
) -> RouteLocation:
    """Localize the ego centre on the route (module docstring for the rules).

    Args:
        bank: the map bank (un-batched under ``vmap``).
        map_id: () int, the map.
        route_idx: () int, the current route road (index into ``bank.ego_route[map_id]``), from the
            previous call or ``initial_location``.
        xy: (2,) ego centre in m.
        heading: () ego heading in rad.

    Returns:
        The ``RouteLocation``; its ``route_idx`` is in ``[route_idx, route_idx + 2]``.
    """
    route_idx = jnp.asarray(route_idx, jnp.int32)
    num_route = bank.ego_route_num[map_id]
    offsets = jnp.asarray(ROUTE_WINDOW, jnp.int32)  # (4,)
    k = route_idx + offsets
    k_valid = (k >= 0) & (k < num_route)
    road = bank.ego_route[map_id, jnp.clip(k, 0, bank.ego_route.shape[1] - 1)]  # (4,)
    lanes = bank.road_lanes[map_id, jnp.maximum(road, 0)]  # (4, 6)
    valid = (k_valid & (road >= 0))[:, None] & (lanes >= 0)
    safe = jnp.maximum(lanes, 0)
    s, d, contains, same, dist = lane_surface(
        bank.lane_kind[map_id, safe],
        bank.lane_geom[map_id, safe],
        bank.lane_len[map_id, safe],
        bank.lane_width[map_id, safe],
        xy,
        heading,
    )
    contains, same = contains & valid, same & valid
    # |d| ≤ w/2 + 0.6 < 3 m, so rank·10 + |d| orders by road preference first, then by |d|; a
    # lane containing the centre only past its end ranks after every road (ranks 4 … 7).
    length = bank.lane_len[map_id, safe]
    rank = jnp.asarray(_WINDOW_RANK, jnp.float32)[:, None] + jnp.where(
        s <= length, 0.0, float(len(ROUTE_WINDOW))
    )
    contain_score = jnp.where(contains, 10.0 * rank + jnp.abs(d), jnp.inf).ravel()
    near_score = jnp.where(same, dist, jnp.inf).ravel()
    best_contain, best_near = jnp.argmin(contain_score), jnp.argmin(near_score)
    found_contain = jnp.isfinite(contain_score[best_contain])
    found_near = jnp.isfinite(near_score[best_near])
    pick = jnp.where(found_contain, best_contain, best_near)
    found = found_contain | found_near
    step = offsets[pick // lanes.shape[1]]
    new_idx = jnp.where(found_contain & (step > 0), route_idx + step, route_idx)
    s_route, d_route = route_frenet(bank, map_id, new_idx, xy)
    return RouteLocation(
        route_idx=new_idx,
        lane=jnp.where(found, lanes.ravel()[pick], -1).astype(jnp.int32),
        s=jnp.where(found, s.ravel()[pick], 0.0),
        d=jnp.where(found, d.ravel()[pick], 0.0),
        on_lane=found_contain,
        s_route=s_route,
        d_route=d_route,
    )


def initial_location(
    bank: MapBank, map_id: jax.typing.ArrayLike, xy: jax.Array, heading: jax.Array
) -> RouteLocation:
    """``localize`` at the start of an episode (``route_idx`` 0, the spawn road ``>``→``>>``).

    Args:
        bank: the map bank.
        map_id: () int, the map.
        xy: (2,) ego centre in m.
        heading: () ego heading in rad.
    """
    return localize(bank, map_id, jnp.int32(0), xy, heading)


CHAIN_LANES = 3  # a lane and the next two lanes of its route


def route_chain(
    bank: MapBank, m: jax.Array, lane: jax.Array, dest: jax.Array | int = 0
) -> tuple[jax.Array, jax.Array]:
    """The route chain from ``lane`` to destination class ``dest`` (0: the ego's): ``lane`` and
    the next ``CHAIN_LANES - 1`` lanes of that route (``bank.route_next``).

    Returns:
        ``(lanes, starts)``: (CHAIN_LANES,) int32 lane ids (−1 past the route's end) and their
        starts in m along the chain from ``lane``'s start.
    """
    lanes = [lane]
    for _ in range(CHAIN_LANES - 1):
        prev = lanes[-1]
        lanes.append(jnp.where(prev >= 0, bank.route_next[m, dest, jnp.maximum(prev, 0)], -1))
    lanes = jnp.stack(lanes).astype(jnp.int32)
    length = jnp.where(lanes >= 0, bank.lane_len[m, jnp.maximum(lanes, 0)], 0.0)
    starts = jnp.concatenate([jnp.zeros(1), jnp.cumsum(length)[:-1]])
    return lanes, starts


def chain_pose(
    bank: MapBank, m: jax.Array, lanes: jax.Array, starts: jax.Array, u: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The centre line of a ``route_chain`` at arc lengths ``u`` (W,) m from its start; past
    its last lane the last lane is extrapolated.

    Returns:
        ``(xy, heading, radius, curvature)``: world points (W, 2) m, headings (W,) rad, curve
        radii (W,) m (FAR_M on straights) and signed curvatures (W,) 1/m (positive to the left).
    """
    last = jnp.sum(lanes >= 0) - 1
    k = jnp.minimum(jnp.sum(u[:, None] >= starts[None, 1:], axis=1), last)
    lane = jnp.maximum(lanes[k], 0)
    kind, geom = bank.lane_kind[m, lane], bank.lane_geom[m, lane]
    xy, heading = pose_xp(jnp, kind, geom, u - starts[k], jnp.zeros_like(u))
    arc = kind == LANE_ARC
    radius = jnp.where(arc, geom[:, 2], FAR_M)
    curvature = jnp.where(arc, geom[:, 4] / jnp.where(arc, geom[:, 2], 1.0), 0.0)
    return xy, heading, radius, curvature
