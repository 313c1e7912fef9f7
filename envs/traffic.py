"""Rule-based traffic: IDM car following, MOBIL lane changes and the traffic step.

All models are pure functions. ``idm_acceleration`` and ``mobil_accepts`` work on one vehicle (or
broadcast over any batch shape); ``step_traffic`` advances every vehicle of one scene, finding
leaders and followers with the per-lane neighbour search of ``envs.neighbours``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import road as road_lib
from envs.fusion import materialize
from envs.highway.config import EnvParams, HighwayConfig
from envs.highway.state import Traffic
from envs.neighbours import (
    FAR_M,
    LaneLinks,
    Neighbours,
    lane_links,
    lane_occupancy,
    nearer_leader,
    neighbours,
    sort_by_position,
)
from envs.road import Road


def idm_acceleration(
    speed: jax.Array,
    desired_speed: jax.Array | None,
    gap: jax.Array,
    approach_rate: jax.Array,
    *,
    accel_max: jax.Array,
    decel_comfort: jax.Array,
    min_gap: jax.Array,
    time_headway: jax.Array,
    delta: jax.Array,
    free: jax.Array | None = None,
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
        free: ``idm_free_term(speed, desired_speed, delta)`` when the caller already has it
            (it is the model's only power; a vehicle's is the same for every leader); then
            ``desired_speed`` and ``delta`` are not read.

    Returns:
        Acceleration in m/s² (not clipped; strongly negative when the gap is tiny).
    """
    if free is None:
        free = idm_free_term(speed, desired_speed, delta)
    s_star = min_gap + jnp.maximum(
        0.0,
        speed * time_headway + speed * approach_rate / (2.0 * jnp.sqrt(accel_max * decel_comfort)),
    )
    has_leader = gap < FAR_M
    safe_gap = jnp.maximum(jnp.where(has_leader, gap, 1.0), 0.01)
    interaction = jnp.where(has_leader, (s_star / safe_gap) ** 2, 0.0)
    return accel_max * (free - interaction)


def idm_free_term(speed: jax.Array, desired_speed: jax.Array, delta: jax.Array) -> jax.Array:
    """The free-road part ``1 - (v / v0)^δ`` of the IDM (dimensionless; speeds in m/s, v0
    below 0.1 m/s taken as 0.1, negative speeds as 0)."""
    return 1.0 - (jnp.maximum(speed, 0.0) / jnp.maximum(desired_speed, 0.1)) ** delta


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


def idm_from_params(
    params: EnvParams,
    speed: jax.Array,
    desired: jax.Array | None,
    gap: jax.Array,
    approach: jax.Array,
    free: jax.Array | None = None,
) -> jax.Array:
    """``idm_acceleration`` with the gains of ``params`` (m/s², arguments in m and m/s);
    ``free``, if given, is the precomputed ``idm_free_term`` (``desired`` is then unused)."""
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
        free=free,
    )


def _wrap(angle: jax.Array) -> jax.Array:
    """``angle`` in [-π, π) without trigonometric calls."""
    return angle - 2.0 * jnp.pi * jnp.floor((angle + jnp.pi) / (2.0 * jnp.pi))


def _gather(values: jax.Array, index: jax.Array, fill: float) -> jax.Array:
    return jnp.where(index >= 0, values[jnp.maximum(index, 0)], fill)


class _Scene(NamedTuple):
    """The traffic plus the ego as entry N, each (N + 1,), as the behaviour models see them.

    Attributes:
        s: longitudinal centre positions, m.
        d: lateral centre offsets, m.
        v: speeds, m/s.
        length: body lengths, m.
        lane: int32 lane each drives in or changes into.
        desired: IDM desired speeds, m/s (the ego "desires" its own speed).
        links: per-lane links of the scene.
    """

    s: jax.Array
    d: jax.Array
    v: jax.Array
    length: jax.Array
    lane: jax.Array
    desired: jax.Array
    links: LaneLinks


def _scene_with_ego(
    max_lanes: int,
    road: Road,
    lane_speeds: jax.Array,
    traffic: Traffic,
    sin_rel: jax.Array,
    cos_rel: jax.Array,
    ego_s: jax.Array,
    ego_d: jax.Array,
    ego_speed: jax.Array,
    ego_length: float,
    ego_width: float,
) -> _Scene:
    """Append the ego (Frenet position in m, speed in m/s, size in m) and link the lanes.

    ``sin_rel`` and ``cos_rel`` (N,) are of each vehicle's heading relative to the road. A body
    turned by ψ off the lane reaches ``0.5 (width cos ψ + length |sin ψ|)`` to either side; the
    ego's body is taken as aligned with the lane.
    """
    s = jnp.append(traffic.s, ego_s)
    d = jnp.append(traffic.d, ego_d)
    width = jnp.append(traffic.width, ego_width)
    present = jnp.append(traffic.valid, True)
    lane = jnp.append(traffic.lane, road_lib.lane_index(road, ego_d))
    half_extent = 0.5 * (traffic.width * cos_rel + traffic.length * jnp.abs(sin_rel))
    half_extent = jnp.append(half_extent, 0.5 * ego_width)
    order, rank = sort_by_position(s, present)
    occupied = lane_occupancy(road, d, width, lane, max_lanes, half_extent=half_extent)
    links = lane_links(order, rank, occupied & present[:, None])
    return _Scene(
        s=s,
        d=d,
        v=jnp.append(traffic.speed, ego_speed),
        length=jnp.append(traffic.length, ego_length),
        lane=lane,
        desired=jnp.append(lane_speeds[traffic.lane], ego_speed),
        links=links,
    )


