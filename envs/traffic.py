"""Rule-based traffic: IDM car following, MOBIL lane changes, per-lane neighbour search.

All models are pure functions. ``idm_acceleration`` and ``mobil_accepts`` work on one vehicle (or
broadcast over any batch shape); ``neighbours`` finds leaders and followers for all vehicles of one
scene at once with masked reductions over an (M, M) table, with no Python loop over vehicles.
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
    Incentive: ``a_self' - a_self + p [(a_nf' - a_nf) + (a_of' - a_of)] > gain_threshold``.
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
    """Nearest vehicle ahead and behind each vehicle in a set of lanes.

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


def neighbours(
    s: jax.Array, length: jax.Array, present: jax.Array, related: jax.Array
) -> Neighbours:
    """Leaders and followers among ``related`` vehicles, by longitudinal position.

    Args:
        s: (M,) longitudinal centre positions, m.
        length: (M,) body lengths, m.
        present: (M,) bool, vehicle exists.
        related: (M, M) bool, ``related[i, j]``: j is in a lane that i looks into.

    Returns:
        ``Neighbours`` for every i. Ties (equal s) are broken by index so that two vehicles side
        by side in one lane still see each other.
    """
    m = s.shape[0]
    idx = jnp.arange(m)
    ds = s[None, :] - s[:, None]  # (M, M) s_j - s_i
    mask = related & present[None, :] & (idx[None, :] != idx[:, None])
    ahead = (ds > 0) | ((ds == 0) & (idx[None, :] > idx[:, None]))
    half = 0.5 * (length[None, :] + length[:, None])
    ahead_dist = jnp.where(mask & ahead, ds, jnp.inf)
    behind_dist = jnp.where(mask & ~ahead, -ds, jnp.inf)
    leader = jnp.argmin(ahead_dist, axis=1)
    follower = jnp.argmin(behind_dist, axis=1)
    has_leader = jnp.isfinite(jnp.min(ahead_dist, axis=1))
    has_follower = jnp.isfinite(jnp.min(behind_dist, axis=1))
    leader_gap = jnp.where(
        has_leader, jnp.take_along_axis(ahead_dist - half, leader[:, None], 1)[:, 0], _FAR
    )
    follower_gap = jnp.where(
        has_follower, jnp.take_along_axis(behind_dist - half, follower[:, None], 1)[:, 0], _FAR
    )
    return Neighbours(
        leader=jnp.where(has_leader, leader, -1).astype(jnp.int32),
        leader_gap=leader_gap,
        follower=jnp.where(has_follower, follower, -1).astype(jnp.int32),
        follower_gap=follower_gap,
    )


