"""Conflict zones and junction clusters of a lane graph (host side, NumPy float64).

Traffic on the lane graph moves along lanes, so two vehicles on the same lane are kept apart by
car following. Vehicles on *different* lanes can touch only where the two lanes come close:
those places are the **conflict zones**, found here once per map.

**Zones.** Every lane centreline is sampled every ``sample_step_m``. A body of at most
``MAX_BODY_LENGTH_M`` × ``MAX_BODY_WIDTH_M`` centred on a lane of radius r (∞ for straights)
lies within ``reach = W/2 + L²/(8 r)`` of the centreline (half its width plus the sagitta of its
length on the arc). Two bodies can therefore overlap only where their centrelines come within
``reach_a + reach_b`` (+ one sample step for the discretisation): the samples of lane a that close
to lane b form a zone, with an interval [s_in, s_out] on each lane widened by ``zone_margin_m``.
Pairs that never need one are skipped: lanes of the same road (parallel, at least one lane width
apart, and a body is narrower than a lane), lanes of consecutive roads (they meet side by side at
the shared node, the same parallel lanes across a road boundary) and lanes linked end to start
within two hops (the same path: car following separates them). Kinds:

* **diverge**: the two lanes start at the same point (a ring exit, the movements of one X
  approach lane); the vehicles come from one lane in single file, so car following across the
  sibling lanes handles them (``lane_div_end``, ``lane_sibling``);
* **merge** (end at the same point) and **cross**: the yield rule's business.

**Clusters.** On each lane the merge and cross zones closer than ``cluster_gap_m`` (the longest
body plus stopping room) form one cluster: a vehicle may stop before a cluster, never inside one.
Cluster A (lane a) and cluster B (lane b) are **foes** when a zone between a and b has its a-side
in A and its b-side in B: vehicles inside A and B at the same time could touch, vehicles inside
foe-free clusters cannot. The traffic step (``envs.lanegraph.traffic_step``) keeps every pair of
foes from being held at once.

**Priority class** per cluster: 0 on the ring of a roundabout (C_i, R_i roads), 1 elsewhere.
Vehicles bound for a class-0 cluster go first; within a class, first come first served.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial import cKDTree

from envs.highway.config import VEHICLE_TYPES
from envs.lanegraph.geometry import LANE_ARC, pose_xp
from envs.lanegraph.network import RoadMap, lane_ends

ZONE_MERGE, ZONE_DIVERGE, ZONE_CROSS = 0, 1, 2
SAME_POINT_M = 0.1  # two lane ends within this are one node point (MetaDrive's 0.1 m)
MAX_BODY_LENGTH_M = max(length for length, _ in VEHICLE_TYPES)
MAX_BODY_WIDTH_M = max(width for _, width in VEHICLE_TYPES)


@dataclasses.dataclass
class Zone:
    """One conflict zone between lanes a < b: intervals [s_in, s_out] on each, m."""

    a: int
    b: int
    a_in: float
    a_out: float
    b_in: float
    b_out: float
    kind: int


@dataclasses.dataclass
class Clusters:
    """The clusters of one map.

    Attributes:
        zones: every zone of the map.
        lane_clusters: per lane, its clusters as (s_in, s_out, cluster id), sorted by s_in.
        cluster_lane: (C,) lane of each cluster.
        cluster_span: (C, 2) [s_in, s_out] on that lane, m.
        cluster_foes: per cluster, the foe cluster ids (sorted).
        cluster_foe_out: per cluster and foe (same order), the farthest zone end on the foe's
            side, in the foe lane's coordinates (m): a vehicle in the foe whose rear is past it
            can no longer touch this cluster.
        cluster_class: (C,) priority class (0 ring, 1 other).
        lane_div_end: (L,) how far the diverge zones reach along each lane from its start, m
            (0 without one).
        lane_sibling: per lane, the other lanes starting at the same point.
    """

    zones: list[Zone]
    lane_clusters: list[list[tuple[float, float, int]]]
    cluster_lane: np.ndarray
    cluster_span: np.ndarray
    cluster_foes: list[list[int]]
    cluster_foe_out: list[list[float]]
    cluster_class: np.ndarray
    lane_div_end: np.ndarray
    lane_sibling: list[list[int]]


def _samples(m: RoadMap, step: float):
    counts = np.maximum(2, np.ceil(m.lane_len / step).astype(int) + 1)
    lane_of = np.repeat(np.arange(m.num_lanes), counts)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    k = np.arange(lane_of.size) - first[lane_of]
    s_of = m.lane_len[lane_of] * k / (counts[lane_of] - 1)
    xy, _ = pose_xp(np, m.lane_kind[lane_of], m.lane_geom[lane_of], s_of, 0.0 * s_of)
    return lane_of, k, s_of, xy, counts


def body_reach_m(m: RoadMap) -> np.ndarray:
    """(L,) farthest a body point can lie from its lane's centreline, m (width/2 + sagitta)."""
    radius = np.where(m.lane_kind == LANE_ARC, np.abs(m.lane_geom[:, 2]), np.inf)
    return 0.5 * MAX_BODY_WIDTH_M + MAX_BODY_LENGTH_M**2 / (8.0 * radius)


