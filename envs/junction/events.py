"""Episode events of the ego on the lane graph: leaving the road, arrival and the time limit.

MetaDrive 0.2.4 / ASAP-RL's rules (``reference/scenarios.md`` §1.6, §3.5), for one environment:

* **Out of road** (ASAP-RL's ``_is_out_of_road``) is any of
  1. ``touches_line``: an edge of the ego footprint meets a CONTINUOUS or SIDE line body
     (MetaDrive's ``on_yellow_continuous_line``/``on_white_continuous_line``; BROKEN bodies do not
     count). A line is the curve ``d = +w/2`` (left, side 0) or ``d = −w/2`` (right, side 1) of a
     lane for ``0 ≤ s ≤ len``, where ``bank.lane_line_body`` is set: a segment on a straight lane,
     an arc of radius ``r − δ·d`` on an arc. The test is exact (segment–segment and
     segment–circle intersection of the 4 footprint edges, the hit's arc length within the
     line), plus a corner within ``LINE_TOUCH_TOL_M`` of a line. A corner-sign test in lane
     coordinates would miss a straight edge whose middle cuts into an arc line from the convex
     side while both its ends stay outside, by up to the sagitta ``ρ − sqrt(ρ² − (c/2)²)`` of the
     edge length c: for the 4.51-m long edge 0.26 m at ρ = 10 m, 0.31 m on the 8.3-m inner curb
     of an X right turn (lane radius 10 m, w = 3.4 m) and 0.77 m on the 3.7-m inner curb of a
     roundabout entry's rightmost lane, hence the exact test. Lines are culled to the
     ``NUM_LINE_CANDIDATES`` = 24 lanes whose prohibited lines are nearest the footprint centre
     (exact point–segment / point–arc distance, over all lanes of the map): a line the footprint
     touches is within its half-diagonal (2.43 m) of the centre, and around every lane of 30
     generated maps of each scenario at most 3 lanes have such a line that close (the test
     checks the culled result against all lanes), so 24 is a wide margin.
     MetaDrive's ``crash_sidewalk`` (the footprint inside the sidewalk beyond a SIDE line) needs
     the footprint to cross that line first, so it is covered by this test.
  2. ``off_lane``: the centre is on no lane surface of the map whose heading is within ±90° of
     the ego's (``route.lane_surface`` over every valid lane).
  3. ``out_of_route``: ``d_route < 0`` or ``d_route > n·w`` on the current route road.
* **Arrival** (``arrive_destination``): the centre projected on ``bank.final_lane`` (the final
  road's rightmost lane) has ``len − 5 < s < len + 5`` and ``−w/2 ≤ d ≤ (n − 0.5)·w`` (``d``
  positive to the left, where the road's other lanes lie: lane 0 is at ``d = (n − 1)·w``).
* **Time limit**: ``ceil(navi_distance / 4 m/s / dt)`` steps.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from envs.geometry import box_corners
from envs.junction.route import RouteLocation, lane_surface
from envs.lanegraph.bank import MapBank
from envs.lanegraph.geometry import (
    LANE_ARC,
    LANE_PAD,
    LINE_CONTINUOUS,
    LINE_SIDE,
    heading_xp,
    pose_xp,
    project_xp,
)
from envs.neighbours import FAR_M

LINE_TOUCH_TOL_M = 0.05  # a footprint corner this close to a prohibited line touches it, m
NUM_LINE_CANDIDATES = 24  # lanes whose lines are tested exactly against the footprint
ARRIVAL_MARGIN_M = 5.0  # MetaDrive's arrival window around the final road's end, m
TIME_LIMIT_SPEED_MPS = 4.0  # ASAP-RL's time limit: navi_distance at this speed, m/s


def _prohibited_lines(bank: MapBank, map_id: jax.typing.ArrayLike) -> jax.Array:
    """(L, 2) bool, lane sides with a CONTINUOUS or SIDE line body (left, right)."""
    lines = bank.lane_lines[map_id]
    return bank.lane_line_body[map_id] & ((lines == LINE_CONTINUOUS) | (lines == LINE_SIDE))


def _line_distance(
    kind: jax.Array,
    geom: jax.Array,
    length: jax.Array,
    line_d: jax.Array,
    point: jax.Array,
) -> jax.Array:
    """(L, 2) exact distance in m from ``point`` (2,) to each lane side's line curve.

    ``kind`` (L,), ``geom`` (L, 6), ``length`` (L,), ``line_d`` (L, 2) the sides' offsets in m. The
    nearest point of a segment or of an arc under 180° is the perpendicular (radial) foot when it
    lies within the line, else an end point.
    """
    s, d = project_xp(jnp, kind, geom, point)
    ends_s = jnp.stack([jnp.zeros_like(length), length], axis=-1)  # (L, 2 ends)
    ends, _ = pose_xp(
        jnp, kind[:, None, None], geom[:, None, None, :], ends_s[:, None, :], line_d[:, :, None]
    )  # (L, 2 sides, 2 ends, 2)
    end_dist = jnp.min(jnp.linalg.norm(ends - point, axis=-1), axis=-1)
    within = ((s >= 0.0) & (s <= length))[:, None]
    return jnp.where(within, jnp.abs(d[:, None] - line_d), end_dist)


def _edges_touch(
    kind: jax.Array,
    geom: jax.Array,
    length: jax.Array,
    line_d: jax.Array,
    corners: jax.Array,
) -> jax.Array:
    """(K, 2) bool, a footprint edge meets the line ``d = line_d`` (K, 2) of each of K lanes.

    ``kind`` (K,), ``geom`` (K, 6), ``length`` (K,) in m; ``corners`` (4, 2) in m, in order
    around the box (edges i → i + 1).
    """
    p = corners  # (4, 2) edge starts
    e = jnp.roll(corners, -1, axis=0) - p  # (4, 2) edge vectors
    kind_, geom_ = kind[:, None, None], geom[:, None, None, :]
    length_, line_ = length[:, None, None], line_d[:, :, None]  # (K, 1, 1), (K, 2, 1)
    sp, dp = project_xp(jnp, kind_, geom_, p)  # (K, 1, 4)
    sq, dq = project_xp(jnp, kind_, geom_, p + e)
    fp, fq = dp - line_, dq - line_  # (K, 2, 4)

    # Straight lanes: (s, d) is an affine frame, so an edge crosses d = line_d where its ends'
    # offsets change sign; the crossing's s must lie within the line.
    moving = fp != fq
    t = fp / jnp.where(moving, fp - fq, 1.0)
    s_cross = sp + t * (sq - sp)
    straight_hit = (fp * fq <= 0.0) & moving & (s_cross >= 0.0) & (s_cross <= length_)

    # Arcs: |p + t·e − c| = ρ with ρ = r − δ·line_d for 0 ≤ t ≤ 1, the hit within the line.
    arc = kind_ == LANE_ARC
    centre = geom[:, None, None, :2]
    radius = jnp.where(kind == LANE_ARC, geom[:, 2], 1.0)
    rho = radius[:, None, None] - geom[:, None, None, 4] * line_  # (K, 2, 1)
    f = p - centre  # (K, 1, 4, 2)
    a = jnp.sum(e * e, axis=-1)  # (4,)
    b = 2.0 * jnp.sum(f * e, axis=-1)  # (K, 1, 4)
    c = jnp.sum(f * f, axis=-1) - rho**2  # (K, 2, 4)
    disc = b * b - 4.0 * a * c
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    arc_hit = jnp.zeros(fp.shape, bool)
    for sign in (-1.0, 1.0):
        t_hit = (-b + sign * root) / (2.0 * a)  # (K, 2, 4)
        hit_xy = p + t_hit[..., None] * e  # (K, 2, 4, 2)
        s_hit, _ = project_xp(jnp, kind_, geom_, hit_xy)
        arc_hit = arc_hit | (
            (disc >= 0.0) & (t_hit >= 0.0) & (t_hit <= 1.0) & (s_hit >= 0.0) & (s_hit <= length_)
        )

    edge_hit = jnp.where(arc, arc_hit, straight_hit)
    corner_near = (jnp.abs(fp) <= LINE_TOUCH_TOL_M) & (sp >= 0.0) & (sp <= length_)
    return jnp.any(edge_hit | corner_near, axis=-1)


def touches_line(
    bank: MapBank,
    map_id: jax.typing.ArrayLike,
    corners: jax.Array,
    num_candidates: int | None = NUM_LINE_CANDIDATES,
) -> jax.Array:
    """() bool, an edge of the footprint meets a CONTINUOUS or SIDE line body of the map.

    Args:
        bank: the map bank (un-batched under ``vmap``).
        map_id: () int, the map.
        corners: (4, 2) footprint corners in m, in order around the box (``box_corners``).
        num_candidates: static number of lanes tested exactly, those whose prohibited lines are
            nearest the footprint centre; None tests every lane of the map.
    """
    kind, geom = bank.lane_kind[map_id], bank.lane_geom[map_id]
    length, width = bank.lane_len[map_id], bank.lane_width[map_id]
    line_d = jnp.stack([0.5 * width, -0.5 * width], axis=-1)  # (L, 2) left, right
    prohibited = _prohibited_lines(bank, map_id)
    num_lanes = kind.shape[0]
    if num_candidates is None or num_candidates >= num_lanes:
        lanes = jnp.arange(num_lanes)
    else:
        centre = jnp.mean(corners, axis=0)
        dist = jnp.where(prohibited, _line_distance(kind, geom, length, line_d, centre), jnp.inf)
        _, lanes = jax.lax.top_k(-jnp.min(dist, axis=-1), num_candidates)
    hits = _edges_touch(kind[lanes], geom[lanes], length[lanes], line_d[lanes], corners)
    return jnp.any(hits & prohibited[lanes])


def centred_touch_s(
    bank: MapBank, length_m: float, width_m: float, spacing_m: float = 0.5
) -> jax.Array:
    """Where a car driving a lane's centre line would touch a prohibited line.

    A ``length_m`` × ``width_m`` footprint is centred on each lane's centre line, aligned with
    it, every ``spacing_m`` along ``0 ≤ s ≤ len``, and tested with ``touches_line`` against every
    line of the map. On the default banks it finds one kind of lane: a roundabout ring's outer
    lane that passes the start of an arm's yellow centre line (4 lanes on each of roundabout
    maps 0–3, the ring arcs between an exit and the next entry; none on map 4 or at the
    intersection). A tight arc
    whose inner curb the footprint's straight side cuts (the sagitta, module docstring) would
    be found too; no lane of those banks is that tight for the ego.

    Args:
        bank: the map bank.
        length_m, width_m: the footprint, m.
        spacing_m: sample spacing along each lane, m.

    Returns:
        (M, L, 2) float32, the first and the last sampled ``s`` (m) at which the footprint
        touches a line; ``(FAR_M, −FAR_M)`` where it never does and for padding lanes.
    """
    num = math.ceil(float(jnp.max(bank.lane_len)) / spacing_m) + 1
    offsets = jnp.arange(num, dtype=jnp.float32) * spacing_m
    size = jnp.asarray(length_m, jnp.float32), jnp.asarray(width_m, jnp.float32)

    def one_lane(m, lane):
        kind, geom = bank.lane_kind[m, lane], bank.lane_geom[m, lane]
        s = jnp.minimum(offsets, bank.lane_len[m, lane])
        xy, _ = pose_xp(jnp, kind, geom, s, jnp.zeros_like(s))
        heading = heading_xp(jnp, kind, geom, s)
        corners = box_corners(xy[:, 0], xy[:, 1], heading, *size)  # (S, 4, 2)
        touch = jax.vmap(lambda c: touches_line(bank, m, c))(corners)
        touch = touch & (kind != LANE_PAD)
        return jnp.stack(
            [jnp.min(jnp.where(touch, s, FAR_M)), jnp.max(jnp.where(touch, s, -FAR_M))]
        )

    lanes = jnp.arange(bank.lane_kind.shape[1])
    per_map = lambda m: jax.lax.map(lambda lane: one_lane(m, lane), lanes)
    return jax.jit(lambda: jax.lax.map(per_map, jnp.arange(bank.lane_kind.shape[0])))()


def off_lane(
    bank: MapBank, map_id: jax.typing.ArrayLike, xy: jax.Array, heading: jax.Array
) -> jax.Array:
    """() bool, the centre ``xy`` (2,) m is on no same-direction lane surface of the map.

    Every valid lane counts (``route.lane_surface``: ``|d| ≤ w/2 + 0.6``, ``−4 ≤ s < len + 4``,
    lane heading within ±90° of ``heading`` (rad)).
    """
    _, _, contains, _, _ = lane_surface(
        bank.lane_kind[map_id],
        bank.lane_geom[map_id],
        bank.lane_len[map_id],
        bank.lane_width[map_id],
        xy,
        heading,
    )
    return ~jnp.any(contains)


def out_of_route(bank: MapBank, map_id: jax.typing.ArrayLike, loc: RouteLocation) -> jax.Array:
    """() bool, ``loc.d_route`` is outside ``[0, n·w]`` on route road ``loc.route_idx``."""
    road = bank.ego_route[map_id, loc.route_idx]
    width = bank.lane_width[map_id, bank.road_lanes[map_id, road, 0]]
    return (loc.d_route < 0.0) | (loc.d_route > bank.road_n[map_id, road] * width)


def out_of_road(
    bank: MapBank,
    map_id: jax.typing.ArrayLike,
    loc: RouteLocation,
    corners: jax.Array,
    heading: jax.Array,
) -> dict[str, jax.Array]:
    """ASAP-RL's out-of-road test of the ego (module docstring).

    Args:
        bank: the map bank (un-batched under ``vmap``).
        map_id: () int, the map.
        loc: the ego's ``RouteLocation`` at this pose (``localize``).
        corners: (4, 2) ego footprint corners in m, in order around the box (``box_corners``);
            their mean is the centre.
        heading: () ego heading in rad.

    Returns:
        ``{"touches_line", "off_lane", "out_of_route", "out_of_road"}``, each a () bool;
        ``out_of_road`` is any of the other three.
    """
    touches = touches_line(bank, map_id, corners)
    off = off_lane(bank, map_id, jnp.mean(corners, axis=0), heading)
    outside = out_of_route(bank, map_id, loc)
    return {
        "touches_line": touches,
        "off_lane": off,
        "out_of_route": outside,
        "out_of_road": touches | off | outside,
    }


def arrived(bank: MapBank, map_id: jax.typing.ArrayLike, xy: jax.Array) -> jax.Array:
    """() bool, the centre ``xy`` (2,) m is within 5 m of the final road's end, across the road.

    Projected on ``bank.final_lane`` (the final road's rightmost lane): ``len − 5 < s < len + 5``
    and ``−w/2 ≤ d ≤ (n − 0.5)·w``.
    """
    lane = bank.final_lane[map_id]
    s, d = project_xp(jnp, bank.lane_kind[map_id, lane], bank.lane_geom[map_id, lane], xy)
    length, width = bank.lane_len[map_id, lane], bank.lane_width[map_id, lane]
    n = bank.road_n[map_id, bank.lane_road[map_id, lane]]
    along = (s > length - ARRIVAL_MARGIN_M) & (s < length + ARRIVAL_MARGIN_M)
    return along & (d >= -0.5 * width) & (d <= (n - 0.5) * width)


def time_limit_steps(
    bank: MapBank,
    map_id: jax.typing.ArrayLike,
    dt: float,
    speed_mps: float = TIME_LIMIT_SPEED_MPS,
) -> jax.Array:
    """() int32 steps allowed: ``ceil(route_length / speed_mps / dt)``.

    Args:
        bank: the map bank.
        map_id: () int, the map.
        dt: step length in s.
        speed_mps: the speed the route length is driven at, m/s (ASAP-RL: 4).
    """
    return jnp.ceil(bank.route_length[map_id] / speed_mps / dt).astype(jnp.int32)
