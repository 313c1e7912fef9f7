"""Rule-based traffic: IDM car following, MOBIL lane changes, per-lane neighbour search.

All models are pure functions. ``idm_acceleration`` and ``mobil_accepts`` work on one vehicle (or
broadcast over any batch shape). The neighbour search sorts the scene once by longitudinal
position and links each lane's occupants (``lane_links``), so the leader and follower of every
vehicle in any lane are gathers (``neighbours``): no Python loop over vehicles and no pairwise
table.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import road as road_lib
from envs.highway.config import VEHICLE_TYPE_PROBS, VEHICLE_TYPES, EnvParams, HighwayConfig
from envs.highway.state import Traffic
from envs.road import Road

_FAR = 1e4  # m, stands for "no vehicle": beyond any road length


def idm_acceleration(
    speed: jax.Array,
    desired_speed: jax.Array,
    gap: jax.Array,
    approach_rate: jax.Array,
    *,
    accel_max: jax.Array,
    decel_comfort: jax.Array,
    min_gap: jax.Array,
    time_headway: jax.Array,
    delta: jax.Array,
) -> jax.Array:
    """Intelligent Driver Model acceleration (Treiber, Hennecke and Helbing, 2000).

    ``a = a_max [1 - (v / v0)^δ - (s* / s)^2]`` with the desired gap
    ``s* = s0 + max(0, v T + v Δv / (2 sqrt(a_max b)))``.

    Gaps are bumper to bumper, as in Treiber's formulation. highway-env measures the gap centre
    to centre and compares it with a 10 m "distance wanted" plus ``v T`` for its 5 m cars; the
    two agree at standstill (5 m jam distance = 10 m centre to centre minus one 5 m length) but
    not in motion, where highway-env's interaction term ``(s*/s)²`` is evaluated on a longer
    ``s`` and a longer ``s*``, and not for other body lengths.

    Args:
        speed: v, m/s.
        desired_speed: v0, m/s (values below 0.1 m/s are treated as 0.1).
        gap: s, bumper-to-bumper distance to the leader in m; ``inf`` (or anything beyond 10 km)
            for a free road.
        approach_rate: Δv = v - v_leader, m/s (positive when closing in).
        accel_max: a, maximum (comfortable) acceleration, m/s².
        decel_comfort: b, comfortable deceleration (positive), m/s².
        min_gap: s0, jam distance, m.
        time_headway: T, s.
        delta: δ, acceleration exponent.

    Returns:
        Acceleration in m/s² (not clipped; strongly negative when the gap is tiny).
    """
    v0 = jnp.maximum(desired_speed, 0.1)
    free = 1.0 - (jnp.maximum(speed, 0.0) / v0) ** delta
    s_star = min_gap + jnp.maximum(
        0.0,
        speed * time_headway + speed * approach_rate / (2.0 * jnp.sqrt(accel_max * decel_comfort)),
    )
    has_leader = gap < _FAR
    safe_gap = jnp.maximum(jnp.where(has_leader, gap, 1.0), 0.01)
    interaction = jnp.where(has_leader, (s_star / safe_gap) ** 2, 0.0)
    return accel_max * (free - interaction)


def mobil_accepts(
    accel_self_new: jax.Array,
    accel_self_old: jax.Array,
    accel_new_follower_new: jax.Array,
    accel_new_follower_old: jax.Array,
    accel_old_follower_new: jax.Array,
    accel_old_follower_old: jax.Array,
    *,
    politeness: jax.Array,
    gain_threshold: jax.Array,
    safe_braking: jax.Array,
) -> jax.Array:
    """MOBIL lane-change decision (Kesting, Treiber and Helbing, 2007), symmetric rule.

    Safety: the new follower's acceleration after the change must be ≥ ``-safe_braking``.
    Incentive: ``a_self' - a_self + p [(a_nf' - a_nf) + (a_of' - a_of)] > gain_threshold``,
    strictly (highway-env accepts a gain equal to the threshold; with continuous accelerations
    the two differ only on a set of measure zero).
    Primes are accelerations after the change; ``nf`` is the follower in the target lane and
    ``of`` the follower in the current lane. All accelerations in m/s².

    Returns:
        Bool, the lane change is accepted.
    """
    safe = accel_new_follower_new >= -safe_braking
    gain = (accel_self_new - accel_self_old) + politeness * (
        (accel_new_follower_new - accel_new_follower_old)
        + (accel_old_follower_new - accel_old_follower_old)
    )
    return safe & (gain > gain_threshold)


class Neighbours(NamedTuple):
    """Nearest vehicle ahead and behind each vehicle, in one lane per vehicle.

    Attributes:
        leader: (M,) int32 index of the leader, or -1.
        leader_gap: (M,) bumper gap to the leader in m (``_FAR`` without one).
        follower: (M,) int32 index of the follower, or -1.
        follower_gap: (M,) bumper gap to the follower in m (``_FAR`` without one).
    """

    leader: jax.Array
    leader_gap: jax.Array
    follower: jax.Array
    follower_gap: jax.Array


class LaneLinks(NamedTuple):
    """Per-lane "next occupant" links over the vehicles sorted by longitudinal position.

    With the order fixed once per step, the leader of any vehicle in any lane is one gather away:
    O(M L) work after one O(M log M) sort, instead of an O(M² L) pairwise table.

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
    m = s.shape[0]
    order = jnp.argsort(jnp.where(present, s, jnp.inf), stable=True).astype(jnp.int32)
    rank = jnp.zeros((m,), jnp.int32).at[order].set(jnp.arange(m, dtype=jnp.int32))
    return order, rank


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
        return jnp.where(j >= 0, sign * (s[jj] - s) - 0.5 * (length + length[jj]), _FAR)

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


def _idm(params: EnvParams, speed, desired, gap, approach):
    return idm_acceleration(
        speed,
        desired,
        gap,
        approach,
        accel_max=params.idm_accel_max,
        decel_comfort=params.idm_decel_comfort,
        min_gap=params.idm_min_gap,
        time_headway=params.idm_time_headway,
        delta=params.idm_delta,
    )


def _wrap(angle: jax.Array) -> jax.Array:
    """``angle`` in [-π, π) without trigonometric calls."""
    return angle - 2.0 * jnp.pi * jnp.floor((angle + jnp.pi) / (2.0 * jnp.pi))


def _gather(values: jax.Array, index: jax.Array, fill: float) -> jax.Array:
    return jnp.where(index >= 0, values[jnp.maximum(index, 0)], fill)


def step_traffic(
    config: HighwayConfig,
    params: EnvParams,
    road: Road,
    lane_speeds: jax.Array,
    traffic: Traffic,
    ego_s: jax.Array,
    ego_d: jax.Array,
    ego_speed: jax.Array,
    ego_length: float,
    ego_width: float,
) -> Traffic:
    """Advance all traffic vehicles by one step of ``config.dt``.

    The ego takes part as an obstacle (a leader or follower other vehicles react to; its own
    motion is not computed here). Vehicles drive at their lane's target speed with IDM behind the
    nearer leader of the lane they are in and the lane they change into, decide lane changes by
    MOBIL every ``mobil_period`` (desynchronised timers) and change lanes along a path in space:
    the middle of the rear bumper approaches the new lane centre with the distance constant
    ``max(speed x lane_change_time, lane_change_min_length_m)``, the heading is the path's slope
    (at most ``lane_change_max_heading_rad`` off the lane, and at most
    ``lane_change_max_lateral_speed`` sideways) and turns by at most ``lane_change_max_curvature``
    per metre travelled. Lateral motion is proportional to the distance travelled, so a vehicle
    that brakes mid change slows sideways too and a stopped one stands still; a body pivots about
    its rear, so with the distance constant at least the body length it never crosses a road
    edge. Vehicles that leave the road become invalid.

    Returns:
        The new ``Traffic``.
    """
    n = traffic.s.shape[0]
    max_lanes = config.max_lanes
    # The scene is the traffic plus the ego as entry n.
    s = jnp.append(traffic.s, ego_s)
    d = jnp.append(traffic.d, ego_d)
    v = jnp.append(traffic.speed, ego_speed)
    length = jnp.append(traffic.length, ego_length)
    width = jnp.append(traffic.width, ego_width)
    present = jnp.append(traffic.valid, True)
    lane = jnp.append(traffic.lane, road_lib.lane_index(road, ego_d))
    desired = jnp.append(lane_speeds[traffic.lane], ego_speed)  # the ego "desires" its speed
    rel_heading = _wrap(traffic.heading - road_lib.heading_at(road, traffic.s))
    sin_rel, cos_rel = jnp.sin(rel_heading), jnp.cos(rel_heading)
    half_extent = 0.5 * (traffic.width * cos_rel + traffic.length * jnp.abs(sin_rel))
    # The ego's body is taken as aligned with the lane.
    half_extent = jnp.append(half_extent, 0.5 * ego_width)

    order, rank = sort_by_position(s, present)
    occupied = lane_occupancy(road, d, width, lane, max_lanes, half_extent=half_extent)
    occupied = occupied & present[:, None]
    links = lane_links(order, rank, occupied)
    in_lane = neighbours(links, s, length, lane)
    own = nearer_leader(in_lane, neighbours(links, s, length, road_lib.lane_index(road, d)))

    def idm_behind(j, gap, speed, desired_speed):
        return _idm(params, speed, desired_speed, gap, speed - _gather(v, j, 0.0))

    accel_old = idm_behind(own.leader, own.leader_gap, v, desired)[:n]

    # The lateral reference point is the middle of the rear bumper: a turning body pivots about
    # its rear, so the rear never swings out of the lane being left.
    d_rear = traffic.d - 0.5 * traffic.length * sin_rel

    # MOBIL towards the left (+1) and right (-1) lanes.
    settled = (jnp.abs(d_rear - road_lib.lane_center(road, traffic.lane)) < 0.2) & (
        jnp.abs(rel_heading) < 0.02
    )
    decide = traffic.valid & settled & (traffic.decision_timer <= 0.0) & (traffic.speed > 1.0)
    of, of_gap = in_lane.follower[:n], in_lane.follower_gap[:n]
    own_lead, own_gap = in_lane.leader[:n], in_lane.leader_gap[:n]
    v_of, des_of = _gather(v, of, 0.0), _gather(desired, of, 1.0)
    # Old follower: behind this vehicle now, behind this vehicle's leader after the change.
    a_of_old = _idm(params, v_of, des_of, of_gap, v_of - traffic.speed)
    gap_of_new = jnp.where(own_lead >= 0, of_gap + own_gap + traffic.length, 2 * _FAR)
    a_of_new = idm_behind(own_lead, gap_of_new, v_of, des_of)

    def candidate(offset: int):
        target = traffic.lane + offset
        possible = (target >= 0) & (target < road.num_lanes)
        target = jnp.clip(target, 0, max_lanes - 1)
        nb = neighbours(links, s, length, jnp.append(target, 0))
        lead, lead_gap = nb.leader[:n], nb.leader_gap[:n]
        nf, nf_gap = nb.follower[:n], nb.follower_gap[:n]
        a_new = idm_behind(lead, lead_gap, traffic.speed, lane_speeds[target])
        # New follower: behind the new leader now, behind this vehicle after the change.
        v_nf, des_nf = _gather(v, nf, 0.0), _gather(desired, nf, 1.0)
        gap_nf_old = jnp.where(lead >= 0, nf_gap + lead_gap + traffic.length, 2 * _FAR)
        a_nf_old = idm_behind(lead, gap_nf_old, v_nf, des_nf)
        a_nf_new = _idm(params, v_nf, des_nf, nf_gap, v_nf - traffic.speed)
        has_nf, has_of = nf >= 0, of >= 0
        accept = mobil_accepts(
            a_new,
            accel_old,
            jnp.where(has_nf, a_nf_new, 0.0),
            jnp.where(has_nf, a_nf_old, 0.0),
            jnp.where(has_of, a_of_new, 0.0),
            jnp.where(has_of, a_of_old, 0.0),
            politeness=params.mobil_politeness,
            gain_threshold=params.mobil_gain_threshold,
            safe_braking=params.mobil_safe_braking,
        )
        # Never merge into a gap shorter than half the jam distance.
        room = (lead_gap > 0.5 * params.idm_min_gap) & (nf_gap > 0.5 * params.idm_min_gap)
        return possible & accept & room & decide, a_new - accel_old, target

    go_left, gain_left, left = candidate(+1)
    go_right, gain_right, right = candidate(-1)
    take_left = go_left & (~go_right | (gain_left >= gain_right))
    changes = go_left | go_right
    new_lane = jnp.where(take_left, left, jnp.where(go_right, right, traffic.lane))

    # Two vehicles changing into the same lane next to each other: only the lower index goes.
    into = jnp.append(changes, False)[:, None] & (
        jnp.append(new_lane, -1)[:, None] == jnp.arange(max_lanes)[None, :]
    )
    rivals = neighbours(lane_links(order, rank, into), s, length, jnp.append(new_lane, 0))
    blocked = jnp.zeros((n,), bool)
    for j, gap in ((rivals.leader, rivals.leader_gap), (rivals.follower, rivals.follower_gap)):
        j, gap = j[:n], gap[:n]
        blocked |= (j >= 0) & (j < jnp.arange(n)) & (gap < params.idm_min_gap)
    changes = changes & ~blocked
    new_lane = jnp.where(changes, new_lane, traffic.lane)
    period_over = traffic.decision_timer <= 0.0
    timer = traffic.decision_timer + jnp.where(period_over, params.mobil_period, 0.0) - config.dt

    # Longitudinal motion.
    accel = jnp.clip(accel_old, -params.idm_decel_max, params.idm_accel_max)
    speed = jnp.clip(traffic.speed + accel * config.dt, 0.0, params.traffic_max_speed)
    new_s = traffic.s + 0.5 * (traffic.speed + speed) * config.dt

    # Lateral motion along a path in space: the rear approaches the new lane centre with a
    # distance constant, the heading follows the path's slope, turning by at most
    # ``lane_change_max_curvature`` per metre travelled; a stopped vehicle does not move sideways.
    travelled = new_s - traffic.s
    length_scale = jnp.maximum(
        traffic.speed * params.lane_change_time, params.lane_change_min_length_m
    )
    max_slope = jnp.minimum(
        jnp.tan(params.lane_change_max_heading_rad),
        params.lane_change_max_lateral_speed / jnp.maximum(speed, 1e-3),
    )
    error = road_lib.lane_center(road, new_lane) - d_rear
    wanted = jnp.arctan(jnp.clip(error / length_scale, -max_slope, max_slope))
    max_turn = params.lane_change_max_curvature * travelled
    new_rel_heading = rel_heading + jnp.clip(wanted - rel_heading, -max_turn, max_turn)
    new_sin, new_cos = jnp.sin(new_rel_heading), jnp.cos(new_rel_heading)
    new_d_rear = d_rear + new_sin / new_cos * travelled
    new_d = new_d_rear + 0.5 * traffic.length * new_sin
    valid = traffic.valid & (new_s - 0.5 * traffic.length < road.length)
    xy = road_lib.to_world(road, new_s, new_d)
    heading = road_lib.heading_at(road, new_s) + new_rel_heading
    return traffic.replace(
        s=new_s,
        d=new_d,
        x=xy[:, 0],
        y=xy[:, 1],
        heading=heading,
        speed=speed,
        accel=accel,
        target_speed=lane_speeds[new_lane],
        lane=new_lane,
        decision_timer=timer,
        valid=valid,
    )


def spawn_spacing(
    occupied: jax.Array,
    slot_s: jax.Array,
    length: jax.Array,
    lane_speed: jax.Array,
    *,
    min_gap: jax.Array,
    time_headway: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Positions and speeds of spawned vehicles that respect IDM's jam distance and headway.

    Along each lane, a vehicle whose bumper gap to the one ahead would be shorter than
    ``min_gap`` moves forward just enough (the shift carries down the platoon: a segmented
    running maximum, no loop). Each vehicle then starts at the IDM equilibrium speed of its gap,
    ``(gap - min_gap) / time_headway``, capped by its lane speed and by the speed of every
    vehicle ahead of it, so no vehicle needs to brake hard on its first step.

    Args:
        occupied: (L, K) bool, slot k of lane l holds a vehicle.
        slot_s: (L, K) slot positions in m, increasing along K.
        length: (L, K) body lengths in m (any value where not occupied).
        lane_speed: (L, 1) or (L, K) target speeds in m/s.
        min_gap: IDM jam distance s0 in m.
        time_headway: IDM time headway T in s.

    Returns:
        ``(s, speed)``, each (L, K) (meaningful where ``occupied``).
    """
    num_slots = occupied.shape[1]
    idx = jnp.arange(num_slots, dtype=jnp.int32)
    last = jax.lax.cummax(jnp.where(occupied, idx, -1), axis=1)
    prev = jnp.concatenate([jnp.full_like(last[:, :1], -1), last[:, :-1]], axis=1)
    prev_len = jnp.take_along_axis(length, jnp.maximum(prev, 0), axis=1)
    spacing = jnp.where(occupied & (prev >= 0), 0.5 * (length + prev_len) + min_gap, 0.0)
    total = jnp.cumsum(spacing, axis=1)
    # s_i = max(slot_i, s_prev + spacing_i), unrolled: G_i + max_{j <= i} (slot_j - G_j).
    s = jax.lax.cummax(jnp.where(occupied, slot_s - total, -jnp.inf), axis=1) + total
    s = jnp.where(occupied, s, slot_s)
    first = jax.lax.cummin(jnp.where(occupied, idx, num_slots), axis=1, reverse=True)
    nxt = jnp.concatenate([first[:, 1:], jnp.full_like(first[:, :1], num_slots)], axis=1)
    has_next = nxt < num_slots
    nxt = jnp.minimum(nxt, num_slots - 1)
    gap = (
        jnp.take_along_axis(s, nxt, axis=1)
        - s
        - 0.5 * (length + jnp.take_along_axis(length, nxt, axis=1))
    )
    headway = jnp.maximum(time_headway, 1e-3)
    equilibrium = jnp.where(has_next, (gap - min_gap) / headway, jnp.inf)
    speed = jnp.clip(equilibrium, 0.0, jnp.broadcast_to(lane_speed, s.shape))
    speed = jax.lax.cummin(jnp.where(occupied, speed, jnp.inf), axis=1, reverse=True)
    return s, jnp.where(occupied, speed, 0.0)


def spawn_traffic(
    key: jax.Array,
    config: HighwayConfig,
    params: EnvParams,
    road: Road,
    lane_speeds: jax.Array,
    ego_s: jax.Array,
    ego_lane: jax.Array,
) -> Traffic:
    """Spawn vehicles on random slots of every lane, as the original's synchronous mode.

    Slots lie every ``slot_spacing_m`` from ``spawn_start_m`` to ``spawn_range_m`` on each lane;
    ``floor(slots x density)`` of them, drawn uniformly without replacement, get a vehicle of a
    random type. Slots that would overlap the ego are skipped. Vehicles closer than the IDM jam
    distance to the one ahead move forward, and every vehicle starts at the IDM equilibrium speed
    of its gap, at most its lane's target speed (``spawn_spacing``).

    Returns:
        ``Traffic`` with ``config.max_vehicles`` slots.
    """
    slot_key, type_key, timer_key = jax.random.split(key, 3)
    n = config.max_vehicles
    k = config.slots_per_lane
    max_lanes = config.max_lanes
    slot_s = config.spawn_start_m + config.slot_spacing_m * jnp.arange(k, dtype=jnp.float32)
    slot_lane = jnp.repeat(jnp.arange(max_lanes), k)
    slot_s = jnp.tile(slot_s, max_lanes)
    near_ego = (slot_lane == ego_lane) & (jnp.abs(slot_s - ego_s) < config.slot_spacing_m)
    usable = (slot_lane < road.num_lanes) & ~near_ego
    num_usable = road.num_lanes * k
    count = jnp.floor(num_usable.astype(jnp.float32) * config.traffic_density).astype(jnp.int32)
    count = jnp.minimum(count, jnp.sum(usable))
    score = jnp.where(usable, jax.random.uniform(slot_key, slot_s.shape), 2.0)
    take = min(n, slot_s.shape[0])
    _, chosen = jax.lax.top_k(-score, take)
    pad = n - take
    chosen = jnp.concatenate([chosen, jnp.zeros((pad,), chosen.dtype)])
    valid = jnp.arange(n) < count
    lane = slot_lane[chosen].astype(jnp.int32)
    sizes = jnp.asarray(VEHICLE_TYPES, jnp.float32)
    vtype = jax.random.choice(type_key, len(VEHICLE_TYPES), (n,), p=jnp.asarray(VEHICLE_TYPE_PROBS))
    length, width = sizes[vtype, 0], sizes[vtype, 1]
    # Per-slot grids (lane, slot) of the chosen vehicles; pads repeat slot 0 with valid False.
    occ = jnp.zeros(slot_s.shape, bool).at[chosen].max(valid).reshape(max_lanes, k)
    grid_len = jnp.zeros(slot_s.shape).at[chosen].max(jnp.where(valid, length, 0.0))
    grid_s, grid_v = spawn_spacing(
        occ,
        slot_s.reshape(max_lanes, k),
        grid_len.reshape(max_lanes, k),
        lane_speeds[:, None],
        min_gap=params.idm_min_gap,
        time_headway=params.idm_time_headway,
    )
    s = grid_s.reshape(-1)[chosen]
    speed = grid_v.reshape(-1)[chosen]
    d = road_lib.lane_center(road, lane)
    xy = road_lib.to_world(road, s, d)
    false = jnp.zeros((n,), bool)
    return Traffic(
        s=s,
        d=d,
        x=xy[:, 0],
        y=xy[:, 1],
        heading=road_lib.heading_at(road, s),
        speed=speed,
        accel=jnp.zeros((n,)),
        length=length,
        width=width,
        target_speed=lane_speeds[lane],
        lane=lane,
        # Desynchronised decision timers, as highway-env, so not every car decides at once.
        decision_timer=params.mobil_period * jax.random.uniform(timer_key, (n,)),
        valid=valid,
        seen_ahead=false,
        passed=false,
    )
