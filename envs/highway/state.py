"""State pytrees of the highway environment (immutable; every step returns new ones)."""

from __future__ import annotations

import jax
from flax import struct

from envs.road import Road


@struct.dataclass
class Traffic:
    """Traffic vehicles in fixed-size padded arrays, N = ``max_vehicles``.

    Frenet coordinates (``s``, ``d``) drive the behaviour models; world poses (``x``, ``y``,
    ``heading``) are kept in step with them for collision checks and drawing.

    Attributes:
        s: (N,) longitudinal position of the centre along the road, m.
        d: (N,) lateral offset of the centre from the right road edge, m.
        x: (N,) world x of the centre, m.
        y: (N,) world y of the centre, m.
        heading: (N,) world heading, rad.
        speed: (N,) longitudinal speed, m/s.
        accel: (N,) last longitudinal acceleration, m/s².
        length: (N,) body length, m.
        width: (N,) body width, m.
        target_speed: (N,) IDM desired speed, m/s.
        lane: (N,) int32 lane the vehicle drives in or changes into.
        decision_timer: (N,) time until the next MOBIL decision, s.
        valid: (N,) bool, slot holds a vehicle on the road.
        seen_ahead: (N,) bool, the vehicle has been ahead of the ego (passed-cars bookkeeping).
        passed: (N,) bool, the vehicle currently counts as passed by the ego.
    """

    s: jax.Array
    d: jax.Array
    x: jax.Array
    y: jax.Array
    heading: jax.Array
    speed: jax.Array
    accel: jax.Array
    length: jax.Array
    width: jax.Array
    target_speed: jax.Array
    lane: jax.Array
    decision_timer: jax.Array
    valid: jax.Array
    seen_ahead: jax.Array
    passed: jax.Array


@struct.dataclass
class Ego:
    """The controlled vehicle (all scalars, world frame).

    Attributes:
        x, y: position of the centre, m.
        heading: rad, counter-clockwise from world +x.
        speed: m/s (never negative).
        accel: m/s², last longitudinal acceleration.
        steer: rad, last steering angle.
    """

    x: jax.Array
    y: jax.Array
    heading: jax.Array
    speed: jax.Array
    accel: jax.Array
    steer: jax.Array


@struct.dataclass
class EnvState:
    """Full state of one highway episode.

    Attributes:
        road: the road of this episode.
        lane_speeds: (max_lanes,) traffic target speed per lane, m/s.
        traffic: traffic vehicles.
        ego: the ego vehicle.
        ego_history: (H, 2) past ego world positions in m, oldest first; the last row is the
            current position. H = ``ego_history_len``.
        traffic_history: (3, N, 3) traffic world poses [x, y, heading] at t, t - dt, t - 2 dt.
        traffic_history_valid: (3, N) bool validity of those poses.
        step: () int32 simulation steps taken this episode.
        time_limit: () int32 steps allowed this episode.
        start_s: () ego longitudinal position at reset, m.
        progress_units: () int32 completed progress units (floor of distance / unit).
        passed_count: () int32 vehicles currently counted as passed.
        speed_sum: () sum of ego speeds over the episode's steps (for the mean speed), m/s.
        crashed: () bool, the ego hit a traffic vehicle.
        out_of_road: () bool, the ego footprint crossed a road edge.
        arrived: () bool, the ego reached the arrival zone.
        done: () bool, the episode has ended (terminated or truncated).
    """

    road: Road
    lane_speeds: jax.Array
    traffic: Traffic
    ego: Ego
    ego_history: jax.Array
    traffic_history: jax.Array
    traffic_history_valid: jax.Array
    step: jax.Array
    time_limit: jax.Array
    start_s: jax.Array
    progress_units: jax.Array
    passed_count: jax.Array
    speed_sum: jax.Array
    crashed: jax.Array
    out_of_road: jax.Array
    arrived: jax.Array
    done: jax.Array
