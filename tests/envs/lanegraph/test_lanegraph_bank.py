"""Map banks: default builds, determinism, route tables, overlap rejection and settings errors."""

from __future__ import annotations

import collections

import jax
import numpy as np
import pytest

from envs.lanegraph import BankConfig, build_bank, builders, generate_maps, pack_bank
from envs.lanegraph import assembly as assembly_module
from envs.lanegraph.network import lane_ends

SCENARIOS = ("roundabout", "intersection")


@pytest.fixture(scope="module", params=SCENARIOS)
def built(request):
    config = BankConfig(scenario=request.param)
    maps = generate_maps(config)
    return config, maps, pack_bank(maps, config)


def host(bank, name, i):
    return np.asarray(getattr(bank, name))[i]


def reference_hops(bank, i, dest):
    """Roads-to-go to ``dest`` by a breadth-first search over roads joined by lane successors."""
    num_roads, lane_road = int(bank.num_roads[i]), host(bank, "lane_road", i)
    succ = host(bank, "lane_succ", i)
    pred_roads = collections.defaultdict(set)
    for lane in range(int(bank.num_lanes[i])):
        for s in succ[lane][succ[lane] >= 0]:
            pred_roads[lane_road[s]].add(lane_road[lane])
    hops = np.full(num_roads, -1)
    hops[dest] = 0
    queue = collections.deque([dest])
    while queue:
        r = queue.popleft()
        for p in sorted(pred_roads[r]):
            if hops[p] < 0:
                hops[p] = hops[r] + 1
                queue.append(p)
    return hops


def follow(bank, i, c, lane):
    """Lanes visited along ``route_next[c]`` from ``lane`` to the route's end."""
    nxt, path = host(bank, "route_next", i)[c], [int(lane)]
    while nxt[path[-1]] >= 0:
        path.append(int(nxt[path[-1]]))
        assert len(path) <= len(nxt), "route cycles"
    return path


def test_default_banks_have_five_maps_and_the_documented_shapes(built):
    config, maps, bank = built
    assert bank.num_maps == 5
    L, R = max(m.num_lanes for m in maps), max(m.num_roads for m in maps)
    assert bank.lane_geom.shape == (5, L, 6) and bank.lane_succ.shape == (5, L, 3)
    assert bank.road_lanes.shape == (5, R, 6) and bank.route_next.shape == (5, 2, L)
    assert set(np.asarray(bank.map_lane_num).tolist()) <= {4, 5, 6}
    widths = np.asarray(bank.map_lane_width)
    assert ((widths >= 3.0) & (widths <= 4.5)).all()
    sequence = [0, *([2, 1] if config.scenario == "roundabout" else [3, 1]) * 2]
    assert (np.asarray(bank.block_kind) == sequence).all()
    for i, m in enumerate(maps):  # padding rows are marked
        assert (host(bank, "lane_kind", i)[m.num_lanes :] == -1).all()
        assert (host(bank, "road_n", i)[m.num_roads :] == 0).all()


