"""MetaDrive 0.2.4's block builders as NumPy formulas: first block "I", straight "S", roundabout
"O" and intersection "X".

Everything here is in MetaDrive's internal frame (the physical world mirrored in y): a lane's
positive lateral points to the physical right and ``Arc.delta = +1`` (MetaDrive's ``clockwise``) is
a physical right turn. ``envs.lanegraph.network`` mirrors the result into the project frame. Lane
index 0 of a road is its leftmost lane (next to the yellow centre line), as in MetaDrive.

The construction follows ``create_pg_block_utils`` (``create_bend_straight``, ``CreateRoadFrom``,
``CreateAdverseRoad``, ``ExtendStraightLane``) and the blocks' ``_try_plug_into_previous_block``;
node names are MetaDrive's (``"{block}{ID}{part}_{road}_"``, a ``-`` prefix for the oncoming
road). Each builder also records the overlap probes MetaDrive checks (``check_lane_on_road``: a
lane sampled every metre at a lateral offset) so that ``assembly`` can reject overlapping blocks.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Any

import numpy as np

from envs.lanegraph.geometry import (
    LINE_BROKEN,
    LINE_CONTINUOUS,
    LINE_NONE,
    LINE_SIDE,
    Arc,
    Lane,
    Straight,
)

SIDEWALK_WIDTH_M = 3.0  # MetaDrive's DrivableAreaProperty.SIDEWALK_WIDTH
SIDEWALK_LINE_DIST_M = 0.6  # lane surface margin beyond each line
FIRST_ENTRANCE_M = 10.0  # FirstPGBlock.ENTRANCE_LENGTH
ROUNDABOUT_ANGLE_DEG = 60.0  # Roundabout parameter "angle" (constant)
ROUNDABOUT_EXIT_M = 30.0  # Roundabout.EXIT_PART_LENGTH in 0.2.4 (35 at MetaDrive HEAD)
INTERSECTION_RADIUS_M = 10.0  # InterSection parameter "radius" (constant)
INTERSECTION_EXIT_M = 30.0  # InterSection.EXIT_PART_LENGTH

RoadKey = tuple[str, str]
Lines = tuple[int, int]  # (left, right) line type


@dataclasses.dataclass
class RoadSpec:
    """One road: parallel lanes between two nodes, lane 0 leftmost.

    Attributes:
        start, end: node names.
        lanes: the lanes, index 0 = leftmost.
        lines: (left, right) line type per lane.
        width: lane width in m (the same for every lane of a map, as in MetaDrive).
        block: index of the block that built it.
        tag: what the road is within its block (``"C2"``, ``"right1"``, ...).
    """

    start: str
    end: str
    lanes: list[Lane]
    lines: list[Lines]
    width: float
    block: int
    tag: str

    @property
    def key(self) -> RoadKey:
        return self.start, self.end

    @property
    def negative(self) -> bool:
        """An oncoming road (MetaDrive's ``Road.is_negative_road``)."""
        return "-" in self.end


@dataclasses.dataclass
class Block:
    """A built block.

    Attributes:
        kind: "I", "S", "O" or "X".
        index: position in the block sequence (0 = first block).
        width: lane width in m.
        params: the sampled block parameters.
        roads: the block's roads, in construction order.
        sockets: (positive, negative) road keys the next block may attach to.
        respawn_roads: MetaDrive's respawn roads (incoming arms of O and X; the arm the next
            block attaches to is removed after assembly).
        spawn_roads: the other roads MetaDrive spawns traffic on (the positive roads of I and S,
            the ring arcs C_i of an O).
        probes: (lane, lateral offset in m) pairs for the overlap check.
    """

    kind: str
    index: int
    width: float
    params: dict[str, Any]
    roads: dict[RoadKey, RoadSpec] = dataclasses.field(default_factory=dict)
    sockets: list[tuple[RoadKey, RoadKey]] = dataclasses.field(default_factory=list)
    respawn_roads: list[RoadKey] = dataclasses.field(default_factory=list)
    spawn_roads: list[RoadKey] = dataclasses.field(default_factory=list)
    probes: list[tuple[Lane, float]] = dataclasses.field(default_factory=list)

    def add(self, start: str, end: str, road: tuple[list[Lane], list[Lines]], tag: str) -> RoadKey:
        lanes, lines = road
        self.roads[(start, end)] = RoadSpec(start, end, lanes, lines, self.width, self.index, tag)
        return start, end

    def probe(self, lane: Lane) -> None:
        """Record MetaDrive's ``CreateRoadFrom`` check: the outer side of ``lane`` + sidewalk."""
        self.probes.append((lane, SIDEWALK_WIDTH_M + SIDEWALK_LINE_DIST_M + self.width / 2.0))


def negate(key: RoadKey) -> RoadKey:
    """The oncoming road of ``key`` (MetaDrive's ``Road.__neg__``)."""
    start, end = key
    i = end.find("-")
    if i == -1:
        return "-" + end, "-" + start
    return end[i + 1 :], start[i + 1 :]


def node(block: int, kind: str, part: int, road: int) -> str:
    """MetaDrive's node name ``"{block}{ID}{part}_{road}_"``."""
    return f"{block}{kind}{part}_{road}_"


def create_bend_straight(
    previous: Straight, following_m: float, radius: float, angle: float, clockwise: bool
) -> tuple[Arc, Straight]:
    """An arc tangent to the end of ``previous`` and the straight tangent after it.

    Args:
        previous: the lane the bend continues.
        following_m: length of the straight after the bend in m.
        radius: bend radius in m.
        angle: sweep in rad.
        clockwise: MetaDrive's flag (internal frame): a physical right turn.
    """
    sign = 1 if clockwise else -1
    center = previous.position(previous.length, sign * radius)
    x, y = previous.lateral
    # MetaDrive's start-phase branches (kept so that phases match its values, not only mod 2π).
    if y == 0:
        start = 0.0 if x < 0 else -math.pi
    elif x == 0:
        start = math.pi / 2 if y < 0 else -math.pi / 2
    else:
        base = math.atan(y / x)
        start = base if x < 0 else (math.pi + base if y < 0 else -math.pi + base)
    end = start + angle
    if not clockwise:
        start -= math.pi
        end = start - angle
    bend = Arc((float(center[0]), float(center[1])), radius, start, end, sign)
    bend_end = bend.position(radius * angle, 0.0)
    v = bend_end - center
    v = v / math.hypot(v[0], v[1])
    heading = np.array([-v[1], v[0]]) if clockwise else np.array([v[1], -v[0]])
    following_end = bend_end + heading * following_m
    return bend, Straight(_pt(bend_end), _pt(following_end))


def create_road_from(
    lane: Lane,
    num: int,
    width: float,
    toward_smaller: bool = True,
    center: int = LINE_CONTINUOUS,
    inner: int = LINE_BROKEN,
    side: int = LINE_SIDE,
) -> tuple[list[Lane], list[Lines]]:
    """MetaDrive's ``CreateRoadFrom``: ``num`` parallel lanes from ``lane`` and their lines.

    With ``toward_smaller`` the given lane is the rightmost (last) lane and copies are added to its
    left; otherwise it is lane 0 and copies go to the right. Arcs are concentric (radius ± width).
    (With ``toward_smaller=False`` MetaDrive keeps the given lane's own left line; every caller
    here passes ``center=LINE_NONE`` for a lane whose own left line is none, which is the same.)

    Returns:
        lanes (index 0 = leftmost) and their (left, right) line types.
    """
    copies: list[tuple[Lane, Lines]] = []
    cur = lane
    for i in range(num - 1, 0, -1):
        if isinstance(cur, Straight):
            cur = cur.shifted(-width if toward_smaller else width)
        else:
            grow = (cur.delta == 1) == toward_smaller
            cur = cur.with_radius(cur.radius + width if grow else cur.radius - width)
        outer = (center, inner) if toward_smaller else (inner, side)
        copies.append((cur, outer if i == 1 else (inner, inner)))
    if toward_smaller:
        copies.reverse()
        out = [*copies, (lane, (inner if num > 1 else center, side))]
    else:
        out = [(lane, (center, inner) if num > 1 else (center, side)), *copies]
    if num == 1:
        out[-1] = (lane, (center, side))
    return [lane for lane, _ in out], [lines for _, lines in out]


def create_adverse_road(lanes: list[Lane], width: float) -> tuple[list[Lane], list[Lines]]:
    """MetaDrive's ``CreateAdverseRoad``: the oncoming road, mirrored across the centre line."""
    ref, num = lanes[-1], 2 * len(lanes)
    if isinstance(ref, Straight):
        sym: Lane = Straight(
            _pt(ref.position(ref.length, -(num - 1) * width)),
            _pt(ref.position(0.0, -(num - 1) * width)),
        )
    else:
        clockwise = ref.delta != 1
        radius = ref.radius - (num - 1) * width if clockwise else ref.radius + (num - 1) * width
        sym = Arc(ref.center, radius, ref.phi1, ref.phi0, 1 if clockwise else -1)
    return create_road_from(sym, len(lanes), width)


def first_block(num_lanes: int, width: float, length: float) -> Block:
    """MetaDrive's ``FirstPGBlock``: roads ``>``→``>>`` (10 m) and ``>>``→``>>>``, two-way.

    Lane k runs along y = k·width (internal frame); the block is ``length`` m long in total.
    """
    block = Block("I", 0, width, {"length": length})
    basic = Straight((0.0, width * (num_lanes - 1)), (FIRST_ENTRANCE_M, width * (num_lanes - 1)))
    entry = block.add(">", ">>", create_road_from(basic, num_lanes, width), "entry")
    block.add(*negate(entry), create_adverse_road(block.roads[entry].lanes, width), "-entry")
    nxt = basic.extended(length - FIRST_ENTRANCE_M)
    road = block.add(">>", ">>>", create_road_from(nxt, num_lanes, width), "first")
    block.add(*negate(road), create_adverse_road(block.roads[road].lanes, width), "-first")
    block.sockets.append((road, negate(road)))
    block.spawn_roads = [entry, road]
    return block


def straight_block(
    roads: dict[RoadKey, RoadSpec], socket: tuple[RoadKey, RoadKey], index: int, length: float
) -> Block:
    """MetaDrive's ``Straight``: extends the socket's rightmost lane by ``length`` m, two-way."""
    prev = roads[socket[0]]
    width, num = prev.width, len(prev.lanes)
    block = Block("S", index, width, {"length": length})
    lane = prev.lanes[-1].extended(length)
    road = block.add(prev.end, node(index, "S", 0, 0), create_road_from(lane, num, width), "S")
    block.probe(lane)
    adverse = create_adverse_road(block.roads[road].lanes, width)
    block.add(*negate(road), adverse, "-S")
    block.probe(adverse[0][-1])
    block.sockets.append((road, negate(road)))
    block.spawn_roads = [road]
    return block


def roundabout_block(
    roads: dict[RoadKey, RoadSpec],
    socket: tuple[RoadKey, RoadKey],
    index: int,
    radius_exit: float,
    radius_inner: float,
) -> Block:
    """MetaDrive's ``Roundabout``: 4 parts of bend-in E_i, ring arcs C_i and R_i, bend-out X_i and
    a 30-m exit T_i (i < 3, sockets 0/1/2 = right/straight/left) with its incoming road −T_i.

    Args:
        roads: every road built so far (the socket's roads among them).
        socket: (positive, negative) road keys of the previous block's socket.
        index: block index.
        radius_exit: bend radius r_e of the rightmost lane in m (MetaDrive: U[5, 15]).
        radius_inner: r_i in m (MetaDrive: U[15, 45]).
    """
    attach = roads[socket[0]]
    width, num = attach.width, len(attach.lanes)
    params = {"radius_exit": radius_exit, "radius_inner": radius_inner}
    block = Block("O", index, width, params)
    angle = math.radians(ROUNDABOUT_ANGLE_DEG)
    radius_big = (2 * num - 1) * width + radius_inner
    beneath = (2 * num - 1) * width / 2 + radius_exit
    radius_ring = beneath / math.cos(angle) - radius_exit
    bend_lines = [(LINE_NONE, LINE_NONE)] * (num - 1) + [(LINE_NONE, LINE_SIDE)]
    ring_lines = [(LINE_CONTINUOUS, LINE_BROKEN if num > 1 else LINE_NONE)]
    ring_lines += [(LINE_BROKEN, LINE_BROKEN)] * (num - 1)
    start, lanes = attach.end, attach.lanes
    for i in range(4):
        nd = lambda j, i=i: node(index, "O", i, j)
        bend, straight = create_bend_straight(lanes[-1], 10.0, radius_exit, angle, True)
        block.add(start, nd(0), (create_road_from(bend, num, width)[0], bend_lines), f"E{i}")
        block.probe(bend)
        tool = Straight(_pt(straight.position(-5.0, 0.0)), _pt(straight.position(0.0, 0.0)))
        bend, to_next = create_bend_straight(tool, 10.0, radius_big, 2 * angle - math.pi / 2, False)
        ring = block.add(nd(0), nd(1), create_road_from(bend, num, width), f"C{i}")
        block.probe(bend)
        block.spawn_roads.append(ring)
        tool = Straight(_pt(to_next.position(-5.0, 0.0)), _pt(to_next.position(0.0, 0.0)))
        bend, straight = create_bend_straight(tool, ROUNDABOUT_EXIT_M, radius_exit, angle, True)
        end = nd(2) if i < 3 else socket[1][0]
        block.add(nd(1), end, (create_road_from(bend, num, width)[0], bend_lines), f"X{i}")
        block.probe(bend)
        if i < 3:
            exit_road = block.add(nd(2), nd(3), create_road_from(straight, num, width), f"T{i}")
            block.probe(straight)
            block.sockets.append((exit_road, negate(exit_road)))
        tool = Straight(_pt(to_next.position(-6.0, 0.0)), _pt(to_next.position(0.0, 0.0)))
        bend, _ = create_bend_straight(tool, 5.0, radius_ring, math.pi - 2 * angle, False)
        ring_lanes = create_road_from(bend, num, width)[0]
        block.add(nd(1), node(index, "O", (i + 1) % 4, 0), (ring_lanes, ring_lines), f"R{i}")
        if i < 3:
            adverse = create_adverse_road(block.roads[exit_road].lanes, width)
            incoming = block.add(*negate(exit_road), adverse, f"-T{i}")
            block.probe(adverse[0][-1])
            block.respawn_roads.append(incoming)
            start, lanes = incoming[1], adverse[0]
    return block


def intersection_block(
    roads: dict[RoadKey, RoadSpec],
    socket: tuple[RoadKey, RoadKey],
    index: int,
    change_lane_num: int,
    decrease_increase: int,
) -> Block:
    """MetaDrive's ``InterSection``: 4 approaches (part 0 from the socket, parts 1..3 from the
    arms), each with left turn (+ "extra" straight), straight and right turn, and exits T_0/T_1/T_2
    (right/straight/left arms) with their incoming roads.

    Args:
        roads: every road built so far.
        socket: (positive, negative) road keys of the previous block's socket.
        index: block index.
        change_lane_num: 0 or 1, lane count change of the side roads.
        decrease_increase: 0 (decrease) or 1 (increase); forced to decrease with ≥ 4 lanes and to
            increase with ≤ 1 lane.
    """
    params = {"change_lane_num": change_lane_num, "decrease_increase": decrease_increase}
    attach = roads[socket[0]]
    width, n = attach.width, len(attach.lanes)
    block = Block("X", index, width, params)
    sign = -1 if decrease_increase == 0 else 1
    sign = 1 if n <= 1 else (-1 if n >= 4 else sign)
    m = n + sign * change_lane_num
    block.params["side_lanes"] = m
    k, radius, quarter = min(n, m), INTERSECTION_RADIUS_M, math.pi / 2
    nodes = collections.deque([node(index, "X", j, 0) for j in range(3)] + [socket[1][0]])
    start, lanes = attach.end, attach.lanes
    none3 = {"center": LINE_NONE, "inner": LINE_NONE, "side": LINE_NONE}
    for i in range(4):
        crossing = m if i in (0, 2) else n
        # Left turn from lane 0, concentric lanes to the right; an "extra" straight absorbs the
        # lane count difference where the target road is offset.
        left_radius = radius + crossing * width
        diff = m - n
        if (i in (1, 3) and diff > 0) or (i in (0, 2) and diff < 0):
            bend, extra = create_bend_straight(
                lanes[0], width * abs(diff), left_radius, quarter, False
            )
            mid = nodes[2] + "extra"
            block.add(start, mid, create_road_from(bend, k, width, False, **none3), f"left{i}")
            block.add(mid, nodes[2], create_road_from(extra, k, width, False, **none3), f"extra{i}")
        elif diff != 0:
            # Deviation from 0.2.4: there this bend keeps the radius above and ends w·|m − n|
            # inside its target lane, joined to no lane. A straight of that length before a bend
            # w·|m − n| tighter ends exactly at the target lanes' start (MetaDrive's "extra"
            # idea, placed before the bend).
            pre = lanes[0].extended(width * abs(diff))
            mid = nodes[2] + "pre"
            block.add(start, mid, create_road_from(pre, k, width, False, **none3), f"pre{i}")
            bend, _ = create_bend_straight(
                pre, INTERSECTION_EXIT_M, left_radius - width * abs(diff), quarter, False
            )
            block.add(mid, nodes[2], create_road_from(bend, k, width, False, **none3), f"left{i}")
        else:
            bend, _ = create_bend_straight(
                lanes[0], INTERSECTION_EXIT_M, left_radius, quarter, False
            )
            block.add(start, nodes[2], create_road_from(bend, k, width, False, **none3), f"left{i}")
        # Straight through: every approach lane.
        through = 2 * radius + (2 * crossing - 1) * width
        thru = [lane.extended(through) for lane in lanes]
        block.add(start, nodes[1], (thru, [(LINE_NONE, LINE_NONE)] * len(thru)), f"through{i}")
        # Right turn from the rightmost lane.
        bend, right_straight = create_bend_straight(
            lanes[-1], INTERSECTION_EXIT_M, radius, quarter, True
        )
        block.probes.append((bend, width / 2.0))
        right = create_road_from(bend, k, width, True, LINE_NONE, LINE_NONE, LINE_SIDE)
        block.add(start, nodes[0], right, f"right{i}")
        nodes.rotate(-1)
        if i == 3:
            break
        exit_num = n if i == 1 else m
        exit_key = (node(index, "X", i, 0), node(index, "X", i, 1))
        block.add(*exit_key, create_road_from(right_straight, exit_num, width), f"T{i}")
        block.probe(right_straight)
        adverse = create_adverse_road(block.roads[exit_key].lanes, width)
        incoming = block.add(*negate(exit_key), adverse, f"-T{i}")
        block.probe(adverse[0][-1])
        block.sockets.append((exit_key, incoming))
        block.respawn_roads.append(incoming)
        start, lanes = incoming[1], adverse[0]
    return block


def _pt(p: np.ndarray) -> tuple[float, float]:
    return float(p[0]), float(p[1])