def _linked(m: RoadMap) -> np.ndarray:
    """(L, L) bool: lane pairs that never need a zone (linked within two hops, consecutive
    roads)."""
    n = m.num_lanes
    succ = np.zeros((n, n), bool)
    for k in range(m.lane_succ.shape[1]):
        a = np.flatnonzero(m.lane_succ[:, k] >= 0)
        succ[a, m.lane_succ[a, k]] = True
    two = succ | ((succ.astype(np.int32) @ succ.astype(np.int32)) > 0)
    roads = np.zeros((m.num_roads, m.num_roads), bool)
    a, b = np.nonzero(succ)
    roads[m.lane_road[a], m.lane_road[b]] = True
    roads |= roads.T
    return two | two.T | roads[m.lane_road[:, None], m.lane_road[None, :]]


def conflict_zones(m: RoadMap, zone_margin_m: float, sample_step_m: float) -> list[Zone]:
    """The conflict zones of a map (see the module docstring)."""
    lane_of, k, s_of, xy, counts = _samples(m, sample_step_m)
    reach = body_reach_m(m)
    start, end, _, _ = lane_ends(m)
    linked = _linked(m)
    radius = 2.0 * float(reach.max()) + sample_step_m
    pairs = cKDTree(xy).query_pairs(radius, output_type="ndarray").astype(np.int64).reshape(-1, 2)
    la, lb = lane_of[pairs[:, 0]], lane_of[pairs[:, 1]]
    dist = np.hypot(*(xy[pairs[:, 0]] - xy[pairs[:, 1]]).T)
    keep = (m.lane_road[la] != m.lane_road[lb]) & (dist < reach[la] + reach[lb] + sample_step_m)
    pairs, la, lb = pairs[keep], la[keep], lb[keep]
    swap = la > lb
    pairs[swap] = pairs[swap][:, ::-1]
    la, lb = np.minimum(la, lb), np.maximum(la, lb)
    order = np.lexsort((pairs[:, 0], lb, la))
    pairs, la, lb = pairs[order], la[order], lb[order]
    zones = []
    bounds = np.flatnonzero((np.diff(la) != 0) | (np.diff(lb) != 0)) + 1
    for group in np.split(np.arange(la.size), bounds):
        if group.size == 0:
            continue
        a, b = int(la[group[0]]), int(lb[group[0]])
        if linked[a, b]:
            continue
        ia, ib = pairs[group, 0], pairs[group, 1]
        ua = np.unique(ia)
        cuts = np.flatnonzero(np.diff(ua) > 1) + 1
        for run in np.split(ua, cuts):
            partners = ib[np.isin(ia, run)]
            ka, kb = k[run], k[partners]
            merge = (
                np.hypot(*(end[a] - end[b])) < SAME_POINT_M
                and ka.max() == counts[a] - 1
                and kb.max() == counts[b] - 1
            )
            diverge = np.hypot(*(start[a] - start[b])) < SAME_POINT_M and ka.min() == 0
            kind = ZONE_MERGE if merge else (ZONE_DIVERGE if diverge else ZONE_CROSS)
            zones.append(
                Zone(
                    a,
                    b,
                    float(s_of[run].min()) - zone_margin_m,
                    float(s_of[run].max()) + zone_margin_m,
                    float(s_of[partners].min()) - zone_margin_m,
                    float(s_of[partners].max()) + zone_margin_m,
                    kind,
                )
            )
    return zones


def _ring_lanes(m: RoadMap) -> np.ndarray:
    ring_road = np.array(
        [
            m.blocks[m.road_block[r]].kind == "O" and tag[:1] in ("C", "R") and tag[1:].isdigit()
            for r, tag in enumerate(m.road_tags)
        ],
        bool,
    )
    return ring_road[m.lane_road]


