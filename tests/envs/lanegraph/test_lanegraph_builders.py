"""Block geometry against MetaDrive 0.2.4's formulas and test vectors (scenarios.md §1.3, §1.4)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from envs.lanegraph import LANE_ARC, LINE_BROKEN, LINE_CONTINUOUS, LINE_NONE, LINE_SIDE, builders
from envs.lanegraph.geometry import Arc, Straight, pose_xp, project_xp
from envs.lanegraph.network import RoadMap, build_road_map

FIRST_M = 70.0


def two_block_map(kind: str, n: int, w: float, a: float, b: float) -> RoadMap:
    """The first block and one O (r_e = a, r_i = b) or X (change = a, increase = b)."""
    first = builders.first_block(n, w, FIRST_M)
    if kind == "O":
        block = builders.roundabout_block(first.roads, first.sockets[0], 1, a, b)
    else:
        block = builders.intersection_block(first.roads, first.sockets[0], 1, int(a), int(b))
    return build_road_map([first, block], kind, min(2, n - 1), 5.0, 1.0)


def ends(m: RoadMap):
    """Start/end points and headings, evaluated here independently of ``geometry``."""
    g, arc = m.lane_geom, m.lane_kind == LANE_ARC
    out = []
    for s in (np.zeros(m.num_lanes), m.lane_len):
        r = np.where(arc, g[:, 2], 1.0)
        phi = g[:, 3] + g[:, 4] * s / r
        a_xy = g[:, :2] + r[:, None] * np.stack([np.cos(phi), np.sin(phi)], -1)
        s_xy = g[:, :2] + s[:, None] * g[:, 2:4]
        xy = np.where(arc[:, None], a_xy, s_xy)
        heading = np.where(arc, phi + g[:, 4] * math.pi / 2, np.arctan2(g[:, 3], g[:, 2]))
        out += [xy, heading]
    return out


def road(m: RoadMap, tag: str, block: int = 1) -> int:
    return next(r for r, t in enumerate(m.road_tags) if t == tag and m.road_block[r] == block)


def lanes_of(m: RoadMap, tag: str) -> np.ndarray:
    r = road(m, tag)
    return m.road_lanes[r, : m.road_n[r]]


def angle_diff(a, b):
    return np.abs(np.remainder(np.asarray(a) - b + math.pi, 2 * math.pi) - math.pi)


def assert_continuous(m: RoadMap) -> None:
    start, h0, end, h1 = ends(m)
    links = 0
    for lane, nxt in zip(*np.nonzero(m.lane_succ >= 0), strict=True):
        s = m.lane_succ[lane, nxt]
        assert np.hypot(*(end[lane] - start[s])) < 1e-5, m.lane_name(lane)
        assert angle_diff(h1[lane], h0[s]) < 1e-6, m.lane_name(lane)
        links += 1
    assert links > 0


O_GRID = list(itertools.product((4, 5, 6), (3.0, 3.75, 4.5), (5.0, 10.0, 15.0), (15.0, 30.0, 45.0)))
X_GRID = list(itertools.product((3, 4, 5, 6), (3.0, 3.75, 4.5), (0, 1), (0, 1)))


@pytest.mark.parametrize("n", [4, 5, 6])
def test_roundabout_grid_is_continuous_closes_its_ring_and_matches_the_radius_formulas(n):
    for _, w, r_e, r_i in (g for g in O_GRID if g[0] == n):
        m = two_block_map("O", n, w, r_e, r_i)  # validates continuity and ring closure itself
        assert_continuous(m)
        k = np.arange(n)
        expected = {
            "E": (r_e + (n - 1 - k) * w, 60.0, -1),
            "C": (r_i + (n + k) * w, 30.0, 1),
            "X": (r_e + (n - 1 - k) * w, 60.0, -1),
            "R": (r_e + (n + k) * w, 60.0, 1),
        }
        sweep = 0.0
        for i in range(4):
            for part, (radius, degrees, delta) in expected.items():
                lanes = lanes_of(m, f"{part}{i}")
                np.testing.assert_allclose(m.lane_geom[lanes, 2], radius, atol=1e-9)
                np.testing.assert_allclose(m.lane_len[lanes], radius * math.radians(degrees))
                # Project frame: ring arcs turn left (+1), bends right (−1).
                np.testing.assert_array_equal(m.lane_geom[lanes, 4], delta)
                if part in "CR":
                    sweep += degrees
            if i < 3:
                np.testing.assert_allclose(m.lane_len[lanes_of(m, f"T{i}")], 30.0)
        assert sweep == pytest.approx(360.0)
        # Diverge at N(i,1): lane k of C_i continues into lane k of X_i and of R_i.
        for i in range(4):
            for c, x, r in zip(
                lanes_of(m, f"C{i}"), lanes_of(m, f"X{i}"), lanes_of(m, f"R{i}"), strict=True
            ):
                assert set(m.lane_succ[c][m.lane_succ[c] >= 0]) == {x, r}


def test_intersection_grid_is_continuous_and_matches_the_radius_formulas():
    for n, w, change, increase in X_GRID:
        m = two_block_map("X", n, w, change, increase)
        assert_continuous(m)
        side = n + change * (1 if n <= 1 else (-1 if n >= 4 else (1 if increase else -1)))
        k, R = min(n, side), builders.INTERSECTION_RADIUS_M
        for i in range(4):
            crossing = side if i in (0, 2) else n
            approach = n if i in (0, 2) else side
            through = lanes_of(m, f"through{i}")
            assert len(through) == approach
            np.testing.assert_allclose(m.lane_len[through], 2 * R + (2 * crossing - 1) * w)
            right = lanes_of(m, f"right{i}")
            np.testing.assert_allclose(m.lane_geom[right, 2], R + (k - 1 - np.arange(k)) * w)
            np.testing.assert_array_equal(m.lane_geom[right, 4], -1)
            # Left turns: MetaDrive's radius (with an "extra" straight after the bend), or a
            # straight before a tighter bend where 0.2.4 leaves the turn disconnected.
            offset = 0 if side == n or f"extra{i}" in m.road_tags else abs(side - n)
            left = lanes_of(m, f"left{i}")
            radius = R + (crossing - offset + np.arange(k)) * w
            np.testing.assert_allclose(m.lane_geom[left, 2], radius)
            np.testing.assert_allclose(m.lane_len[left], radius * math.pi / 2)
            np.testing.assert_array_equal(m.lane_geom[left, 4], 1)
            for tag in (f"extra{i}", f"pre{i}"):
                if tag in m.road_tags:
                    np.testing.assert_allclose(m.lane_len[lanes_of(m, tag)], w * abs(side - n))
        # Only the rightmost min(n, m) approach lanes turn right, the leftmost min(n, m) left.
        approach = m.road_lanes[m.road_keys.index((">>", ">>>")), :n]
        for j, lane in enumerate(approach):
            roads = {m.road_tags[m.lane_road[s]] for s in m.lane_succ[lane] if s >= 0}
            assert ("right0" in roads) == (j >= n - k)
            assert bool(roads & {"left0", "pre0"}) == (j < k)
            assert "through0" in roads


def internal(block: builders.Block, tag: str) -> builders.RoadSpec:
    return next(r for r in block.roads.values() if r.tag == tag)


def check_arc(lane, center, radius, phi, delta, length, start=None, end=None):
    assert isinstance(lane, Arc)
    np.testing.assert_allclose(lane.center, center, atol=1e-3)
    assert lane.radius == pytest.approx(radius, abs=1e-3)
    np.testing.assert_allclose(np.degrees([lane.phi0, lane.phi1]), phi, atol=1e-3)
    assert lane.delta == delta
    assert lane.length == pytest.approx(length, abs=1e-3)
    if start is not None:
        np.testing.assert_allclose(lane.position(0.0, 0.0), start, atol=1e-3)
    if end is not None:
        np.testing.assert_allclose(lane.position(lane.length, 0.0), end, atol=1e-3)


def test_roundabout_reproduces_the_test_vectors_before_mirroring():
    first = builders.first_block(4, 3.5, FIRST_M)
    o = builders.roundabout_block(first.roads, first.sockets[0], 1, 10.0, 30.0)
    e0, c0, x0 = internal(o, "E0").lanes, internal(o, "C0").lanes, internal(o, "X0").lanes
    r0, r3 = internal(o, "R0").lanes, internal(o, "R3").lanes
    check_arc(e0[0], (70, 20.5), 20.5, (-90, -30), 1, 21.468, (70, 0), (87.754, 10.25))
    check_arc(e0[3], (70, 20.5), 10.0, (-90, -30), 1, 10.472, (70, 10.5), (78.660, 15.5))
    check_arc(c0[0], (125.859, -11.75), 44.0, (-210, -240), -1, 23.038, None, (103.859, 26.355))
    check_arc(c0[3], (125.859, -11.75), 54.5, (-210, -240), -1, 28.536)
    check_arc(x0[0], (93.609, 44.109), 20.5, (-60, 0), 1, 21.468, None, (114.109, 44.109))
    check_arc(x0[3], (93.609, 44.109), 10.0, (-60, 0), 1, 10.472, None, (103.609, 44.109))
    check_arc(r0[0], (115.859, 5.571), 24.0, (-240, -300), -1, 25.133)
    check_arc(r0[3], (115.859, 5.571), 34.5, (-240, -300), -1, 36.128)
    check_arc(
        r3[0], (108.538, -1.75), 24.0, (-150, -210), -1, 25.133, (87.754, -13.75), (87.754, 10.25)
    )
    t0 = internal(o, "T0").lanes[0]
    np.testing.assert_allclose(
        [t0.start, t0.end], [(114.109, 44.109), (114.109, 74.109)], atol=1e-3
    )


def test_intersection_reproduces_the_test_vectors_before_mirroring():
    first = builders.first_block(4, 3.5, FIRST_M)
    x = builders.intersection_block(first.roads, first.sockets[0], 1, 1, 0)  # m = 3
    left, right = internal(x, "left0").lanes, internal(x, "right0").lanes
    check_arc(left[0], (70, -20.5), 20.5, (-270, -360), -1, 32.201, None, (90.5, -20.5))
    check_arc(left[2], (70, -20.5), 27.5, (-270, -360), -1, 43.197)
    for lane in internal(x, "extra0").lanes:
        assert isinstance(lane, Straight) and lane.length == pytest.approx(3.5)
    np.testing.assert_allclose([internal(x, "extra0").lanes[0].start], [(90.5, -20.5)], atol=1e-3)
    np.testing.assert_allclose([internal(x, "extra0").lanes[0].end], [(90.5, -24.0)], atol=1e-3)
    for lane in internal(x, "through0").lanes:
        assert lane.length == pytest.approx(37.5) and lane.end[0] == pytest.approx(107.5)
    check_arc(right[0], (70, 20.5), 17.0, (-90, 0), 1, 26.704, (70, 3.5), (87, 20.5))
    check_arc(right[2], (70, 20.5), 10.0, (-90, 0), 1, 15.708)
    t0 = internal(x, "T0").lanes[0]
    np.testing.assert_allclose([t0.start, t0.end], [(87, 20.5), (87, 50.5)], atol=1e-3)
    # Connectivity from the first block's road >>→>>> (scenarios.md §1.4).
    m = two_block_map("X", 4, 3.5, 1, 0)
    approach = m.road_lanes[m.road_keys.index((">>", ">>>")), :4]
    want = [{"left0": 0, "through0": 0}, {"left0": 1, "through0": 1, "right0": 0}]
    want += [{"left0": 2, "through0": 2, "right0": 1}, {"through0": 3, "right0": 2}]
    for lane, expected in zip(approach, want, strict=True):
        got = {m.road_tags[m.lane_road[s]]: m.lane_idx[s] for s in m.lane_succ[lane] if s >= 0}
        assert got == expected


@pytest.mark.parametrize("kind", ["O", "X"])
def test_exits_turn_right_straight_and_left_in_the_project_frame(kind):
    m = two_block_map(kind, 4, 3.5, *((10.0, 30.0) if kind == "O" else (1, 0)))
    _, h0, _, _ = ends(m)
    entry = h0[m.road_lanes[m.road_keys.index((">>", ">>>")), 0]]
    assert entry == pytest.approx(0.0)
    for i, degrees in enumerate((-90.0, 0.0, 90.0)):
        heading = h0[lanes_of(m, f"T{i}")]
        np.testing.assert_allclose(angle_diff(heading, math.radians(degrees)), 0.0, atol=1e-9)


def test_mirroring_negates_y_and_the_lateral_offset():
    first = builders.first_block(5, 3.2, FIRST_M)
    o = builders.roundabout_block(first.roads, first.sockets[0], 1, 7.0, 20.0)
    m = build_road_map([first, o], "O", 2, 5.0, 1.0)
    lanes = [lane for b in (first, o) for r in b.roads.values() for lane in r.lanes]
    for lane_id, lane in enumerate(lanes):
        for s, d in ((0.0, 0.0), (3.0, 1.2), (lane.length, -0.7)):
            mdx = lane.position(s, -d)  # MetaDrive lateral l = −d
            xy, _ = pose_xp(np, m.lane_kind[lane_id], m.lane_geom[lane_id], np.float64(s), d)
            np.testing.assert_allclose(xy, (mdx[0], -mdx[1]), atol=1e-9)
    # Lane 0 is the leftmost: its centre is left (d > 0) of lane 1's.
    entry = m.road_lanes[0, :5]
    _, d = project_xp(np, m.lane_kind[entry[1]], m.lane_geom[entry[1]], ends(m)[0][entry[0]])
    assert d == pytest.approx(3.2)


def test_line_types_follow_metadrive():
    m = two_block_map("O", 4, 3.5, 10.0, 30.0)
    default = [
        (LINE_CONTINUOUS, LINE_BROKEN),
        (LINE_BROKEN, LINE_BROKEN),
        (LINE_BROKEN, LINE_BROKEN),
        (LINE_BROKEN, LINE_SIDE),
    ]
    bend = [(LINE_NONE, LINE_NONE)] * 3 + [(LINE_NONE, LINE_SIDE)]
    ring = [(LINE_CONTINUOUS, LINE_BROKEN)] + [(LINE_BROKEN, LINE_BROKEN)] * 3
    for tag, lines in (("E1", bend), ("X2", bend), ("C0", default), ("R3", ring), ("T1", default)):
        assert [tuple(x) for x in m.lane_lines[lanes_of(m, tag)]] == lines, tag
    assert [tuple(x) for x in m.lane_lines[m.road_lanes[0, :4]]] == default
    # Line bodies: lane 0 of a positive road both sides, other lanes their right side only.
    body = m.lane_line_body[lanes_of(m, "C0")]
    assert body.tolist() == [[True, True], [False, True], [False, True], [False, True]]
    negative = m.lane_line_body[lanes_of(m, "-T0")]
    assert not negative[:, 0].any() and negative[:, 1].all()
    x = two_block_map("X", 4, 3.5, 1, 0)
    right = x.lane_lines[lanes_of(x, "right0")]
    assert [tuple(v) for v in right] == [(LINE_NONE, LINE_NONE)] * 2 + [(LINE_NONE, LINE_SIDE)]
    for tag in ("left0", "extra0", "through0"):
        assert (x.lane_lines[lanes_of(x, tag)] == LINE_NONE).all()
        assert not x.lane_line_body[lanes_of(x, tag)].any()