def _idm_behind(params: EnvParams, scene: _Scene, leader, gap, speed, desired_speed, free=None):
    """IDM acceleration (m/s²) at ``speed`` behind scene entry ``leader`` (-1: none)."""
    approach = speed - _gather(scene.v, leader, 0.0)
    return idm_from_params(params, speed, desired_speed, gap, approach, free)


def _mobil_lane_changes(
    config: HighwayConfig,
    params: EnvParams,
    road: Road,
    lane_speeds: jax.Array,
    traffic: Traffic,
    scene: _Scene,
    in_lane: Neighbours,
    accel_old: jax.Array,
    free: jax.Array,
    settled: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """MOBIL decisions towards the left (+1) and right (-1) lanes.

    Args:
        config: static config.
        params: traced behaviour parameters.
        road: the road.
        lane_speeds: (max_lanes,) target speeds, m/s.
        traffic: (N,) vehicles.
        scene: the scene with the ego.
        in_lane: neighbours of every scene entry in its own lane.
        accel_old: (N,) IDM accelerations without a change, m/s².
        free: (N + 1,) ``idm_free_term`` of every scene entry (it does not depend on the
            leader, so the followers' accelerations before and after a change share it).
        settled: (N,) bool, the vehicle drives along its lane centre.

    Returns:
        ``(changes, new_lane)``: (N,) bool, a change is wanted and allowed, and (N,) int32 the
        lane after the change (the current one without).
    """
    n = traffic.s.shape[0]
    max_lanes = config.max_lanes
    decide = traffic.valid & settled & (traffic.decision_timer <= 0.0) & (traffic.speed > 1.0)
    of, of_gap = in_lane.follower[:n], in_lane.follower_gap[:n]
    own_lead, own_gap = in_lane.leader[:n], in_lane.leader_gap[:n]
    # A missing follower (-1) reads speed 0 and free term 1 = 1 - (0 / v0)^δ.
    v_of, free_of = _gather(scene.v, of, 0.0), _gather(free, of, 1.0)
    # Old follower: behind this vehicle now, behind this vehicle's leader after the change.
    a_of_old = idm_from_params(params, v_of, None, of_gap, v_of - traffic.speed, free_of)
    gap_of_new = jnp.where(own_lead >= 0, of_gap + own_gap + traffic.length, 2 * FAR_M)
    a_of_new = _idm_behind(params, scene, own_lead, gap_of_new, v_of, None, free_of)

    def candidate(offset: int):
        target = traffic.lane + offset
        possible = (target >= 0) & (target < road.num_lanes)
        target = jnp.clip(target, 0, max_lanes - 1)
        nb = neighbours(scene.links, scene.s, scene.length, jnp.append(target, 0))
        lead, lead_gap = nb.leader[:n], nb.leader_gap[:n]
        nf, nf_gap = nb.follower[:n], nb.follower_gap[:n]
        a_new = _idm_behind(params, scene, lead, lead_gap, traffic.speed, lane_speeds[target])
        # New follower: behind the new leader now, behind this vehicle after the change.
        v_nf, free_nf = _gather(scene.v, nf, 0.0), _gather(free, nf, 1.0)
        gap_nf_old = jnp.where(lead >= 0, nf_gap + lead_gap + traffic.length, 2 * FAR_M)
        a_nf_old = _idm_behind(params, scene, lead, gap_nf_old, v_nf, None, free_nf)
        a_nf_new = idm_from_params(params, v_nf, None, nf_gap, v_nf - traffic.speed, free_nf)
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
    new_lane = jnp.where(take_left, left, jnp.where(go_right, right, traffic.lane))
    return go_left | go_right, new_lane


def _without_rivals(
    params: EnvParams, scene: _Scene, changes: jax.Array, new_lane: jax.Array, max_lanes: int
) -> jax.Array:
    """(N,) bool ``changes`` less those next to a lower-index vehicle changing into the same lane.

    Two changers count as next to each other when their bumper gap is below ``idm_min_gap`` m.
    """
    n = changes.shape[0]
    into = jnp.append(changes, False)[:, None] & (
        jnp.append(new_lane, -1)[:, None] == jnp.arange(max_lanes)[None, :]
    )
    links = lane_links(scene.links.order, scene.links.rank, into)
    rivals = neighbours(links, scene.s, scene.length, jnp.append(new_lane, 0))
    blocked = jnp.zeros((n,), bool)
    for j, gap in ((rivals.leader, rivals.leader_gap), (rivals.follower, rivals.follower_gap)):
        j, gap = j[:n], gap[:n]
        blocked |= (j >= 0) & (j < jnp.arange(n)) & (gap < params.idm_min_gap)
    return changes & ~blocked


def _lateral_motion(
    params: EnvParams,
    road: Road,
    traffic: Traffic,
    new_lane: jax.Array,
    rel_heading: jax.Array,
    d_rear: jax.Array,
    speed: jax.Array,
    travelled: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Lateral motion along a path in space towards the centre of ``new_lane``.

    The rear approaches the lane centre with the distance constant
    ``max(speed x lane_change_time, lane_change_min_length_m)``; the heading follows the path's
    slope, turning by at most ``lane_change_max_curvature`` per metre travelled, so a stopped
    vehicle does not move sideways.

    Args:
        params: traced lane-change parameters.
        road: the road.
        traffic: (N,) vehicles before the step.
        new_lane: (N,) int32 lanes they drive in or change into.
        rel_heading: (N,) headings relative to the road, rad.
        d_rear: (N,) lateral offsets of the middle of the rear bumpers, m.
        speed: (N,) speeds after the step, m/s.
        travelled: (N,) distances travelled along the road this step, m.

    Returns:
        ``(d, rel_heading)``: (N,) new lateral centre offsets in m and relative headings in rad.
    """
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
    return new_d_rear + 0.5 * traffic.length * new_sin, new_rel_heading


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

    Args:
        config: static config (``dt`` in s, lane slots).
        params: traced behaviour parameters.
        road: the road.
        lane_speeds: (max_lanes,) target speed per lane, m/s.
        traffic: (N,) vehicles before the step.
        ego_s, ego_d: () the ego's Frenet position, m.
        ego_speed: () the ego's speed, m/s.
        ego_length, ego_width: the ego's body size, m.

    Returns:
        The new ``Traffic``.
    """
    # 1. The scene: the traffic plus the ego, sorted and linked per lane.
    rel_heading = _wrap(traffic.heading - road_lib.heading_at(road, traffic.s))
    sin_rel, cos_rel = jnp.sin(rel_heading), jnp.cos(rel_heading)
    scene = _scene_with_ego(
        config.max_lanes,
        road,
        lane_speeds,
        traffic,
        sin_rel,
        cos_rel,
        ego_s,
        ego_d,
        ego_speed,
        ego_length,
        ego_width,
    )

    # 2. IDM behind the nearer leader of the lane driven in and the lane the centre is in.
    in_lane = neighbours(scene.links, scene.s, scene.length, scene.lane)
    own = nearer_leader(
        in_lane, neighbours(scene.links, scene.s, scene.length, road_lib.lane_index(road, scene.d))
    )
    n = traffic.s.shape[0]
    free = idm_free_term(scene.v, scene.desired, params.idm_delta)
    accel_old = _idm_behind(
        params, scene, own.leader, own.leader_gap, scene.v, scene.desired, free
    )[:n]

    # 3. MOBIL lane changes, only from a settled pose. The lateral reference point is the middle
    # of the rear bumper: a turning body pivots about its rear, so the rear never swings out of
    # the lane being left.
    d_rear = traffic.d - 0.5 * traffic.length * sin_rel
    settled = (jnp.abs(d_rear - road_lib.lane_center(road, traffic.lane)) < 0.2) & (
        jnp.abs(rel_heading) < 0.02
    )
    changes, new_lane = _mobil_lane_changes(
        config, params, road, lane_speeds, traffic, scene, in_lane, accel_old, free, settled
    )

    # 4. Two vehicles changing into the same lane next to each other: only the lower index goes.
    changes = _without_rivals(params, scene, changes, new_lane, config.max_lanes)
    new_lane = jnp.where(changes, new_lane, traffic.lane)
    period_over = traffic.decision_timer <= 0.0
    timer = traffic.decision_timer + jnp.where(period_over, params.mobil_period, 0.0) - config.dt

    # 5. Longitudinal motion.
    accel = jnp.clip(accel_old, -params.idm_decel_max, params.idm_accel_max)
    speed = jnp.clip(traffic.speed + accel * config.dt, 0.0, params.traffic_max_speed)
    new_s = traffic.s + 0.5 * (traffic.speed + speed) * config.dt

    # 6. Lateral motion along a path in space towards the new lane.
    new_d, new_rel_heading = _lateral_motion(
        params, road, traffic, new_lane, rel_heading, d_rear, speed, new_s - traffic.s
    )

    # 7. The new world poses; vehicles past the road's end leave.
    valid = traffic.valid & (new_s - 0.5 * traffic.length < road.length)
    xy = road_lib.to_world(road, new_s, new_d)
    heading = road_lib.heading_at(road, new_s) + new_rel_heading
    # Written once, not re-fused into every consumer of the new scene (``envs.fusion``).
    return materialize(
        traffic.replace(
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
    )
