"""State pytree of the roundabout and intersection scenarios (immutable)."""

from __future__ import annotations

import jax
from flax import struct

from envs.highway.state import Ego
from envs.lanegraph.traffic import GraphTraffic


@struct.dataclass
class JunctionState:
    """Full state of one lane-graph episode.

    The fields the highway's consumers read (``ego``, ``traffic`` with world poses and sizes,
    ``ego_history``, ``traffic_history``, the counters and the event flags) have the highway
    ``EnvState``'s names and meanings, so the raster, the renderer, ``SkillEnv`` and the
    wrappers work on both.

    Attributes:
        map_id: () int32 map of the bank this episode drives on.
        traffic: traffic on the lane graph (world ``x``, ``y``, ``heading`` kept in step).
        ego: the ego vehicle (world frame).
        route_idx: () int32 index of the route road the ego is on (``envs.junction.route``).
        ego_history: (H, 2) past ego world positions in m, oldest first.
        traffic_history: (3, N, 3) traffic world poses [x, y, heading] at t, t − dt, t − 2 dt.
        traffic_history_valid: (3, N) bool validity of those poses.
        step: () int32 simulation steps taken this episode.
        time_limit: () int32 steps allowed (route length / ``time_limit_speed``).
        start_s: () the ego's distance along the route at reset, m.
        route_s: () the ego's distance along the route now, m.
        progress_units: () int32 completed 10-m progress units.
        passed_count: () int32 vehicles currently counted as passed.
        speed_sum: () sum of the ego's speeds over the episode's steps, m/s.
        crashed, out_of_road, arrived, done: () bool episode flags.
        crash_latched, arrival_latched: () bool, a crash / an arrival happened since the last
            event check (``JunctionConfig.event_every_steps``; always False when it is 1).
        check_xy: (2,) ego world position at the last event check, m (the reset position at
            first).
        lane_progress_m: () progress summed over the checks on the current lane, m
            (``progress_rule="lane"``; 0 otherwise).
    """

    map_id: jax.Array
    traffic: GraphTraffic
    ego: Ego
    route_idx: jax.Array
    ego_history: jax.Array
    traffic_history: jax.Array
    traffic_history_valid: jax.Array
    step: jax.Array
    time_limit: jax.Array
    start_s: jax.Array
    route_s: jax.Array
    progress_units: jax.Array
    passed_count: jax.Array
    speed_sum: jax.Array
    crashed: jax.Array
    out_of_road: jax.Array
    arrived: jax.Array
    done: jax.Array
    crash_latched: jax.Array
    arrival_latched: jax.Array
    check_xy: jax.Array
    lane_progress_m: jax.Array