def build_clusters(
    m: RoadMap,
    *,
    zone_margin_m: float = 0.5,
    sample_step_m: float = 0.5,
    cluster_gap_m: float = MAX_BODY_LENGTH_M + 3.0,
) -> Clusters:
    """Zones, clusters, foes, priority classes and diverge tables of one map."""
    zones = conflict_zones(m, zone_margin_m, sample_step_m)
    per_lane: list[list[tuple[float, float, int]]] = [[] for _ in range(m.num_lanes)]
    div_end = np.zeros(m.num_lanes)
    for z, zone in enumerate(zones):
        for lane, lo, hi in ((zone.a, zone.a_in, zone.a_out), (zone.b, zone.b_in, zone.b_out)):
            if zone.kind == ZONE_DIVERGE:
                div_end[lane] = max(div_end[lane], hi)
            else:
                per_lane[lane].append((lo, hi, z))
    lane_clusters: list[list[tuple[float, float, int]]] = []
    zone_cluster: dict[tuple[int, int], int] = {}  # (zone, lane) -> cluster
    cluster_lane, cluster_span = [], []
    for lane, rows in enumerate(per_lane):
        rows.sort()
        mine: list[list] = []
        for lo, hi, z in rows:
            if mine and lo < mine[-1][1] + cluster_gap_m:
                mine[-1][1] = max(mine[-1][1], hi)
                mine[-1][2].append(z)
            else:
                mine.append([lo, hi, [z]])
        out = []
        for lo, hi, ids in mine:
            c = len(cluster_lane)
            cluster_lane.append(lane)
            cluster_span.append((lo, hi))
            for z in ids:
                zone_cluster[(z, lane)] = c
            out.append((lo, hi, c))
        lane_clusters.append(out)
    foes: list[dict[int, float]] = [{} for _ in cluster_lane]
    for z, zone in enumerate(zones):
        if zone.kind == ZONE_DIVERGE:
            continue
        ca, cb = zone_cluster[(z, zone.a)], zone_cluster[(z, zone.b)]
        foes[ca][cb] = max(foes[ca].get(cb, -math.inf), zone.b_out)
        foes[cb][ca] = max(foes[cb].get(ca, -math.inf), zone.a_out)
    ring = _ring_lanes(m)
    cluster_lane_arr = np.asarray(cluster_lane, np.int64)
    start, _, _, _ = lane_ends(m)
    sibling = []
    for lane in range(m.num_lanes):
        same = np.flatnonzero(np.hypot(*(start - start[lane]).T) < SAME_POINT_M)
        sibling.append([int(x) for x in same if x != lane and m.lane_road[x] != m.lane_road[lane]])
    return Clusters(
        zones=zones,
        lane_clusters=lane_clusters,
        cluster_lane=cluster_lane_arr,
        cluster_span=np.asarray(cluster_span, np.float64).reshape(-1, 2),
        cluster_foes=[sorted(f) for f in foes],
        cluster_foe_out=[[f[k] for k in sorted(f)] for f in foes],
        cluster_class=np.where(ring[cluster_lane_arr], 0, 1) if cluster_lane else np.zeros(0, int),
        lane_div_end=div_end,
        lane_sibling=sibling,
    )


def cluster_chains(
    m: RoadMap, cl: Clusters, cluster_gap_m: float, max_members: int = 8
) -> tuple[list[list[list[int]]], np.ndarray, np.ndarray]:
    """Per destination class and cluster: the chain a vehicle entering the cluster must hold.

    The chain of cluster c for class k is c and every cluster that follows it along class k's
    route (``route_next[k]``) less than ``cluster_gap_m`` after the chain so far: a vehicle
    cannot wait between them, so it enters them together. The chain's exit is where it ends, in
    the coordinates of the lane it ends on (the box rule checks that a vehicle fits there).

    Returns:
        ``(members, exit_lane, exit_s)``: ``members[k][c]`` the cluster ids (c first),
        ``exit_lane`` (2, C) int and ``exit_s`` (2, C) float, m.
    """
    num = len(cl.cluster_lane)
    members = [[[] for _ in range(num)] for _ in range(2)]
    exit_lane = np.full((2, num), -1, np.int64)
    exit_s = np.zeros((2, num))
    for k in range(2):
        for c in range(num):
            lane = int(cl.cluster_lane[c])
            rows = cl.lane_clusters[lane]
            pos = next(i for i, row in enumerate(rows) if row[2] == c)
            chain, end, offset = [c], rows[pos][1], 0.0
            pos += 1
            for _ in range(4 * max_members):
                if pos < len(rows):
                    lo, hi, nxt = rows[pos]
                    if lo + offset - end >= cluster_gap_m or len(chain) == max_members:
                        break
                    chain.append(nxt)
                    end = max(end, hi + offset)
                    pos += 1
                    continue
                if offset + m.lane_len[lane] - end >= cluster_gap_m:
                    break
                nxt_lane = int(m.route_next[k, lane])
                if nxt_lane < 0:
                    break
                offset += m.lane_len[lane]
                lane, rows, pos = nxt_lane, cl.lane_clusters[nxt_lane], 0
            members[k][c] = chain
            # The exit, on the lane where the chain ends (past its end if it overhangs).
            while end - offset > m.lane_len[lane] and m.route_next[k, lane] >= 0:
                offset += m.lane_len[lane]
                lane = int(m.route_next[k, lane])
            exit_lane[k, c], exit_s[k, c] = lane, end - offset
    return members, exit_lane, exit_s
