"""Traffic tables of a map bank (host side): spawn slots with per-block quotas, junction clusters.

``build_traffic_tables(maps)`` takes the host ``RoadMap``s of a bank (``generate_maps(config)``)
and returns a ``TrafficTables`` pytree of padded arrays stacked over maps (leading axis
``num_maps``; the same lane ids and lane padding as the ``MapBank`` packed from the same maps).

**Spawn slots** (MetaDrive 0.2.4 ``TrafficManager._propose_vehicle_configs`` with ASAP-RL's
synchronous spawning): on every lane of each block's spawn roads (``RoadMap.spawn_roads``: the
positive roads of I and S, the ring arcs C_i of an O and the incoming arms −T_i of O and X not
used by the next block) a slot every ``slot_spacing_m`` from s = 0 while s < length. Block b
draws ``floor(floor(Σ spawn-lane lengths / 10) · density)`` of its slots; in block 0 drawn slots
with s < ``first_block_drop_m`` are dropped afterwards (the ego's start). Slots on oncoming
(negative) roads are destination class 1 (drive back toward the map start), the others class 0
(the ego's destination). ``slot_clear`` marks the slots whose largest body keeps clear of every
junction cluster (``envs.lanegraph.zones``): with the yield rule vehicles are drawn from those only,
so that no two vehicles start inside foe clusters.

**Clusters** (``envs.lanegraph.zones``): per lane its clusters' spans and ids, per cluster its foes
and priority class, per lane the reach of its diverge zones and its sibling lanes.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from scipy.spatial import cKDTree

from envs.lanegraph.geometry import pose_xp
from envs.lanegraph.network import RoadMap
from envs.lanegraph.zones import (
    MAX_BODY_LENGTH_M,
    MAX_BODY_WIDTH_M,
    Clusters,
    build_clusters,
    cluster_chains,
)

SPAWN_CLEARANCE_M = 4.0  # m, room kept between a slot's largest body and a cluster


@struct.dataclass
class TrafficTables:
    """Spawn slots and junction clusters of ``M`` maps (project frame; m). ``-1`` pads ids.

    ``S`` slots, ``B`` blocks, ``P`` x ``K`` spawn grid (spawn lanes x slots per lane), ``L``
    lanes (the bank's), ``Kc`` clusters per lane, ``C`` clusters per map, ``F`` foes per cluster.

    Attributes:
        slot_lane: (M, S) int32 lane id of each slot (sorted by block, then lane, then s).
        slot_s: (M, S) float32 arc length of the slot on its lane, m.
        slot_block: (M, S) int32 block of the slot (B for padding).
        slot_dest: (M, S) int32 destination class (0 the ego's final road, 1 back to the start).
        slot_keep: (M, S) bool, the slot survives block 0's drop of s < first_block_drop_m.
        slot_clear: (M, S) bool, the slot's largest body keeps ``SPAWN_CLEARANCE_M`` from every
            cluster on its lane and the lanes before and after it.
        slot_row, slot_col: (M, S) int32 position of the slot in the (P, K) spawn grid.
        grid_lane: (M, P) int32 lane of each grid row; grid_s: (M, P, K) float32 slot s (rows
            padded with increasing far values, as ``envs.spawn.spawn_spacing`` expects).
        block_start: (M, B) int32 index of the first slot of each block.
        block_quota: (M, B) int32 vehicles drawn per block, floor(floor(Σlen / 10) · density).
        num_slots: (M,) int32.
        lane_cluster: (M, L, Kc, 2) float32 [s_in, s_out] of each cluster on the lane, sorted
            (padding +inf), m.
        lane_cluster_id: (M, L, Kc) int32 cluster ids (−1 padding).
        cluster_foe: (M, C, F) int32 foe clusters of each cluster (−1 padding).
        cluster_foe_out: (M, C, F) float32 per foe, the farthest zone end on the foe's side in
            the foe lane's coordinates, m: a holder of the foe whose rear is past it no longer
            blocks the cluster (padding −inf).
        cluster_lane: (M, C) int32 lane of each cluster (−1 padding).
        cluster_class: (M, C) int32 priority class, 0 ring of a roundabout, 1 other.
        lane_div_end: (M, L) float32 reach of the lane's diverge zones from its start, m.
        lane_sibling: (M, L, 2) int32 other lanes starting at the same point (−1 padding).
        chain_member: (M, 2, C, Jc) int32 per destination class, the clusters a vehicle entering
            each cluster holds together (itself first; ``zones.cluster_chains``; −1 padding).
        chain_exit_lane, chain_exit_s: (M, 2, C) where each chain ends: lane id and s on it, m.
        chain_gap_m: () float32 the ``cluster_gap_m`` the chains were built with, m.
    """

    slot_lane: jax.Array
    slot_s: jax.Array
    slot_block: jax.Array
    slot_dest: jax.Array
    slot_keep: jax.Array
    slot_clear: jax.Array
    slot_row: jax.Array
    slot_col: jax.Array
    grid_lane: jax.Array
    grid_s: jax.Array
    block_start: jax.Array
    block_quota: jax.Array
    num_slots: jax.Array
    lane_cluster: jax.Array
    lane_cluster_id: jax.Array
    cluster_foe: jax.Array
    cluster_foe_out: jax.Array
    cluster_lane: jax.Array
    cluster_class: jax.Array
    lane_div_end: jax.Array
    lane_sibling: jax.Array
    chain_member: jax.Array
    chain_exit_lane: jax.Array
    chain_exit_s: jax.Array
    chain_gap_m: jax.Array

    @property
    def num_maps(self) -> int:
        return int(self.slot_lane.shape[0])

    @property
    def max_spawned(self) -> int:
        """Most vehicles any map spawns (Σ block quotas): the least ``max_vehicles``."""
        return int(np.max(np.sum(np.asarray(self.block_quota), axis=1)))

    @property
    def nbytes(self) -> int:
        return sum(int(x.nbytes) for x in jax.tree_util.tree_leaves(self))


# --------------------------------------------------------------------------------------------
# Spawn slots.


def _block_extent(m: RoadMap, block: int, step: float) -> np.ndarray:
    """(4,) bounding box (x0, y0, x1, y1) of a block's lanes, widened by half a lane + 3 m."""
    pts = []
    for lane in np.flatnonzero(m.lane_block == block):
        s = np.linspace(0.0, m.lane_len[lane], max(2, int(m.lane_len[lane] / step) + 1))
        xy, _ = pose_xp(np, np.full(s.shape, m.lane_kind[lane]), m.lane_geom[lane], s, 0.0 * s)
        pts.append(xy)
    pts = np.concatenate(pts)
    pad = 0.5 * m.lane_width_m + 3.0
    return np.concatenate([pts.min(0) - pad, pts.max(0) + pad])


def _spawn_slots(
    m: RoadMap,
    density: float,
    slot_spacing_m: float,
    first_block_drop_m: float,
    far_block_m: float | None,
) -> tuple[list[tuple[int, float, int, int, bool]], list[int]]:
    """Slots (lane, s, block, dest, keep) sorted by block, lane, s; and per-block quotas."""
    slots, quotas = [], []
    for block, roads in enumerate(m.spawn_roads):
        lanes = [int(lane) for r in roads for lane in m.road_lanes[r, : m.road_n[r]]]
        total = float(sum(m.lane_len[lane] for lane in lanes))
        quota = math.floor(math.floor(total / slot_spacing_m) * density)
        if far_block_m is not None:
            # MetaDrive skips a block whose box corner nearest the origin is beyond 200 m.
            x0, y0, x1, y1 = _block_extent(m, block, 1.0)
            near = min(abs(x0), abs(x1)) ** 2 + min(abs(y0), abs(y1)) ** 2
            if near > far_block_m**2:
                quota = 0
        count = 0
        for lane in sorted(lanes):
            dest = int(bool(m.road_negative[m.lane_road[lane]]))
            s = 0.0
            # 1e-6 m: a 30-m exit built in floating point is 30.000000001 m, not 31 slots' worth.
            while s < m.lane_len[lane] - 1e-6:
                keep = not (block == 0 and s < first_block_drop_m)
                slots.append((lane, s, block, dest, keep))
                count += 1
                s += slot_spacing_m
        if quota > count:
            raise ValueError(
                f"build_traffic_tables: block {block} of a {m.scenario} map has {count} spawn "
                f"slots but its quota floor(floor({total:.1f} m / {slot_spacing_m} m) x "
                f"{density}) is {quota}; lower density or slot_spacing_m."
            )
        quotas.append(quota)
    return slots, quotas


def _check_slots(m: RoadMap, slots: list[tuple[int, float, int, int, bool]]) -> None:
    """No two slots' largest bodies overlap (oriented boxes, separating axes)."""
    lanes = np.array([s[0] for s in slots])
    s = np.array([s[1] for s in slots])
    xy, heading = pose_xp(np, m.lane_kind[lanes], m.lane_geom[lanes], s, 0.0 * s)
    half = np.array([0.5 * MAX_BODY_LENGTH_M, 0.5 * MAX_BODY_WIDTH_M])
    tree = cKDTree(xy)
    for i, j in tree.query_pairs(2.0 * float(np.hypot(*half))):
        if _boxes_overlap_np(xy[i], heading[i], xy[j], heading[j], half):
            raise ValueError(
                f"build_traffic_tables: spawn slots on {m.lane_name(int(lanes[i]))} at s = "
                f"{s[i]:.1f} m and {m.lane_name(int(lanes[j]))} at s = {s[j]:.1f} m overlap "
                f"(bodies of {MAX_BODY_LENGTH_M} x {MAX_BODY_WIDTH_M} m); raise slot_spacing_m."
            )


def _boxes_overlap_np(c1, h1, c2, h2, half) -> bool:
    axes = [np.array([math.cos(h), math.sin(h)]) for h in (h1, h2)]
    axes += [np.array([-a[1], a[0]]) for a in axes[:2]]
    d = c2 - c1
    for ax in axes:
        r = 0.0
        for h in (h1, h2):
            u = np.array([math.cos(h), math.sin(h)])
            v = np.array([-u[1], u[0]])
            r += half[0] * abs(u @ ax) + half[1] * abs(v @ ax)
        if abs(d @ ax) >= r - 1e-6:
            return False
    return True


def _slot_clear(m: RoadMap, cl: Clusters, slots: list) -> list[bool]:
    """Per slot: its largest body, widened by ``SPAWN_CLEARANCE_M``, touches no cluster."""
    reach = 0.5 * MAX_BODY_LENGTH_M + SPAWN_CLEARANCE_M
    out = []
    for lane, s, *_ in slots:
        spans = [(lo, hi) for lo, hi, _ in cl.lane_clusters[lane]]
        length = m.lane_len[lane]
        for nxt in m.lane_succ[lane]:
            if nxt >= 0:
                spans += [(lo + length, hi + length) for lo, hi, _ in cl.lane_clusters[nxt]]
        for prv in m.lane_pred[lane]:
            if prv >= 0:
                back = m.lane_len[prv]
                spans += [(lo - back, hi - back) for lo, hi, _ in cl.lane_clusters[prv]]
        out.append(all(hi < s - reach or lo > s + reach for lo, hi in spans))
    return out


def _pad(lists: list[list], width: int, fill, dtype) -> np.ndarray:
    out = np.full((len(lists), max(width, 1)), fill, dtype)
    for i, row in enumerate(lists):
        out[i, : len(row)] = row
    return out


def build_traffic_tables(
    maps: list[RoadMap],
    *,
    density: float = 0.3,
    slot_spacing_m: float = 10.0,
    first_block_drop_m: float = 15.0,
    far_block_m: float | None = None,
    zone_margin_m: float = 0.5,
    sample_step_m: float = 0.5,
    cluster_gap_m: float = MAX_BODY_LENGTH_M + 3.0,
    pad_lanes: int | None = None,
    pad_clusters: int | None = None,
) -> TrafficTables:
    """Spawn slots, quotas and junction clusters of a bank's maps, padded and stacked.

    Args:
        maps: the bank's host maps (``generate_maps(config)``), in bank order.
        density: fraction of a block's 10-m units that get a vehicle (MetaDrive: 0.3).
        slot_spacing_m: slot spacing along each spawn lane, m (MetaDrive: 10).
        first_block_drop_m: drawn slots of block 0 with s below this are dropped, m (15).
        far_block_m: None spawns in every block; 200.0 reproduces MetaDrive's rule that skips a
            block whose bounding box's nearest corner is farther than 200 m from the origin.
        zone_margin_m: each zone interval is widened by this at both ends, m.
        sample_step_m: centreline sampling step of the zone search, m.
        cluster_gap_m: zones on a lane closer than this form one cluster (no stop between), m.
        pad_lanes: lane axis size; must equal the bank's (None: the largest lane count, the
            ``build_bank`` default).
        pad_clusters: cluster axis size (None: the largest cluster count).

    Returns:
        ``TrafficTables`` (device arrays).

    Raises:
        ValueError: a bad setting, overlapping spawn slots or a quota above a block's slots.
    """
    if not maps:
        raise ValueError("build_traffic_tables: no maps given.")
    if not 0.0 <= density <= 1.0:
        raise ValueError(f"build_traffic_tables: density must be in [0, 1], got {density}.")
    if slot_spacing_m <= MAX_BODY_LENGTH_M:
        raise ValueError(
            f"build_traffic_tables: slot_spacing_m = {slot_spacing_m} m must exceed the longest "
            f"body, {MAX_BODY_LENGTH_M} m."
        )
    for name, value in (("zone_margin_m", zone_margin_m), ("sample_step_m", sample_step_m)):
        if not (math.isfinite(value) and 0.0 < value <= 2.0):
            raise ValueError(f"build_traffic_tables: {name} must be in (0, 2] m, got {value}.")
    if not (math.isfinite(cluster_gap_m) and cluster_gap_m >= MAX_BODY_LENGTH_M):
        raise ValueError(
            f"build_traffic_tables: cluster_gap_m = {cluster_gap_m} m must be at least the "
            f"longest body, {MAX_BODY_LENGTH_M} m (a vehicle must fit between two clusters)."
        )
    num_lanes = max(m.num_lanes for m in maps)
    L = num_lanes if pad_lanes is None else pad_lanes
    if num_lanes > L:
        raise ValueError(f"build_traffic_tables: pad_lanes = {L} < the maps' {num_lanes} lanes.")
    num_blocks = max(len(m.blocks) for m in maps)

    per_map = []
    for m in maps:
        slots, quotas = _spawn_slots(m, density, slot_spacing_m, first_block_drop_m, far_block_m)
        _check_slots(m, slots)
        cl = build_clusters(
            m, zone_margin_m=zone_margin_m, sample_step_m=sample_step_m, cluster_gap_m=cluster_gap_m
        )
        chains = cluster_chains(m, cl, cluster_gap_m)
        clear = _slot_clear(m, cl, slots)
        for block, quota in enumerate(quotas):
            free = sum(1 for sl, ok in zip(slots, clear, strict=True) if sl[2] == block and ok)
            if quota > free:
                raise ValueError(
                    f"build_traffic_tables: block {block} of a {m.scenario} map has {free} spawn "
                    f"slots clear of its junctions but a quota of {quota}; lower density."
                )
        per_map.append((m, slots, quotas, cl, clear, chains))

    S = max(len(p[1]) for p in per_map)
    C = max(1, max(len(p[3].cluster_lane) for p in per_map))
    if pad_clusters is not None:
        if pad_clusters < C:
            raise ValueError(f"build_traffic_tables: pad_clusters = {pad_clusters} < {C} needed.")
        C = pad_clusters
    Kc = max(1, max(len(c) for p in per_map for c in p[3].lane_clusters))
    F = max(1, max((len(f) for p in per_map for f in p[3].cluster_foes), default=1))
    Jc = max(1, max((len(c) for p in per_map for k in p[5][0] for c in k), default=1))
    grid_rows = [sorted({s[0] for s in p[1]}) for p in per_map]
    P = max(len(r) for r in grid_rows)
    K = max(
        math.ceil(max(m.lane_len[r] for r in rows) / slot_spacing_m)
        for m, rows in zip(maps, grid_rows, strict=True)
    )
    num_maps = len(maps)
    i32, f32 = np.int32, np.float32
    out = {
        "slot_lane": np.full((num_maps, S), -1, i32),
        "slot_s": np.zeros((num_maps, S), f32),
        "slot_block": np.full((num_maps, S), num_blocks, i32),
        "slot_dest": np.zeros((num_maps, S), i32),
        "slot_keep": np.zeros((num_maps, S), bool),
        "slot_clear": np.zeros((num_maps, S), bool),
        "slot_row": np.zeros((num_maps, S), i32),
        "slot_col": np.zeros((num_maps, S), i32),
        "grid_lane": np.full((num_maps, P), -1, i32),
        "grid_s": np.zeros((num_maps, P, K), f32),
        "block_start": np.zeros((num_maps, num_blocks), i32),
        "block_quota": np.zeros((num_maps, num_blocks), i32),
        "num_slots": np.zeros((num_maps,), i32),
        "lane_cluster": np.full((num_maps, L, Kc, 2), np.inf, f32),
        "lane_cluster_id": np.full((num_maps, L, Kc), -1, i32),
        "cluster_foe": np.full((num_maps, C, F), -1, i32),
        "cluster_foe_out": np.full((num_maps, C, F), -np.inf, f32),
        "cluster_lane": np.full((num_maps, C), -1, i32),
        "cluster_class": np.ones((num_maps, C), i32),
        "lane_div_end": np.zeros((num_maps, L), f32),
        "lane_sibling": np.full((num_maps, L, 2), -1, i32),
        "chain_member": np.full((num_maps, 2, C, Jc), -1, i32),
        "chain_exit_lane": np.full((num_maps, 2, C), -1, i32),
        "chain_exit_s": np.zeros((num_maps, 2, C), f32),
        "chain_gap_m": np.asarray(cluster_gap_m, f32),
    }
    # Far pad for grid rows: increasing beyond any lane, so padded slots sort last.
    out["grid_s"][:] = 1e4 + slot_spacing_m * np.arange(K, dtype=f32)
    for i, (m, slots, quotas, cl, clear, chains) in enumerate(per_map):
        n = len(slots)
        out["num_slots"][i] = n
        rows = {lane: r for r, lane in enumerate(grid_rows[i])}
        out["grid_lane"][i, : len(rows)] = grid_rows[i]
        col = {}
        for j, (lane, s, block, dest, keep) in enumerate(slots):
            c = col.get(lane, 0)
            col[lane] = c + 1
            out["slot_lane"][i, j], out["slot_s"][i, j] = lane, s
            out["slot_block"][i, j], out["slot_dest"][i, j] = block, dest
            out["slot_keep"][i, j], out["slot_clear"][i, j] = keep, clear[j]
            out["slot_row"][i, j], out["slot_col"][i, j] = rows[lane], c
            out["grid_s"][i, rows[lane], c] = s
        blocks = np.array([s[2] for s in slots])
        nb = len(m.blocks)
        out["block_start"][i, :nb] = np.searchsorted(blocks, np.arange(nb))
        out["block_start"][i, nb:] = n
        out["block_quota"][i, :nb] = quotas
        nl = m.num_lanes
        for lane, rows_l in enumerate(cl.lane_clusters):
            for k, (lo, hi, c) in enumerate(rows_l):
                out["lane_cluster"][i, lane, k] = (lo, hi)
                out["lane_cluster_id"][i, lane, k] = c
        nc = len(cl.cluster_lane)
        out["cluster_foe"][i, :nc] = _pad(cl.cluster_foes, F, -1, i32)
        out["cluster_foe_out"][i, :nc] = _pad(cl.cluster_foe_out, F, -np.inf, f32)
        out["cluster_lane"][i, :nc] = cl.cluster_lane
        out["cluster_class"][i, :nc] = cl.cluster_class
        out["lane_div_end"][i, :nl] = cl.lane_div_end
        out["lane_sibling"][i, :nl] = _pad([s[:2] for s in cl.lane_sibling], 2, -1, i32)
        members, exit_lane, exit_s = chains
        for k in range(2):
            out["chain_member"][i, k, :nc] = _pad(members[k], Jc, -1, i32)
            out["chain_exit_lane"][i, k, :nc] = exit_lane[k]
            out["chain_exit_s"][i, k, :nc] = exit_s[k]
    return TrafficTables(**{k: jnp.asarray(v) for k, v in out.items()})
