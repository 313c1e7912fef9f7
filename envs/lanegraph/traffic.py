"""Traffic on the lane graph: state, settings and spawning (the step is ``traffic_step``).

Pure functions of one environment (batch with ``jax.vmap``; the bank and tables stay shared and
every read is ``field[map_id, ...]``). A vehicle is (lane, s, d): lane id, arc length of its
centre along the lane (m) and lateral offset from the centreline (m, positive to the left), plus
its speed and heading offset from the lane. Vehicles follow the per-destination route tables
``MapBank.route_next``: class 0 drives to the ego's final road, class 1 back out at the start.

**Junction rules** (``GraphTrafficConfig.junction_rule``):

* ``"yield"`` (default): vehicles on different lanes meet only inside conflict clusters
  (``envs.lanegraph.zones``); a vehicle enters a cluster (and the clusters chained behind it,
  too close to stop between) only with a grant, and no two foe clusters are held at once. A
  grant goes to the first vehicle in line whose chain has no held foe, in the order
  (priority class, time to arrival, vehicle index): ring traffic of a roundabout first, then
  first come, first served. Grants are never revoked and a vehicle inside a cluster never waits
  for a foe, so traffic–traffic overlaps cannot occur and there is no circular wait
  (``traffic_step`` gives the argument).
* ``"none"``: MetaDrive 0.2.4's traffic: no yielding at all; vehicles on merging and crossing
  lanes pass through each other (``envs.lanegraph.fuzz`` reports how often).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.highway.config import VEHICLE_TYPE_PROBS, VEHICLE_TYPES, EnvParams
from envs.lanegraph.geometry import pose_xp, project_xp, wrap_to_pi
from envs.lanegraph.traffic_tables import TrafficTables
from envs.spawn import spawn_spacing

JunctionRule = Literal["yield", "none"]
KEY_S_OFFSET_M = 128.0  # m, keys hold s in [−128, 32640) m
KEY_S_SCALE = 32.0  # key units per m (3 cm resolution)
KEY_S_BITS = 20
KEY_INVALID = np.int32(2**31 - 1)


@dataclasses.dataclass(frozen=True)
class GraphTrafficConfig:
    """Static settings of graph traffic.

    Attributes:
        junction_rule: "yield" (clusters with grants, default) or "none" (MetaDrive 0.2.4: no
            yielding; traffic may overlap in junctions).
        dt: step in s.
        lookahead_m: a vehicle asks for the next cluster chain when its front is this close to
            it, m (longer than any stopping distance at the traffic's speeds).
        leader_range_m: leaders farther than this are ignored (free road), m.
        stop_margin_m: a waiting vehicle's front stops this far before a cluster, m.
        lane_change_room_m: lane changes need this much lane ahead, and no cluster within it, m.
        settled_m: |d| below which a vehicle counts as on its lane centre, m.
        spawn_at_rest: spawn at speed 0 (MetaDrive) instead of the IDM equilibrium speed.
        ring_priority: class-0 (ring) clusters go first; False: first come, first served.
        priority_age_s: a vehicle that has waited this long is served as ring traffic, so
            entering traffic is never starved, and a blocked request keeps its place from then
            on (younger ones let a free foe go first), s.
        left_change_stop_m: a vehicle that must change left for its route waits this much
            farther from its lane end than one that must change right, so two vehicles that
            must swap lanes never wait side by side, m.
    """

    junction_rule: JunctionRule = "yield"
    dt: float = 0.1
    lookahead_m: float = 20.0
    leader_range_m: float = 60.0
    stop_margin_m: float = 1.0
    lane_change_room_m: float = 30.0
    settled_m: float = 0.3
    spawn_at_rest: bool = False
    ring_priority: bool = True
    priority_age_s: float = 10.0
    left_change_stop_m: float = 12.0

    def __post_init__(self):
        if self.junction_rule not in ("yield", "none"):
            raise ValueError(
                f"GraphTrafficConfig.junction_rule must be 'yield' or 'none', got "
                f"{self.junction_rule!r}."
            )
        for name in ("dt", "lookahead_m", "leader_range_m", "lane_change_room_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise ValueError(
                    f"GraphTrafficConfig.{name} must be a finite number > 0, got {value!r}."
                )
        for name in ("stop_margin_m", "settled_m", "left_change_stop_m", "priority_age_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value >= 0):
                raise ValueError(
                    f"GraphTrafficConfig.{name} must be a finite number ≥ 0, got {value!r}."
                )


@struct.dataclass
class GraphTraffic:
    """Traffic on the lane graph, N = ``max_vehicles`` padded slots.

    Attributes:
        lane: (N,) int32 lane id (the target lane during a lane change; −1 when invalid).
        prev_lane: (N,) int32 lane driven before the current one (−1: unknown or a lane change).
        s: (N,) arc length of the centre along ``lane``, m.
        d: (N,) lateral offset of the centre from the lane centreline, m (left positive); the
            progress of a lane change (it relaxes to 0).
        speed: (N,) m/s along the lane.
        accel: (N,) last acceleration, m/s².
        psi: (N,) heading offset from the lane, rad.
        length, width: (N,) body size, m.
        dest: (N,) int32 destination class (0 the ego's final road, 1 back to the start).
        valid: (N,) bool.
        lc_timer: (N,) s until the next MOBIL decision.
        lc_dir: (N,) int32 direction of the running lane change (−1 left, +1 right, 0 none).
        stopped_time: (N,) s the vehicle has stood still (speed < 0.1 m/s) without a break.
        granted: (N,) int32 the cluster whose chain the vehicle may enter (−1 none): a grant
            reserves the chain against its foes until the vehicle has driven through it.
        seen_ahead, passed: (N,) bool passed-cars bookkeeping of the ego (kept by the env).
        x, y, heading: (N,) world pose of the centre (m, rad).
        lane_speeds: (6,) target speed per lane index (0 = leftmost), m/s.
        step: () int32 steps since the spawn.
    """

    lane: jax.Array
    prev_lane: jax.Array
    s: jax.Array
    d: jax.Array
    speed: jax.Array
    accel: jax.Array
    psi: jax.Array
    length: jax.Array
    width: jax.Array
    dest: jax.Array
    valid: jax.Array
    lc_timer: jax.Array
    lc_dir: jax.Array
    stopped_time: jax.Array
    granted: jax.Array
    seen_ahead: jax.Array
    passed: jax.Array
    x: jax.Array
    y: jax.Array
    heading: jax.Array
    lane_speeds: jax.Array
    step: jax.Array


class GraphEgo(NamedTuple):
    """The ego as traffic sees it: xy (2,) m, heading () rad, speed () m/s, length/width m."""

    xy: jax.Array
    heading: jax.Array
    speed: jax.Array
    length: jax.Array | float
    width: jax.Array | float


def check_max_vehicles(tables: TrafficTables, max_vehicles: int) -> None:
    """Raise a ``ValueError`` when a map's quotas exceed ``max_vehicles`` padded slots."""
    need = tables.max_spawned
    if max_vehicles < need:
        raise ValueError(
            f"max_vehicles = {max_vehicles} is too small: a map of this bank spawns up to {need} "
            f"vehicles (the sum of its block quotas); set max_vehicles >= {need}."
        )


def _is_concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _pose(bank, map_id, lane, s, d):
    lane = jnp.maximum(lane, 0)
    xy, heading = pose_xp(jnp, bank.lane_kind[map_id, lane], bank.lane_geom[map_id, lane], s, d)
    return xy, heading


def _project(bank, map_id, lane, xy):
    lane = jnp.maximum(lane, 0)
    return project_xp(jnp, bank.lane_kind[map_id, lane], bank.lane_geom[map_id, lane], xy)


def _world(bank, map_id, lane, s, d, psi):
    xy, heading = _pose(bank, map_id, lane, s, d)
    return xy, wrap_to_pi(jnp, heading + psi)


def spawn_graph_traffic(
    key: jax.Array,
    bank: Any,
    tables: TrafficTables,
    map_id: jax.typing.ArrayLike,
    max_vehicles: int,
    params: EnvParams,
    *,
    config: GraphTrafficConfig = GraphTrafficConfig(),
) -> GraphTraffic:
    """Spawn traffic on a random subset of the map's slots, meeting every block's quota.

    Each block draws ``block_quota`` of its slots uniformly without replacement (random scores
    ranked within the block); block 0 then drops the drawn slots with s < 15 m. Vehicle types as
    the highway (``VEHICLE_TYPES``, ``VEHICLE_TYPE_PROBS``). Along each spawn lane, vehicles
    closer than the IDM jam distance move forward and start at the IDM equilibrium speed of their
    gap, at most their lane's target speed (``envs.spawn.spawn_spacing``), or at rest with
    ``config.spawn_at_rest``. With the yield rule slots are drawn among those clear of the
    junction clusters (``TrafficTables.slot_clear``), and a vehicle the spacing moved into a
    cluster is dropped, so no two vehicles start inside foe clusters.

    Args:
        key: PRNG key.
        bank: the ``MapBank``.
        tables: the bank's ``TrafficTables``.
        map_id: () int32 map of this env.
        max_vehicles: static number of vehicle slots N.
        params: traced parameters (``idm_*``, ``lane_speed_*``, ``mobil_period``).

    Returns:
        ``GraphTraffic`` with N slots.

    Raises:
        ValueError: (when the tables are concrete) ``max_vehicles`` below the largest quota sum.
    """
    if _is_concrete(tables.block_quota):
        check_max_vehicles(tables, max_vehicles)
    score_key, type_key, speed_key, timer_key = jax.random.split(key, 4)
    n = max_vehicles
    slot_lane = tables.slot_lane[map_id]
    num_slots = slot_lane.shape[0]
    num_blocks = tables.block_quota.shape[1]
    present = slot_lane >= 0
    if config.junction_rule == "yield":
        present &= tables.slot_clear[map_id]
    block = tables.slot_block[map_id]
    score = jnp.where(present, jax.random.uniform(score_key, (num_slots,), maxval=0.999), 0.9995)
    order = jnp.argsort(block.astype(jnp.float32) + score)
    sorted_block = jnp.minimum(block[order], num_blocks - 1)
    rank = jnp.arange(num_slots) - tables.block_start[map_id, sorted_block]
    take = present[order] & (rank < tables.block_quota[map_id, sorted_block])
    chosen = jnp.zeros((num_slots,), bool).at[order].set(take)
    count = jnp.sum(chosen)
    (idx,) = jnp.nonzero(chosen, size=n, fill_value=0)
    valid = (jnp.arange(n) < count) & tables.slot_keep[map_id, idx]
    lane = jnp.where(valid, slot_lane[idx], -1)

    sizes = jnp.asarray(VEHICLE_TYPES, jnp.float32)
    vtype = jax.random.choice(type_key, len(VEHICLE_TYPES), (n,), p=jnp.asarray(VEHICLE_TYPE_PROBS))
    length, width = sizes[vtype, 0], sizes[vtype, 1]
    lane_speeds = params.lane_speed_mean + params.lane_speed_spread * jax.random.uniform(
        speed_key, (6,), minval=-1.0, maxval=1.0
    )
    rows, cols = tables.slot_row[map_id, idx], tables.slot_col[map_id, idx]
    grid_s = tables.grid_s[map_id]
    occ = jnp.zeros(grid_s.shape, bool).at[rows, cols].max(valid)
    grid_len = jnp.zeros(grid_s.shape).at[rows, cols].max(jnp.where(valid, length, 0.0))
    row_lane = jnp.maximum(tables.grid_lane[map_id], 0)
    row_speed = lane_speeds[jnp.clip(bank.lane_idx[map_id, row_lane], 0, 5)]
    s_grid, v_grid = spawn_spacing(
        occ,
        grid_s,
        grid_len,
        row_speed[:, None],
        min_gap=params.idm_min_gap,
        time_headway=params.idm_time_headway,
    )
    s = jnp.where(valid, s_grid[rows, cols], 0.0)
    if config.junction_rule == "yield":
        spans = tables.lane_cluster[map_id, jnp.maximum(lane, 0)]
        inside = (spans[..., 0] < (s + 0.5 * length)[:, None]) & (
            spans[..., 1] > (s - 0.5 * length)[:, None]
        )
        valid &= ~jnp.any(inside, axis=-1)
        lane = jnp.where(valid, lane, -1)
    speed = jnp.where(valid & (not config.spawn_at_rest), v_grid[rows, cols], 0.0)
    zeros = jnp.zeros((n,))
    xy, heading = _world(bank, map_id, lane, s, zeros, zeros)
    return GraphTraffic(
        lane=lane.astype(jnp.int32),
        prev_lane=jnp.full((n,), -1, jnp.int32),
        s=s,
        d=zeros,
        speed=speed,
        accel=zeros,
        psi=zeros,
        length=length,
        width=width,
        dest=jnp.where(valid, tables.slot_dest[map_id, idx], 0).astype(jnp.int32),
        valid=valid,
        lc_timer=params.mobil_period * jax.random.uniform(timer_key, (n,)),
        lc_dir=jnp.zeros((n,), jnp.int32),
        stopped_time=zeros,
        granted=jnp.full((n,), -1, jnp.int32),
        seen_ahead=jnp.zeros((n,), bool),
        passed=jnp.zeros((n,), bool),
        x=xy[:, 0],
        y=xy[:, 1],
        heading=heading,
        lane_speeds=lane_speeds,
        step=jnp.zeros((), jnp.int32),
    )
