"""Ego localization on the route and its events on roundabout and intersection map banks."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.geometry import box_corners
from envs.highway.config import HighwayConfig
from envs.junction.events import (
    arrived,
    centred_touch_s,
    out_of_road,
    time_limit_steps,
    touches_line,
)
from envs.junction.route import RouteLocation, initial_location, localize
from envs.lanegraph import LINE_BROKEN, LINE_CONTINUOUS, LINE_SIDE, build_bank
from envs.lanegraph.bank import BLOCK_CODES
from envs.lanegraph.geometry import LANE_ARC, pose_xp, project_xp, wrap_to_pi

SCENARIOS = ("roundabout", "intersection")
EGO_LENGTH_M = HighwayConfig().ego_length_m
EGO_WIDTH_M = HighwayConfig().ego_width_m
BATCH = 24  # every batched call is padded to this size: one compile per bank
WALK_STEP_M = 1.0


def evaluate(bank, map_id, route_idx, xy, heading):
    """Localization, out-of-road flags and arrival of an ego box centred at ``xy``."""
    loc = localize(bank, map_id, route_idx, xy, heading)
    corners = box_corners(
        xy[0], xy[1], heading, jnp.float32(EGO_LENGTH_M), jnp.float32(EGO_WIDTH_M)
    )
    return loc, out_of_road(bank, map_id, loc, corners, heading), arrived(bank, map_id, xy)


def walk(bank, map_id, xy_seq, heading_seq):
    """``evaluate`` along a pose sequence, feeding each route index into the next call."""

    def step(route_idx, pose):
        loc, events, arrival = evaluate(bank, map_id, route_idx, *pose)
        return loc.route_idx, (loc, events, arrival)

    return jax.lax.scan(step, jnp.int32(0), (xy_seq, heading_seq))[1]


def footprint_touches(bank, map_id, xy, heading, num_candidates):
    corners = box_corners(
        xy[0], xy[1], heading, jnp.float32(EGO_LENGTH_M), jnp.float32(EGO_WIDTH_M)
    )
    return touches_line(bank, map_id, corners, num_candidates)


@pytest.fixture(scope="module")
def banks():
    return {sc: build_bank(sc, num_maps=2, seed=0) for sc in SCENARIOS}


@pytest.fixture(scope="module")
def host(banks):
    return {sc: jax.tree.map(np.asarray, bank) for sc, bank in banks.items()}


@pytest.fixture(scope="module")
def fns():
    """Module-wide jitted callables (jit caches one program per bank shape)."""
    return {
        "evaluate": jax.jit(jax.vmap(evaluate, in_axes=(None, 0, 0, 0, 0))),
        "evaluate_one": jax.jit(evaluate),
        "initial_location": jax.jit(initial_location),
        "walk": jax.jit(jax.vmap(walk, in_axes=(None, 0, 0, 0))),
        "touch_culled": jax.jit(
            jax.vmap(lambda b, m, xy, h: footprint_touches(b, m, xy, h, 24), (None, 0, 0, 0))
        ),
        "touch_all": jax.jit(
            jax.vmap(lambda b, m, xy, h: footprint_touches(b, m, xy, h, None), (None, 0, 0, 0))
        ),
    }


# ---------------------------------------------------------------------------------------------
# Host helpers.


def pose(nb, m, lane, s, d=0.0):
    """World (xy (2,), heading) of (s, d) on ``lane`` of map ``m``, float64 from the bank rows."""
    xy, heading = pose_xp(np, nb.lane_kind[m, lane], nb.lane_geom[m, lane].astype(np.float64), s, d)
    return xy, float(wrap_to_pi(np, heading))


def route_roads(nb, m):
    return nb.ego_route[m, : nb.ego_route_num[m]]


def road_lanes(nb, m, road):
    return nb.road_lanes[m, road, : nb.road_n[m, road]]


def run_batch(fn, bank, rows):
    """Call a batched ``evaluate`` on rows (map_id, route_idx, xy, heading), padded to BATCH."""
    assert len(rows) <= BATCH
    padded = rows + [rows[-1]] * (BATCH - len(rows))
    maps = jnp.asarray([r[0] for r in padded], jnp.int32)
    idx = jnp.asarray([r[1] for r in padded], jnp.int32)
    xy = jnp.asarray(np.array([r[2] for r in padded]), jnp.float32)
    heading = jnp.asarray([r[3] for r in padded], jnp.float32)
    out = jax.tree.map(np.asarray, fn(bank, maps, idx, xy, heading))
    return jax.tree.map(lambda x: x[: len(rows)], out)


def event_cases(nb):
    """Hand-placed poses (§3.8.7): (name, map, route_idx, xy, heading, expected flags)."""
    cases = []
    for m in range(nb.num_lanes.shape[0]):
        roads = route_roads(nb, m)
        width = float(nb.map_lane_width[m])
        # A bend's curb: the centre 0.3 m inside the SIDE line of the first curved route road's
        # rightmost lane, so the box (half width 0.93 m) straddles it; the lane centre is the
        # control. (On the line itself d_route = n·w exactly, the edge of out_of_route.)
        q_bend = next(
            q
            for q, r in enumerate(roads)
            if nb.lane_kind[m, road_lanes(nb, m, r)[-1]] == LANE_ARC
            and nb.lane_lines[m, road_lanes(nb, m, r)[-1], 1] == LINE_SIDE
        )
        curb = road_lanes(nb, m, roads[q_bend])[-1]
        half = 0.5 * float(nb.lane_len[m, curb])
        cases.append(("bend curb", m, q_bend, *pose(nb, m, curb, half, 0.3 - 0.5 * width), "touch"))
        cases.append(("bend lane centre", m, q_bend, *pose(nb, m, curb, half), "clear"))
        # A footprint edge whose middle is 0.1 m over a right turn's inner curb while all four
        # corners stay more than 0.05 m outside it: the tightest curb radius ρ < 16 m of the route.
        bulge = [
            (float(nb.lane_geom[m, lane, 2]) - 0.5 * width, q, lane)
            for q, r in enumerate(roads)
            for lane in road_lanes(nb, m, r)[-1:]
            if nb.lane_kind[m, lane] == LANE_ARC
            and nb.lane_geom[m, lane, 4] < 0
            and nb.lane_lines[m, lane, 1] == LINE_SIDE
        ]
        rho, q_turn, lane = min(bulge)
        assert rho < 16.0
        # On a right turn the radius is r + d: the edge's middle lies at ρ − 0.1.
        d_centre = -0.5 * width - 0.1 + 0.5 * EGO_WIDTH_M
        xy, heading = pose(nb, m, lane, 0.5 * float(nb.lane_len[m, lane]), d_centre)
        corners = np.asarray(
            box_corners(*map(jnp.float32, (*xy, heading, EGO_LENGTH_M, EGO_WIDTH_M)))
        )
        centre = nb.lane_geom[m, lane, :2]
        assert (np.linalg.norm(corners - centre, axis=-1) > rho + 0.05).all()
        cases.append(("curb under an edge", m, q_turn, xy, heading, "touch"))
        # Straddling the BROKEN line between lanes 1 and 2: on a ring road (C/R of an O block) in
        # the roundabout, on the first block's straight in the intersection.
        o_block = np.flatnonzero(nb.block_kind[m] == BLOCK_CODES["O"])
        q_ring = next(
            (
                q
                for q, r in enumerate(roads)
                if nb.road_block[m, r] in o_block
                and nb.lane_lines[m, road_lanes(nb, m, r)[0], 0] == LINE_CONTINUOUS
            ),
            1,
        )
        lane1 = road_lanes(nb, m, roads[q_ring])[1]
        assert nb.lane_lines[m, lane1, 1] == LINE_BROKEN
        half = 0.5 * float(nb.lane_len[m, lane1])
        cases.append(("broken line", m, q_ring, *pose(nb, m, lane1, half, -0.5 * width), "clear"))
        # The oncoming carriageway beside the first block, heading along the route.
        neg = np.flatnonzero(nb.road_negative[m] & (nb.road_block[m] == 0))
        oncoming = neg[np.argmax(nb.road_length[m, neg])]
        lane = road_lanes(nb, m, oncoming)[1]
        xy, heading = pose(nb, m, lane, 0.5 * float(nb.lane_len[m, lane]))
        cases.append(("oncoming", m, 1, xy, float(wrap_to_pi(np, heading + math.pi)), "off_lane"))
        # 1 m left of lane 0's left edge (over the yellow line, on the oncoming lane 0) and 1 m
        # right of the rightmost lane's right edge (over the curb) on the first block's straight.
        first = road_lanes(nb, m, roads[1])
        half = 0.5 * float(nb.lane_len[m, first[0]])
        left = pose(nb, m, first[0], half, 0.5 * width + 1.0)
        right = pose(nb, m, first[-1], half, -0.5 * width - 1.0)
        cases.append(("left of route", m, 1, *left, "out_of_route"))
        cases.append(("right of route", m, 1, *right, "out_of_route"))
        # Arrival: 2 m before the end on the rightmost and on lane 0 of the final road, 6 m before.
        final = int(nb.final_lane[m])
        final_len = float(nb.lane_len[m, final])
        final_road = road_lanes(nb, m, nb.lane_road[m, final])
        q_last = len(roads) - 1
        cases.append(("final rightmost", m, q_last, *pose(nb, m, final, final_len - 2), "arrive"))
        cases.append(
            ("final lane 0", m, q_last, *pose(nb, m, final_road[0], final_len - 2), "arrive")
        )
        cases.append(("6 m before end", m, q_last, *pose(nb, m, final, final_len - 6), "clear"))
    return cases


# ---------------------------------------------------------------------------------------------
# Tests.


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_spawn_pose_localizes_on_the_spawn_lane_in_the_road_and_not_arrived(
    banks, host, fns, scenario
):
    bank, nb = banks[scenario], host[scenario]
    rows = []
    for m in range(bank.num_maps):
        lane = int(nb.ego_spawn_lane[m])
        rows.append((m, 0, *pose(nb, m, lane, float(nb.ego_spawn_s[m]))))
    loc, events, arrival = run_batch(fns["evaluate"], bank, rows)
    np.testing.assert_array_equal(loc.lane, nb.ego_spawn_lane)
    np.testing.assert_array_equal(loc.route_idx, 0)
    assert loc.on_lane.all()
    np.testing.assert_allclose(loc.s, nb.ego_spawn_s, atol=1e-3)
    np.testing.assert_allclose(loc.d, 0.0, atol=1e-3)
    np.testing.assert_allclose(loc.s_route, nb.ego_spawn_s, atol=1e-3)
    # Spawn lane index 2 from the left: d_route is 2.5 lane widths.
    np.testing.assert_allclose(loc.d_route, 2.5 * nb.map_lane_width, atol=1e-3)
    for name, flag in events.items():
        assert not flag.any(), name
    assert not arrival.any()
    # initial_location is localize from route road 0.
    m = bank.num_maps - 1
    xy, heading = rows[m][2:]
    first = fns["initial_location"](bank, m, jnp.asarray(xy, jnp.float32), jnp.float32(heading))
    assert int(first.lane) == int(nb.ego_spawn_lane[m]) and int(first.route_idx) == 0


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_walking_the_route_middle_lanes_advances_monotonically_and_stays_on_the_road(
    banks, host, fns, scenario
):
    bank, nb = banks[scenario], host[scenario]
    seqs = []
    for m in range(bank.num_maps):
        points = []
        for r in route_roads(nb, m):
            mid = road_lanes(nb, m, r)[nb.road_n[m, r] // 2]
            length = float(nb.lane_len[m, mid])
            for s in np.linspace(0.0, length, math.ceil(length / WALK_STEP_M) + 1):
                points.append(pose(nb, m, mid, s))
        seqs.append(points)
    size = max(len(p) for p in seqs)
    xy = np.zeros((bank.num_maps, size, 2), np.float32)
    heading = np.zeros((bank.num_maps, size), np.float32)
    for m, points in enumerate(seqs):
        points = points + [points[-1]] * (size - len(points))  # the last pose repeated
        xy[m] = [p[0] for p in points]
        heading[m] = [p[1] for p in points]
    loc, events, arrival = jax.tree.map(
        np.asarray,
        fns["walk"](bank, jnp.arange(bank.num_maps), jnp.asarray(xy), jnp.asarray(heading)),
    )
    for m, points in enumerate(seqs):
        n = len(points)
        idx, s_route = loc.route_idx[m, :n], loc.s_route[m, :n]
        assert (np.diff(idx) >= 0).all() and (np.diff(idx) <= 2).all()
        assert idx[0] == 0 and idx[-1] == nb.ego_route_num[m] - 1
        assert set(range(nb.ego_route_num[m])) - set(idx.tolist()) <= {
            q
            for q, r in enumerate(route_roads(nb, m))
            if nb.road_length[m, r] < 4.0  # a road shorter than the 4-m end margin may be skipped
        }
        assert np.diff(s_route).min() >= -0.5, np.diff(s_route).min()
        assert abs(s_route[-1] - nb.route_length[m]) < 1.0
        assert loc.on_lane[m, :n].all()
        for name, flag in events.items():
            assert not flag[m, :n].any(), (name, np.flatnonzero(flag[m, :n])[:5])
        # Arrived exactly over the final road's last 5 m (the walk's last road is the final road).
        last = np.asarray(seqs[m][-1][0])
        remaining = np.linalg.norm(xy[m, :n] - last, axis=-1)
        np.testing.assert_array_equal(arrival[m, :n], (idx == idx[-1]) & (remaining < 5.0 - 1e-3))


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_hand_placed_events_curb_broken_line_oncoming_out_of_route_and_arrival(
    banks, host, fns, scenario
):
    bank, nb = banks[scenario], host[scenario]
    cases = event_cases(nb)
    loc, events, arrival = run_batch(fns["evaluate"], bank, [c[1:5] for c in cases])
    for i, (name, m, q, _, _, expect) in enumerate(cases):
        flags = {k: bool(v[i]) for k, v in events.items()} | {"arrived": bool(arrival[i])}
        where = f"{scenario} map {m} {name}: {flags}"
        assert loc.route_idx[i] == q, where
        if expect == "touch":
            assert flags["touches_line"] and flags["out_of_road"], where
            assert not flags["off_lane"] and not flags["out_of_route"], where
        elif expect == "clear":
            assert not flags["out_of_road"] and not flags["arrived"], where
        elif expect == "off_lane":
            assert flags["off_lane"] and flags["out_of_road"], where
            assert not flags["touches_line"], where
        elif expect == "out_of_route":
            assert flags["out_of_route"] and flags["out_of_road"], where
            n_w = float(nb.map_lane_width[m]) * nb.road_n[m, route_roads(nb, m)[1]]
            assert abs(min(loc.d_route[i], n_w - loc.d_route[i]) + 1.0) < 1e-3, where
        elif expect == "arrive":
            assert flags["arrived"] and not flags["out_of_road"], where
    # The final road's lane 0 lies at d = (n − 1)·w from the rightmost lane (arrival's sign).
    for m in range(bank.num_maps):
        final = int(nb.final_lane[m])
        lanes = road_lanes(nb, m, nb.lane_road[m, final])
        xy, _ = pose(nb, m, lanes[0], 1.0)
        _, d = project_xp(np, nb.lane_kind[m, final], nb.lane_geom[m, final].astype(np.float64), xy)
        np.testing.assert_allclose(d, (len(lanes) - 1) * nb.map_lane_width[m], atol=1e-3)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_culled_line_test_equals_the_test_over_all_lanes(banks, host, fns, scenario):
    bank, nb = banks[scenario], host[scenario]
    rng = np.random.default_rng(1)
    num = 8 * BATCH
    # Poses within 2.5 m of a prohibited line (the footprint's half-diagonal is 2.43 m).
    lined = np.argwhere(
        nb.lane_line_body & np.isin(nb.lane_lines, (LINE_CONTINUOUS, LINE_SIDE))
    )  # (map, lane, side) rows
    maps, lanes, side = lined[rng.integers(0, len(lined), num)].T
    s = rng.uniform(-2.0, nb.lane_len[maps, lanes] + 2.0)
    d = (0.5 - side) * nb.lane_width[maps, lanes] + rng.uniform(-2.5, 2.5, num)
    xy, heading = pose_xp(np, nb.lane_kind[maps, lanes], nb.lane_geom[maps, lanes], s, d)
    heading = heading + rng.normal(0.0, 0.3, num)
    args = (bank, jnp.asarray(maps, jnp.int32), jnp.asarray(xy, jnp.float32))
    args = (*args, jnp.asarray(heading, jnp.float32))
    culled = np.asarray(fns["touch_culled"](*args))
    full = np.asarray(fns["touch_all"](*args))
    np.testing.assert_array_equal(culled, full)
    assert 0.2 < full.mean() < 0.8  # both outcomes are exercised


@pytest.mark.parametrize("dt", [0.1, 0.05, 0.2])
def test_time_limit_steps_is_the_route_length_at_4_mps(banks, host, dt):
    for scenario in SCENARIOS:
        bank, nb = banks[scenario], host[scenario]
        steps = jax.vmap(lambda m, b=bank: time_limit_steps(b, m, dt))(jnp.arange(bank.num_maps))
        expected = np.ceil(nb.route_length.astype(np.float64) / 4.0 / dt).astype(np.int32)
        np.testing.assert_array_equal(np.asarray(steps), expected)
        assert steps.dtype == jnp.int32


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_jit_vmap_over_mixed_map_ids_equals_one_by_one_calls(banks, host, fns, scenario):
    bank, nb = banks[scenario], host[scenario]
    rows = [c[1:5] for c in event_cases(nb)]
    rows = [rows[i] for i in np.random.default_rng(0).permutation(len(rows))[:BATCH]]
    batched = run_batch(fns["evaluate"], bank, rows)
    for i, (m, q, xy, heading) in enumerate(rows):
        single = fns["evaluate_one"](bank, m, q, jnp.asarray(xy, jnp.float32), jnp.float32(heading))
        flat_b = jax.tree.leaves(jax.tree.map(lambda x, i=i: x[i], batched))
        flat_s = jax.tree.leaves(jax.tree.map(np.asarray, single))
        for b, s in zip(flat_b, flat_s, strict=True):
            np.testing.assert_allclose(b, s, atol=1e-4)
    assert isinstance(batched[0], RouteLocation)
    assert len({r[0] for r in rows}) == bank.num_maps  # mixed map ids


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_route_index_advances_by_at_most_two_roads_and_never_back(banks, host, fns, scenario):
    bank, nb = banks[scenario], host[scenario]
    rows, expect = [], []
    for m in range(bank.num_maps):
        roads = route_roads(nb, m)
        # A route road q whose neighbours q − 1 … q + 3 are all at least 10 m long, so the middle
        # of each is more than 4 m (the lane-end margin) from the others.
        q = next(
            q
            for q in range(1, len(roads) - 3)
            if (nb.road_length[m, roads[q - 1 : q + 4]] >= 10).all()
        )
        for offset in (-1, 0, 1, 2, 3):
            road = roads[q + offset]
            mid = road_lanes(nb, m, road)[nb.road_n[m, road] // 2]
            rows.append((m, q, *pose(nb, m, mid, 0.5 * float(nb.lane_len[m, mid]))))
            expect.append((offset, int(mid), q))
    loc, _, _ = run_batch(fns["evaluate"], bank, rows)
    for i, (offset, mid, q) in enumerate(expect):
        where = f"{scenario} row {i} offset {offset}"
        if offset in (-1, 0, 1, 2):
            # A lane of a window road contains the centre: localized there; forward roads advance.
            assert loc.lane[i] == mid and loc.on_lane[i], where
            assert loc.route_idx[i] == q + max(offset, 0), where
        else:
            # Route road q + 3 is outside the window: nothing contains the centre, no advance.
            assert loc.route_idx[i] == q and not loc.on_lane[i], where


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_just_past_a_road_end_the_next_route_road_takes_over(banks, host, fns, scenario):
    """1 m along the lane that continues a route road's lane, the centre is localized there and
    the route index advances, although the extrapolated lane before it still contains it (the
    4-m end margin): MetaDrive's lane surface ends at the lane's end."""
    bank, nb = banks[scenario], host[scenario]
    rows, expect = [], []
    for m in range(bank.num_maps):
        roads = route_roads(nb, m)
        for q in range(len(roads) - 1):
            for lane in road_lanes(nb, m, roads[q]):
                nxt = int(nb.route_next[m, 0, lane])
                if nxt < 0 or nb.lane_road[m, nxt] != roads[q + 1] or len(rows) == BATCH:
                    continue
                xy, heading = pose(nb, m, nxt, 1.0)
                s, d = project_xp(np, nb.lane_kind[m, lane], nb.lane_geom[m, lane], xy)
                if s - nb.lane_len[m, lane] > 4.0 or abs(d) > 0.5 * nb.lane_width[m, lane]:
                    continue  # only where the lane before still contains the centre
                rows.append((m, q, xy, heading))
                expect.append((nxt, q + 1))
    assert len(rows) == BATCH
    loc, _, _ = run_batch(fns["evaluate"], bank, rows)
    for i, (lane, idx) in enumerate(expect):
        assert loc.lane[i] == lane and loc.route_idx[i] == idx and loc.on_lane[i], (scenario, i)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_lane_touch_spans_agree_with_the_footprint_test(banks, host, scenario):
    """``centred_touch_s``: at the first and last s it reports, an ego centred on the lane
    touches a prohibited line, and 1 m outside that span it does not; the lanes that touch are
    roundabout ring lanes (a ring's outer lane passing an arm's yellow line), never a lane of
    the intersection maps."""
    bank, nb = banks[scenario], host[scenario]
    spans = np.asarray(centred_touch_s(bank, EGO_LENGTH_M, EGO_WIDTH_M))
    touching = spans[..., 0] <= spans[..., 1]
    if scenario == "intersection":
        assert not touching.any()
        return
    assert touching.any()
    rows, expect = [], []
    for m, lane in zip(*np.nonzero(touching), strict=True):
        first, last = spans[m, lane]
        road = nb.lane_road[m, lane]
        assert lane == road_lanes(nb, m, road)[-1]  # the outer lane
        assert (nb.lane_lines[m, lane] == LINE_BROKEN).all()  # a ring arc R_i
        for s, touch in ((first, True), (last, True), (first - 1.0, False), (last + 1.0, False)):
            if 0.0 <= s <= nb.lane_len[m, lane]:
                rows.append((int(m), *pose(nb, m, lane, float(s))))
                expect.append(touch)
    got = [
        bool(footprint_touches(bank, m, jnp.asarray(xy, jnp.float32), jnp.float32(h), 24))
        for m, xy, h in rows
    ]
    assert got == expect
