"""Traffic spawning: vehicles on random lane slots, spaced and sped up as IDM wants them.

Pure functions of one episode's road (batch with ``jax.vmap``); ``envs.highway.env`` calls
``spawn_traffic`` on reset.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import road as road_lib
from envs.highway.config import VEHICLE_TYPE_PROBS, VEHICLE_TYPES, EnvParams, HighwayConfig
from envs.highway.state import Traffic
from envs.road import Road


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
