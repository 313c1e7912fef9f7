"""From assembled blocks to one map's lane graph in the project frame (host side, float64).

``build_road_map`` mirrors every lane into the project frame (x, y) → (x, −y), numbers roads in
construction order and lanes road by road (index 0 = leftmost), and derives:

* successors/predecessors by MetaDrive's rule (a lane of a road leaving this road's end node whose
  start lies within 0.1 m of this lane's end; ``is_previous_lane_of``), then validated to
  1e-6 m and 1e-6 rad;
* per-destination routing: MetaDrive routes per road by a breadth-first search over nodes (fewest
  roads). Destination class 0 is the ego's final road (the last block's positive road); class 1
  leaves the map at the start (road ``->>``→``->``), the destination of traffic spawned on
  oncoming roads (MetaDrive's destination node is ``->>``; continuing over the 10-m entrance
  road ends the route at the map boundary). Shortest routes are unique in these maps (ties
  would go to the lowest road id);
* the ego route (spawn road ``>``→``>>`` to the final road) with MetaDrive's ``navi_distance``
  (the sum of each route road's lane ``int(n/2)`` length).

A lane with no successor on its route's next road (an X approach lane that cannot make the turn)
gets ``route_lc = ±1``, the lane-index step toward the nearest lane that can (+1 = to the right,
higher index); its ``route_next`` is the lane that lane reaches, so a vehicle arriving at the lane
end before completing the change is carried onto the route, offset laterally.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

from envs.lanegraph.builders import Block, RoadKey
from envs.lanegraph.geometry import LINE_NONE, heading_xp, pose_xp

CONNECT_TOL_M = 0.1  # MetaDrive's is_previous_lane_of tolerance
CONTINUITY_TOL_M = 1e-6
CONTINUITY_TOL_RAD = 1e-6
MAX_LINKS = 3  # successors (predecessors) per lane: 3 in an X, 2 in an O
START_ROAD: RoadKey = (">", ">>")
EXIT_ROAD: RoadKey = ("->>", "->")


@dataclasses.dataclass
class RoadMap:
    """One map's lane graph, host side, project frame (m, rad, float64).

    Lane ids run road by road in construction order; ``L`` lanes, ``R`` roads. Ragged tables are
    padded with −1. See ``MapBank`` for the field meanings; the extra fields here are for
    inspection and later builders (spawn slots, conflict zones, BEV).

    Attributes:
        blocks: the assembled blocks (MetaDrive's internal frame).
        road_keys: (R,) MetaDrive (start node, end node) per road.
        road_tags: (R,) what each road is within its block ("C0", "right2", ...).
        spawn_roads: per block, the road ids MetaDrive spawns traffic on.
        constructions: block constructions the assembly used.
    """

    scenario: str
    lane_num: int
    lane_width_m: float
    blocks: list[Block]
    road_keys: list[RoadKey]
    road_tags: list[str]
    road_lanes: np.ndarray  # (R, 6) int
    road_n: np.ndarray  # (R,)
    road_block: np.ndarray  # (R,)
    road_negative: np.ndarray  # (R,) bool
    road_length: np.ndarray  # (R,) m, lane int(n/2)
    lane_kind: np.ndarray  # (L,)
    lane_geom: np.ndarray  # (L, 6)
    lane_len: np.ndarray  # (L,) m
    lane_width: np.ndarray  # (L,) m
    lane_road: np.ndarray  # (L,)
    lane_idx: np.ndarray  # (L,)
    lane_block: np.ndarray  # (L,)
    lane_left: np.ndarray  # (L,)
    lane_right: np.ndarray  # (L,)
    lane_succ: np.ndarray  # (L, 3)
    lane_pred: np.ndarray  # (L, 3)
    lane_lines: np.ndarray  # (L, 2)
    lane_line_body: np.ndarray  # (L, 2) bool
    dest_road: np.ndarray  # (2,)
    road_next: np.ndarray  # (2, R)
    road_hops: np.ndarray  # (2, R), −1 = unreachable
    route_next: np.ndarray  # (2, L)
    route_lc: np.ndarray  # (2, L)
    ego_route: np.ndarray  # (Q,) road ids
    ego_route_cum: np.ndarray  # (Q + 1,) m
    ego_spawn_lane: int
    ego_spawn_s: float
    final_lane: int
    route_length: float
    spawn_roads: list[list[int]]
    constructions: int = 0

    @property
    def num_lanes(self) -> int:
        return int(self.lane_kind.shape[0])

    @property
    def num_roads(self) -> int:
        return len(self.road_keys)

    def lane_name(self, lane: int) -> str:
        """``"block 3 'C1' lane 2"``, for messages."""
        road = int(self.lane_road[lane])
        block = int(self.road_block[road])
        return f"block {block} '{self.road_tags[road]}' lane {int(self.lane_idx[lane])}"


def build_road_map(
    blocks: list[Block],
    scenario: str,
    ego_spawn_lane: int,
    ego_spawn_s: float,
    min_lane_length_m: float,
    constructions: int = 0,
) -> RoadMap:
    """The lane graph of an assembled map, validated.

    Args:
        blocks: first block first, from ``assembly.assemble_map``.
        scenario: "roundabout" or "intersection" (for messages).
        ego_spawn_lane: MetaDrive lane index (from the left) of the ego on road ``>``→``>>``.
        ego_spawn_s: ego spawn arc length in m.
        min_lane_length_m: every lane must be at least this long (m).
        constructions: block constructions used by the assembly (recorded).

    Raises:
        ValueError: a continuity, ring, routing or lane-length check failed.
    """
    m = _flatten(blocks, scenario)
    m.constructions = constructions
    _connect(m)
    _route(m)
    _ego(m, ego_spawn_lane, ego_spawn_s)
    _validate(m, min_lane_length_m)
    return m


def _flatten(blocks: list[Block], scenario: str) -> RoadMap:
    """Roads and lanes as arrays, mirrored into the project frame."""
    keys, tags, road_rows, n, block_of, negative, mid = [], [], [], [], [], [], []
    kind, geom, length, width, road, idx, lines, body = [], [], [], [], [], [], [], []
    for block in blocks:
        for spec in block.roads.values():
            r = len(keys)
            keys.append(spec.key)
            tags.append(spec.tag)
            n.append(len(spec.lanes))
            block_of.append(block.index)
            negative.append(spec.negative)
            mid.append(spec.lanes[len(spec.lanes) // 2].length)
            road_rows.append(list(range(len(kind), len(kind) + len(spec.lanes))))
            for k, (lane, lane_lines) in enumerate(zip(spec.lanes, spec.lines, strict=True)):
                lane_kind, lane_geom = lane.mirrored().row()
                kind.append(lane_kind)
                geom.append(lane_geom)
                length.append(lane.length)
                width.append(spec.width)
                road.append(r)
                idx.append(k)
                lines.append(lane_lines)
                # MetaDrive builds line bodies on both sides of lane 0 of a positive road and on
                # the right side of every other lane (``PGBlock.create_in_world``).
                body.append((k == 0 and not spec.negative, True))
    num_roads, num_lanes = len(keys), len(kind)
    road_lanes = np.full((num_roads, 6), -1, np.int64)
    for r, row in enumerate(road_rows):
        road_lanes[r, : len(row)] = row
    road, idx = np.array(road), np.array(idx)
    lines = np.array(lines, np.int64).reshape(num_lanes, 2)
    left = np.where(idx > 0, np.arange(num_lanes) - 1, -1)
    right = np.where(idx < np.array(n)[road] - 1, np.arange(num_lanes) + 1, -1)
    key_to_road = {key: r for r, key in enumerate(keys)}
    spawn = [[key_to_road[k] for k in [*b.respawn_roads, *b.spawn_roads]] for b in blocks]
    empty = np.zeros((2, 0), np.int64)
    return RoadMap(
        scenario=scenario,
        lane_num=len(blocks[0].roads[START_ROAD].lanes),
        lane_width_m=blocks[0].width,
        blocks=blocks,
        road_keys=keys,
        road_tags=tags,
        road_lanes=road_lanes,
        road_n=np.array(n),
        road_block=np.array(block_of),
        road_negative=np.array(negative, bool),
        road_length=np.array(mid),
        lane_kind=np.array(kind),
        lane_geom=np.array(geom, np.float64).reshape(num_lanes, 6),
        lane_len=np.array(length),
        lane_width=np.array(width),
        lane_road=road,
        lane_idx=idx,
        lane_block=np.array(block_of)[road],
        lane_left=left,
        lane_right=right,
        lane_succ=np.full((num_lanes, MAX_LINKS), -1, np.int64),
        lane_pred=np.full((num_lanes, MAX_LINKS), -1, np.int64),
        lane_lines=lines,
        lane_line_body=np.array(body, bool).reshape(num_lanes, 2) & (lines != LINE_NONE),
        dest_road=np.array([key_to_road[blocks[-1].sockets[0][0]], key_to_road[EXIT_ROAD]]),
        road_next=empty,
        road_hops=empty,
        route_next=empty,
        route_lc=empty,
        ego_route=np.zeros(0, np.int64),
        ego_route_cum=np.zeros(1),
        ego_spawn_lane=-1,
        ego_spawn_s=0.0,
        final_lane=-1,
        route_length=0.0,
        spawn_roads=spawn,
    )


def lane_ends(m: RoadMap) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Start and end points (L, 2) in m and start and end headings (L,) in rad of every lane."""
    zero = np.zeros(m.num_lanes)
    start, _ = pose_xp(np, m.lane_kind, m.lane_geom, zero, zero)
    end, _ = pose_xp(np, m.lane_kind, m.lane_geom, m.lane_len, zero)
    h0 = heading_xp(np, m.lane_kind, m.lane_geom, zero)
    h1 = heading_xp(np, m.lane_kind, m.lane_geom, m.lane_len)
    return start, end, h0, h1


def _connect(m: RoadMap) -> None:
    """Successors and predecessors (MetaDrive's 0.1-m rule over the node graph), validated."""
    start, end, h0, h1 = lane_ends(m)
    roads_from = collections.defaultdict(list)
    for r, (a, _) in enumerate(m.road_keys):
        roads_from[a].append(r)
    succ = [[] for _ in range(m.num_lanes)]
    pred = [[] for _ in range(m.num_lanes)]
    for lane in range(m.num_lanes):
        for r in roads_from[m.road_keys[m.lane_road[lane]][1]]:
            for nxt in m.road_lanes[r, : m.road_n[r]]:
                gap = float(np.hypot(*(start[nxt] - end[lane])))
                if gap >= CONNECT_TOL_M:
                    continue
                turn = abs(math.remainder(float(h0[nxt] - h1[lane]), 2 * math.pi))
                if gap > CONTINUITY_TOL_M or turn > CONTINUITY_TOL_RAD:
                    raise ValueError(
                        f"{m.scenario} map: {m.lane_name(lane)} joins {m.lane_name(nxt)} with a "
                        f"gap of {gap:.3g} m and a kink of {turn:.3g} rad (allowed: "
                        f"{CONTINUITY_TOL_M} m, {CONTINUITY_TOL_RAD} rad)."
                    )
                succ[lane].append(int(nxt))
                pred[nxt].append(lane)
    for table, links, what in (
        (m.lane_succ, succ, "successors"),
        (m.lane_pred, pred, "predecessors"),
    ):
        for lane, row in enumerate(links):
            if len(row) > MAX_LINKS:
                raise ValueError(
                    f"{m.scenario} map: {m.lane_name(lane)} has {len(row)} {what}; the bank "
                    f"holds at most {MAX_LINKS}."
                )
            table[lane, : len(row)] = row


def _route(m: RoadMap) -> None:
    """Per-destination next road (BFS, fewest roads) and next lane for every road and lane."""
    roads_from = collections.defaultdict(list)
    for r, (a, _) in enumerate(m.road_keys):
        roads_from[a].append(r)
    road_succ = [roads_from[b] for _, b in m.road_keys]
    road_pred = [[] for _ in range(m.num_roads)]
    for r, nxt in enumerate(road_succ):
        for s in nxt:
            road_pred[s].append(r)
    hops = np.full((2, m.num_roads), -1, np.int64)
    road_next = np.full((2, m.num_roads), -1, np.int64)
    route_next = np.full((2, m.num_lanes), -1, np.int64)
    route_lc = np.zeros((2, m.num_lanes), np.int64)
    for c, dest in enumerate(m.dest_road):
        hops[c, dest] = 0
        queue = collections.deque([int(dest)])
        while queue:
            r = queue.popleft()
            for p in road_pred[r]:
                if hops[c, p] < 0:
                    hops[c, p] = hops[c, r] + 1
                    queue.append(p)
        for r in range(m.num_roads):
            options = [s for s in road_succ[r] if hops[c, s] >= 0 and hops[c, s] == hops[c, r] - 1]
            if r != dest and options:
                road_next[c, r] = min(options)
                _route_lanes(m, r, int(road_next[c, r]), route_next[c], route_lc[c])
    m.road_hops, m.road_next, m.route_next, m.route_lc = hops, road_next, route_next, route_lc


def _route_lanes(m: RoadMap, road: int, nxt: int, route_next: np.ndarray, lc: np.ndarray) -> None:
    """Next lane (and mandatory lane-change direction) of every lane of ``road`` toward ``nxt``."""
    lanes = m.road_lanes[road, : m.road_n[road]]
    onward = {}
    for lane in lanes:
        hits = [s for s in m.lane_succ[lane] if s >= 0 and m.lane_road[s] == nxt]
        if hits:
            onward[int(lane)] = hits[0]
    if not onward:
        raise ValueError(
            f"{m.scenario} map: no lane of road '{m.road_tags[road]}' (block "
            f"{m.road_block[road]}) continues onto its route's next road '{m.road_tags[nxt]}'."
        )
    for lane in lanes:
        lane = int(lane)
        target = min(onward, key=lambda t: (abs(t - lane), t))
        route_next[lane] = onward[target]
        lc[lane] = int(np.sign(target - lane))


def _ego(m: RoadMap, spawn_lane: int, spawn_s: float) -> None:
    """The ego's route from ``>``→``>>`` to the final road, its length and spawn/final lanes."""
    start = m.road_keys.index(START_ROAD)
    if m.road_hops[0, start] < 0:
        raise ValueError(f"{m.scenario} map: no route from the start to the final road.")
    route = [start]
    while route[-1] != m.dest_road[0]:
        route.append(int(m.road_next[0, route[-1]]))
    m.ego_route = np.array(route)
    m.ego_route_cum = np.concatenate([[0.0], np.cumsum(m.road_length[route])])
    m.route_length = float(m.ego_route_cum[-1])
    m.ego_spawn_lane = int(m.road_lanes[start, spawn_lane])
    m.ego_spawn_s = float(spawn_s)
    final = m.dest_road[0]
    m.final_lane = int(m.road_lanes[final, m.road_n[final] - 1])


def _validate(m: RoadMap, min_lane_length_m: float) -> None:
    """Lane lengths, closed rings and routes that end where they should."""
    short = int(np.argmin(m.lane_len))
    if m.lane_len[short] < min_lane_length_m:
        raise ValueError(
            f"{m.scenario} map: {m.lane_name(short)} is {m.lane_len[short]:.3g} m long, below "
            f"min_lane_length_m = {min_lane_length_m} m."
        )
    for block in m.blocks:
        if block.kind == "O":
            _check_ring(m, block.index)
    for c, dest in enumerate(m.dest_road):
        for lane in np.flatnonzero(m.route_next[c] >= 0):
            cur, steps = int(lane), 0
            while m.route_next[c, cur] >= 0 and steps <= m.num_lanes:
                cur, steps = int(m.route_next[c, cur]), steps + 1
            if m.lane_road[cur] != dest:
                raise ValueError(
                    f"{m.scenario} map: the class-{c} route from {m.lane_name(int(lane))} ends "
                    f"on {m.lane_name(cur)}, not on its destination road."
                )
    if m.route_next[0, m.ego_spawn_lane] < 0:
        raise ValueError(f"{m.scenario} map: the ego spawn lane has no route.")


def _check_ring(m: RoadMap, block: int) -> None:
    """Lane k of C_0 → R_0 → C_1 → ... → R_3 comes back to itself after a full left turn."""
    tag_of = {t: r for r, t in enumerate(m.road_tags) if m.road_block[r] == block}
    order = [f"{p}{i}" for i in range(4) for p in "CR"]
    for k in range(m.road_n[tag_of["C0"]]):
        first = int(m.road_lanes[tag_of["C0"], k])
        cur, sweep = first, 0.0
        for hop, tag in enumerate(order):
            if m.lane_road[cur] != tag_of[tag]:
                raise ValueError(f"{m.scenario} map: block {block} ring lane {k} left the ring.")
            sweep += m.lane_geom[cur, 4] * m.lane_len[cur] / m.lane_geom[cur, 2]
            nxt_tag = order[(hop + 1) % len(order)]
            nxt = [s for s in m.lane_succ[cur] if s >= 0 and m.lane_road[s] == tag_of[nxt_tag]]
            if len(nxt) != 1:
                raise ValueError(
                    f"{m.scenario} map: block {block} ring lane {k} does not continue from "
                    f"'{tag}' into '{nxt_tag}'."
                )
            cur = int(nxt[0])
        if cur != first or abs(sweep - 2 * math.pi) > CONTINUITY_TOL_RAD:
            raise ValueError(
                f"{m.scenario} map: block {block} ring lane {k} does not close (turns "
                f"{math.degrees(sweep):.6f}°)."
            )