def test_the_default_bank_is_deterministic(built):
    config, _, bank = built
    again = build_bank(config.scenario)
    for x, y in zip(jax.tree.leaves(bank), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(x, y)


def test_another_seed_gives_other_maps():
    for scenario in SCENARIOS:
        a, b = build_bank(scenario, num_maps=2, seed=1), build_bank(scenario, num_maps=2, seed=2)
        assert not np.array_equal(a.route_length, b.route_length)
        assert a.lane_geom.shape != b.lane_geom.shape or not np.array_equal(
            a.lane_geom, b.lane_geom
        )


def test_route_next_agrees_with_an_independent_breadth_first_search(built):
    _, maps, bank = built
    for i in range(bank.num_maps):
        lane_road, succ = host(bank, "lane_road", i), host(bank, "lane_succ", i)
        route_next, route_lc = host(bank, "route_next", i), host(bank, "route_lc", i)
        for c in (0, 1):
            dest = int(host(bank, "dest_road", i)[c])
            hops = reference_hops(bank, i, dest)
            for lane in range(int(bank.num_lanes[i])):
                r, nxt = lane_road[lane], route_next[c, lane]
                if r == dest or hops[r] < 0:
                    assert nxt == -1 and route_lc[c, lane] == 0
                    continue
                assert nxt >= 0 and hops[lane_road[nxt]] == hops[r] - 1
                if route_lc[c, lane] == 0:
                    assert nxt in succ[lane]
                else:  # no successor on the next route road: change toward a lane that has one
                    assert not any(lane_road[s] == lane_road[nxt] for s in succ[lane] if s >= 0)
                    side = host(bank, "lane_right" if route_lc[c, lane] > 0 else "lane_left", i)
                    assert route_next[c, side[lane]] == nxt


def test_the_ego_route_from_its_spawn_reaches_the_final_road(built):
    _, maps, bank = built
    for i, m in enumerate(maps):
        spawn = int(bank.ego_spawn_lane[i])
        assert host(bank, "lane_road", i)[spawn] == 0 and host(bank, "lane_idx", i)[spawn] == 2
        path = follow(bank, i, 0, spawn)
        roads = list(dict.fromkeys(host(bank, "lane_road", i)[path].tolist()))
        num = int(bank.ego_route_num[i])
        assert roads == host(bank, "ego_route", i)[:num].tolist()
        final = int(bank.final_lane[i])
        final_road = int(host(bank, "dest_road", i)[0])
        assert roads[-1] == final_road == host(bank, "lane_road", i)[final]
        assert host(bank, "lane_right", i)[final] == -1  # the rightmost lane (MetaDrive's arrival)
        assert m.road_keys[final_road] == m.blocks[-1].sockets[0][0]
        cum = host(bank, "ego_route_cum", i)
        road_length = host(bank, "road_length", i)[roads]
        np.testing.assert_allclose(np.diff(cum[: num + 1]), road_length, atol=1e-4)  # float32
        assert cum[-1] == pytest.approx(float(bank.route_length[i]))


def test_class_one_routes_leave_the_map_at_the_start(built):
    _, maps, bank = built
    for i, m in enumerate(maps):
        _, end, _, h1 = lane_ends(m)
        exit_road = int(host(bank, "dest_road", i)[1])
        assert m.road_keys[exit_road] == ("->>", "->")
        starts = np.flatnonzero(host(bank, "route_next", i)[1] >= 0)
        # Every incoming arm (an oncoming road no lane leads into) has a way out at the start.
        for r in np.flatnonzero(m.road_negative):
            lanes = m.road_lanes[r, : m.road_n[r]]
            if (m.lane_pred[lanes] < 0).all() and r != exit_road:
                assert set(lanes) <= set(starts), m.road_tags[r]
        for lane in starts:
            last = follow(bank, i, 1, lane)[-1]
            assert host(bank, "lane_road", i)[last] == exit_road
            np.testing.assert_allclose(end[last, 0], 0.0, atol=1e-9)
            assert np.cos(h1[last]) == pytest.approx(-1.0)


def test_no_route_enters_a_dead_end(built):
    _, maps, bank = built
    for i, m in enumerate(maps):
        succ = host(bank, "lane_succ", i)
        dead = {lane for lane in range(m.num_lanes) if (succ[lane] < 0).all()}
        assert dead, "the unused exits are dead ends"
        for c in (0, 1):
            dest = int(host(bank, "dest_road", i)[c])
            for lane in np.flatnonzero(host(bank, "route_next", i)[c] >= 0):
                path = follow(bank, i, c, lane)
                assert host(bank, "lane_road", i)[path[-1]] == dest
                assert not dead & set(path) - {path[-1]}


def test_overlap_check_finds_crossing_roundabouts_and_clears_a_clean_block():
    first = builders.first_block(4, 3.5, 70.0)
    small = builders.roundabout_block(first.roads, first.sockets[0], 1, 5.0, 15.0)
    big = builders.roundabout_block(first.roads, first.sockets[0], 1, 15.0, 45.0)
    assert not assembly_module.overlaps(small, [first])
    assert assembly_module.overlaps(big, [first, small])
    road = builders.Block("S", 9, 3.5, {})
    road.probes.append((builders.Straight((1.0, 0.0), (30.0, 0.0)), 0.0))  # along lane 0
    assert assembly_module.overlaps(road, [first])
    road.probes[0] = (builders.Straight((1.0, -60.0), (30.0, -60.0)), 0.0)
    assert not assembly_module.overlaps(road, [first])


def test_rejected_blocks_are_resampled_then_big_backtracks(monkeypatch):
    calls = []
    real = assembly_module.overlaps

    def reject_block_two_twice(block, placed):
        calls.append(block.index)
        return len(calls) in (2, 3) or real(block, placed)

    monkeypatch.setattr(assembly_module, "overlaps", reject_block_two_twice)
    maps = generate_maps(BankConfig("roundabout", num_maps=1))
    # Block 2 fails twice, so block 1 is rebuilt (its second trial), then 2, 3 and 4 follow.
    assert calls == [1, 2, 2, 1, 2, 3, 4] and maps[0].constructions == 7


def test_a_bank_that_cannot_be_built_raises_naming_the_setting(monkeypatch):
    monkeypatch.setattr(assembly_module, "overlaps", lambda block, placed: True)
    with pytest.raises(ValueError, match="max_block_constructions"):
        build_bank("intersection", num_maps=1, max_block_constructions=10)


def test_fixed_padding_gives_both_scenarios_the_same_shapes():
    pads = dict(num_maps=2, pad_lanes=320, pad_roads=64, pad_route_roads=24)
    a, b = build_bank("roundabout", **pads), build_bank("intersection", **pads)
    assert jax.tree.map(np.shape, a) == jax.tree.map(np.shape, b)
    with pytest.raises(ValueError, match="pad_lanes = 10 is too small"):
        build_bank("roundabout", num_maps=1, pad_lanes=10)


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        (dict(scenario="highway"), "scenario must be one of 'roundabout', 'intersection'"),
        (dict(num_maps=0), "num_maps must be an integer >= 1"),
        (dict(lane_counts=(4, 7)), r"lane_counts must hold lane counts in \[2, 6\]"),
        (dict(lane_counts=()), "lane_counts must be a non-empty tuple"),
        (dict(lane_width_range_m=(2.5, 4.0)), r"lane_width_range_m must be .* in \[3, 4.5\]"),
        (dict(lane_width_range_m=(4.0, 3.5)), "low <= high"),
        (dict(lane_counts=(2, 3), ego_spawn_lane=2), "ego_spawn_lane must be an integer"),
        (dict(first_block_m=5.0), "first_block_m must be a finite number > 10"),
        (dict(seed=-1), "seed must be an integer"),
        (dict(num_lanes=4), "unknown setting"),
    ],
)
def test_bad_settings_raise_a_clear_error(settings, message):
    scenario = settings.pop("scenario", "roundabout")
    with pytest.raises(ValueError, match=message):
        build_bank(scenario, **settings)


def test_small_lane_counts_build_both_scenarios():
    for scenario in SCENARIOS:
        bank = build_bank(scenario, num_maps=2, lane_counts=(2, 3), ego_spawn_lane=1)
        assert set(np.asarray(bank.map_lane_num).tolist()) <= {2, 3}