def lane_occupancy(
    road: Road, d: jax.Array, width: jax.Array, lane: jax.Array, max_lanes: int
) -> jax.Array:
    """Lanes each vehicle occupies: those its body overlaps, plus the lane it changes into.

    Args:
        road: the road.
        d: (M,) lateral centre offsets, m.
        width: (M,) body widths, m.
        lane: (M,) int32 lanes the vehicles drive in or change into.
        max_lanes: static number of lane slots.

    Returns:
        (M, max_lanes) bool.
    """
    lanes = jnp.arange(max_lanes)
    lo = lanes * road.lane_width
    hi = lo + road.lane_width
    margin = 0.2  # m, a body that only grazes a lane line does not occupy the next lane
    touch = (d[:, None] + 0.5 * width[:, None] - margin > lo[None, :]) & (
        d[:, None] - 0.5 * width[:, None] + margin < hi[None, :]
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

    The ego takes part as an obstacle (a leader or follower other vehicles react to) but its own
    motion is not computed here. Vehicles that leave the road end become invalid.

    Returns:
        The new ``Traffic``.
    """
    n = traffic.s.shape[0]
    dt = config.dt
    max_lanes = config.max_lanes
    # Scene = traffic plus the ego as the last entry.
    s = jnp.append(traffic.s, ego_s)
    d = jnp.append(traffic.d, ego_d)
    v = jnp.append(traffic.speed, ego_speed)
    length = jnp.append(traffic.length, ego_length)
    width = jnp.append(traffic.width, ego_width)
    present = jnp.append(traffic.valid, True)
    ego_lane = road_lib.lane_index(road, ego_d)
    lane = jnp.append(traffic.lane, ego_lane)

    occupied = lane_occupancy(road, d, width, lane, max_lanes)  # (M, L)
    current = road_lib.lane_index(road, d)
    lanes = jnp.arange(max_lanes)
    # Each vehicle follows the nearest leader in the lane it is in and the lane it changes into.
    looks = (lanes[None, :] == current[:, None]) | (lanes[None, :] == lane[:, None])
    related = jnp.any(looks[:, None, :] & occupied[None, :, :], axis=-1)
    own = neighbours(s, length, present, related)

    def accel_behind(leader, gap, speed, desired):
        v_lead = _gather(v, leader, 0.0)
        return _idm(params, speed, desired, gap, speed - v_lead)

    desired = lane_speeds[traffic.lane]
    accel_self_old = accel_behind(own.leader[:n], own.leader_gap[:n], traffic.speed, desired)
    desired_all = jnp.append(desired, ego_speed)  # the ego "desires" its own speed

    def in_lane_of(target_lane: jax.Array) -> jax.Array:
        # related[i, j] = j occupies target_lane[i]; the ego's own row is unused.
        rel = occupied[:, target_lane].T  # (n, M)
        return jnp.concatenate([rel, jnp.zeros((1, n + 1), bool)], axis=0)

    # Followers in the vehicle's own lane (the "old follower" of MOBIL).
    cur = neighbours(s, length, present, in_lane_of(traffic.lane))
    lane_settled = jnp.abs(traffic.d - road_lib.lane_center(road, traffic.lane)) < 0.2
    decide = traffic.valid & lane_settled & (traffic.decision_timer <= 0.0) & (traffic.speed > 1.0)

    def candidate(offset: int):
        target = traffic.lane + offset
        ok = (target >= 0) & (target < road.num_lanes)
        tgt = jnp.clip(target, 0, max_lanes - 1)
        nb = neighbours(s, length, present, in_lane_of(tgt))
        lead, lead_gap = nb.leader[:n], nb.leader_gap[:n]
        foll, foll_gap = nb.follower[:n], nb.follower_gap[:n]
        a_self_new = accel_behind(lead, lead_gap, traffic.speed, lane_speeds[tgt])
        # New follower: behind the new leader now, behind this vehicle after the change.
        v_nf, des_nf = _gather(v, foll, 0.0), _gather(desired_all, foll, 1.0)
        gap_nf_old = jnp.where(lead >= 0, foll_gap + lead_gap + traffic.length, 2 * _FAR)
        a_nf_old = _idm(params, v_nf, des_nf, gap_nf_old, v_nf - _gather(v, lead, 0.0))
        a_nf_new = _idm(params, v_nf, des_nf, foll_gap, v_nf - traffic.speed)
        # Old follower: behind this vehicle now, behind its current leader after the change.
        of, of_gap = cur.follower[:n], cur.follower_gap[:n]
        v_of, des_of = _gather(v, of, 0.0), _gather(desired_all, of, 1.0)
        a_of_old = _idm(params, v_of, des_of, of_gap, v_of - traffic.speed)
        own_lead, own_gap = cur.leader[:n], cur.leader_gap[:n]
        gap_of_new = jnp.where(own_lead >= 0, of_gap + own_gap + traffic.length, 2 * _FAR)
        a_of_new = _idm(params, v_of, des_of, gap_of_new, v_of - _gather(v, own_lead, 0.0))
        has_nf, has_of = foll >= 0, of >= 0
        accept = mobil_accepts(
            a_self_new,
            accel_self_old,
            jnp.where(has_nf, a_nf_new, 0.0),
            jnp.where(has_nf, a_nf_old, 0.0),
            jnp.where(has_of, a_of_new, 0.0),
            jnp.where(has_of, a_of_old, 0.0),
            politeness=params.mobil_politeness,
            gain_threshold=params.mobil_gain_threshold,
            safe_braking=params.mobil_safe_braking,
        )
        # Never merge into a gap that is already shorter than half the jam distance.
        room = (lead_gap > 0.5 * params.idm_min_gap) & (foll_gap > 0.5 * params.idm_min_gap)
        return ok & accept & room & decide, a_self_new - accel_self_old, tgt

    go_left, gain_left, tgt_left = candidate(+1)
    go_right, gain_right, tgt_right = candidate(-1)
    prefer_left = go_left & (~go_right | (gain_left >= gain_right))
    changes = go_left | go_right
    new_lane = jnp.where(prefer_left, tgt_left, jnp.where(go_right, tgt_right, traffic.lane))

    # Two vehicles changing into the same lane side by side: only the lower index goes.
    idx = jnp.arange(n)
    close = jnp.abs(traffic.s[:, None] - traffic.s[None, :]) < (
        0.5 * (traffic.length[:, None] + traffic.length[None, :]) + params.idm_min_gap
    )
    clash = (
        changes[:, None]
        & changes[None, :]
        & (new_lane[:, None] == new_lane[None, :])
        & close
        & (idx[None, :] < idx[:, None])
    )
    changes = changes & ~jnp.any(clash, axis=1)
    new_lane = jnp.where(changes, new_lane, traffic.lane)
    timer = (
        jnp.where(
            traffic.decision_timer <= 0.0,
            traffic.decision_timer + params.mobil_period,
            traffic.decision_timer,
        )
        - dt
    )

    # Longitudinal: IDM behind the nearest leader of the current and target lane.
    accel = jnp.clip(accel_self_old, -params.idm_decel_max, params.idm_accel_max)
    speed = jnp.clip(traffic.speed + accel * dt, 0.0, params.traffic_max_speed)
    ds = jnp.maximum(0.5 * (traffic.speed + speed) * dt, 0.0)
    new_s = traffic.s + ds

    # Lateral: first-order approach to the centre of the target lane, rate limited.
    target_d = road_lib.lane_center(road, new_lane)
    lat_speed = jnp.clip(
        (target_d - traffic.d) / params.lane_change_time,
        -params.lane_change_max_lateral_speed,
        params.lane_change_max_lateral_speed,
    )
    new_d = traffic.d + lat_speed * dt
    heading_frenet = jnp.arctan2(lat_speed, jnp.maximum(speed, 0.5))
    valid = traffic.valid & (new_s - 0.5 * traffic.length < road.length)
    xy = road_lib.to_world(road, new_s, new_d)
    heading = road_lib.heading_at(road, new_s) + heading_frenet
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
    random type driving at its lane's target speed. Slots that would overlap the ego are skipped.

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
    s = slot_s[chosen]
    sizes = jnp.asarray(VEHICLE_TYPES, jnp.float32)
    vtype = jax.random.choice(type_key, len(VEHICLE_TYPES), (n,), p=jnp.asarray(VEHICLE_TYPE_PROBS))
    length, width = sizes[vtype, 0], sizes[vtype, 1]
    d = road_lib.lane_center(road, lane)
    speed = lane_speeds[lane]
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
        target_speed=speed,
        lane=lane,
        # Desynchronised decision timers, as highway-env, so not every car decides at once.
        decision_timer=params.mobil_period * jax.random.uniform(timer_key, (n,)),
        valid=valid,
        seen_ahead=false,
        passed=false,
    )
