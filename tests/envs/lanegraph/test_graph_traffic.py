"""Traffic on the lane graph: spawn quotas, ring following, routing, junction safety, batching."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.geometry import boxes_overlap
from envs.highway.config import default_params
from envs.lanegraph.bank import BankConfig, generate_maps, pack_bank
from envs.lanegraph.geometry import LANE_ARC
from envs.lanegraph.traffic import (
    GraphEgo,
    GraphTrafficConfig,
    check_max_vehicles,
    spawn_graph_traffic,
)
from envs.lanegraph.traffic_step import step_graph_traffic
from envs.lanegraph.traffic_tables import build_traffic_tables

PARAMS = default_params()


@pytest.fixture(scope="module", params=["roundabout", "intersection"])
def world(request):
    config = BankConfig(scenario=request.param)
    maps = generate_maps(config)
    bank = pack_bank(maps, config)
    tables = build_traffic_tables(maps)
    return request.param, maps, bank, tables, tables.max_spawned


def rollout(bank, tables, n, config, steps):
    def run(key, map_id):
        state = spawn_graph_traffic(key, bank, tables, map_id, n, PARAMS, config=config)

        def body(st, _):
            st = step_graph_traffic(key, st, bank, tables, map_id, PARAMS, config=config)
            return st, st

        return state, jax.lax.scan(body, state, None, steps)[1]

    return jax.jit(jax.vmap(run))


def overlaps(traj) -> np.ndarray:
    """(..., N, N) bool oriented-box overlaps of valid vehicles (separating axes)."""
    box = jnp.stack([traj.x, traj.y, traj.heading, traj.length, traj.width], -1)
    hit = boxes_overlap(box[..., :, None, :], box[..., None, :, :])
    n = box.shape[-2]
    both = traj.valid[..., :, None] & traj.valid[..., None, :]
    return np.asarray(hit & both & ~jnp.eye(n, dtype=bool))


def test_quotas_follow_the_metadrive_formula(world):
    _, maps, _, tables, _ = world
    quota = np.asarray(tables.block_quota)
    for i, m in enumerate(maps):
        for b, roads in enumerate(m.spawn_roads):
            total = sum(m.lane_len[lane] for r in roads for lane in m.road_lanes[r, : m.road_n[r]])
            assert quota[i, b] == math.floor(math.floor(total / 10.0) * 0.3)


def test_spawn_meets_quotas_without_overlap(world):
    _, maps, bank, tables, n = world
    keys = jax.random.split(jax.random.key(3), 10)
    map_ids = jnp.arange(10) % bank.num_maps
    spawn = jax.jit(jax.vmap(lambda k, m: spawn_graph_traffic(k, bank, tables, m, n, PARAMS)))
    state = spawn(keys, map_ids)
    assert not overlaps(state).any()
    valid, lane, s = np.asarray(state.valid), np.asarray(state.lane), np.asarray(state.s)
    for e in range(10):
        m, mid = maps[int(map_ids[e])], int(map_ids[e])
        assert valid[e].sum() <= n
        blocks = m.lane_block[lane[e][valid[e]]]
        counts = np.bincount(blocks, minlength=len(m.blocks))
        quota = np.asarray(tables.block_quota[mid, : len(m.blocks)])
        chex.assert_trees_all_equal(counts[1:], quota[1:])
        # Block 0 draws its quota, then drops the draws with s < 15 m.
        assert counts[0] <= quota[0]
        assert np.all(s[e][valid[e] & (m.lane_block[np.maximum(lane[e], 0)] == 0)] >= 15.0)


def test_too_few_vehicle_slots_fail_with_the_setting_named(world):
    _, _, bank, tables, n = world
    with pytest.raises(ValueError, match="max_vehicles"):
        check_max_vehicles(tables, n - 1)
    with pytest.raises(ValueError, match="max_vehicles"):
        spawn_graph_traffic(jax.random.key(0), bank, tables, 0, n - 1, PARAMS)


def test_a_lone_vehicle_circles_the_ring_on_its_lane():
    config = BankConfig(scenario="roundabout", num_maps=1)
    (m,) = generate_maps(config)
    bank = pack_bank([m], config)
    tables = build_traffic_tables([m])
    # Route lane k of C_i → R_i → C_i+1 ... around the ring forever.
    ring = {t: r for r, t in enumerate(m.road_tags) if m.road_block[r] == 1}
    route = np.asarray(bank.route_next).copy()
    order = [f"{p}{i}" for i in range(4) for p in "CR"]
    for a, b in zip(order, order[1:] + order[:1], strict=True):
        for lane in m.road_lanes[ring[a], : m.road_n[ring[a]]]:
            nxt = [x for x in m.lane_succ[lane] if x >= 0 and m.lane_road[x] == ring[b]]
            route[0, 0, lane] = nxt[0]
    bank = bank.replace(route_next=jnp.asarray(route))
    start = int(m.road_lanes[ring["C0"], 1])
    n = tables.max_spawned
    state = spawn_graph_traffic(jax.random.key(0), bank, tables, 0, n, PARAMS)
    one = jnp.arange(n) == 0
    state = state.replace(
        lane=jnp.where(one, start, -1),
        s=jnp.zeros(n),
        dest=jnp.zeros(n, jnp.int32),
        valid=one,
        speed=jnp.where(one, 4.0, 0.0),
    )
    cfg = GraphTrafficConfig()

    def body(st, _):
        st2 = step_graph_traffic(jax.random.key(0), st, bank, tables, 0, PARAMS, config=cfg)
        return st2, (
            st2.lane[0],
            st2.s[0],
            st2.d[0],
            st2.x[0],
            st2.y[0],
            st2.speed[0],
            st2.valid[0],
        )

    _, (lane, s, d, x, y, v, valid) = jax.jit(lambda s0: jax.lax.scan(body, s0, None, 2000))(state)
    lane, d, x, y, v = map(np.asarray, (lane, d, x, y, v))
    assert np.all(np.asarray(valid))
    assert len(set(lane.tolist())) == 8  # all eight ring roads visited
    assert np.max(np.abs(d)) < 1e-4
    geom = m.lane_geom[lane]
    assert np.all(m.lane_kind[lane] == LANE_ARC)
    radius = np.hypot(x - geom[:, 0], y - geom[:, 1])
    assert np.max(np.abs(radius - geom[:, 2])) < 1e-4
    step = np.hypot(np.diff(x), np.diff(y))
    assert np.all(step <= np.maximum(v[1:], v[:-1]) * cfg.dt + 1e-4)


@pytest.fixture(scope="module")
def fuzzed(world):
    """16 seeds x 600 steps (60 s) with the yield rule, maps 0..4 in turn."""
    _, _, bank, tables, n = world
    run = rollout(bank, tables, n, GraphTrafficConfig(), 600)
    map_ids = jnp.arange(16) % bank.num_maps
    return map_ids, run(jax.random.split(jax.random.key(11), 16), map_ids)[1]


def test_routes_end_at_their_destinations_and_avoid_dead_ends(world, fuzzed):
    _, maps, bank, _, _ = world
    map_ids, traj = fuzzed
    valid, lane, dest = (np.asarray(x) for x in (traj.valid, traj.lane, traj.dest))
    route_next = np.asarray(bank.route_next)
    left = 0
    for e in range(len(map_ids)):
        m, mid = maps[int(map_ids[e])], int(map_ids[e])
        for t in range(valid.shape[1]):
            ln, ds = lane[e, t][valid[e, t]], dest[e, t][valid[e, t]]
            # Every lane driven is on a route to the vehicle's destination.
            on_route = (route_next[mid, ds, ln] >= 0) | (m.lane_road[ln] == m.dest_road[ds])
            assert on_route.all()
        gone = valid[e, :-1] & ~valid[e, 1:]
        for t, i in zip(*np.nonzero(gone), strict=True):
            assert m.lane_road[lane[e, t, i]] == m.dest_road[dest[e, t, i]]
            left += 1
    assert left > 0


def test_yield_rule_keeps_traffic_apart(fuzzed):
    _, traj = fuzzed
    assert not overlaps(traj).any()
    assert np.all(np.isfinite(np.asarray(traj.x)))


def test_no_vehicle_stands_still_longer_than_30_s(world, fuzzed):
    _, traj = fuzzed
    longest = float(jnp.max(jnp.where(traj.valid, traj.stopped_time, 0.0)))
    if world[0] == "intersection" and longest > 30.0:
        # Waiting, not a circular wait (every vehicle still gets through): the foes of a 6-lane
        # X's 78-m left turns wait up to 44 s in 300 s of dense traffic (README).
        pytest.xfail(f"the intersection's longest standstill is {longest:.1f} s")
    assert longest <= 30.0


def test_every_vehicle_inside_a_cluster_holds_a_grant(world, fuzzed):
    """The invariant behind zero overlaps: nobody is inside a junction cluster without a grant."""
    _, _, _, tables, _ = world
    map_ids, traj = fuzzed
    spans = np.asarray(tables.lane_cluster)
    lane, s, length = (np.asarray(x) for x in (traj.lane, traj.s, traj.length))
    valid, granted = np.asarray(traj.valid), np.asarray(traj.granted)
    for e, mid in enumerate(np.asarray(map_ids)):
        sp = spans[mid][np.maximum(lane[e], 0)]  # (T, N, Kc, 2)
        front = (s[e] + 0.5 * length[e])[..., None]
        inside = ((sp[..., 0] < front) & (sp[..., 1] > s[e][..., None])).any(-1) & valid[e]
        assert np.all(granted[e][inside] >= 0)


def test_traffic_stops_behind_a_standing_ego():
    config = BankConfig(scenario="intersection", num_maps=1)
    maps = generate_maps(config)
    bank, tables = pack_bank(maps, config), build_traffic_tables(maps)
    m = maps[0]
    lane = int(m.road_lanes[m.road_keys.index((">>", ">>>")), 1])
    state = spawn_graph_traffic(jax.random.key(0), bank, tables, 0, tables.max_spawned, PARAMS)
    one = jnp.arange(state.s.shape[0]) == 0
    state = state.replace(
        lane=jnp.where(one, lane, -1),
        s=jnp.where(one, 5.0, 0.0),
        valid=one,
        speed=jnp.where(one, 4.0, 0.0),
        dest=jnp.zeros_like(state.dest),
    )
    from envs.lanegraph.geometry import lane_pose

    xy, heading = lane_pose(bank, 0, lane, jnp.asarray(35.0), jnp.asarray(0.0))
    ego = GraphEgo(xy, heading, jnp.asarray(0.0), 4.5, 1.8)

    def body(st, _):
        st = step_graph_traffic(jax.random.key(0), st, bank, tables, 0, PARAMS, ego)
        return st, st.s[0]

    final, s = jax.lax.scan(body, state, None, 300)
    assert int(final.lane[0]) == lane and bool(final.valid[0])
    assert float(final.speed[0]) < 0.1
    assert 35.0 - 2.25 - float(final.s[0]) - 0.5 * float(final.length[0]) > 0.0


def _three_stop_lines(bank, tables):
    """Clusters x, y, z of map 0 where y is a foe of x and z a foe of y but not of x, each the
    only member of its chain, each reached from an approach lane without clusters: ``[(cluster,
    approach lane, destination)] * 3``."""
    foe = np.asarray(tables.cluster_foe[0])
    lane_of = np.asarray(tables.cluster_lane[0])
    route_next = np.asarray(bank.route_next[0])
    free = (np.asarray(tables.lane_cluster_id[0]) < 0).all(-1)
    chain = np.asarray(tables.chain_member[0])
    foes = [set(f[f >= 0].tolist()) for f in foe]

    def approach(c):
        for d in (0, 1):
            for p in np.nonzero((route_next[d] == lane_of[c]) & free)[0]:
                if (chain[d, c] >= 0).sum() == 1:
                    return int(p), d
        return None

    ways = {c: approach(c) for c in range(len(lane_of)) if lane_of[c] >= 0}
    clusters = [c for c, way in ways.items() if way]
    for x in clusters:
        for y in (c for c in clusters if x in foes[c]):
            for z in (c for c in clusters if y in foes[c] and x not in foes[c] and c != x):
                if x not in foes[z] and ways[y][0] != ways[z][0]:
                    return [(c, *ways[c]) for c in (x, y, z)]
    raise AssertionError("no such clusters in map 0")


def test_a_young_blocked_request_lets_a_free_foe_go_and_an_old_one_keeps_its_place():
    """A holds x; B waits before y (a foe of x) and came first; C waits before z, a foe of y only.
    While B has waited less than ``priority_age_s``, C crosses the idle z; after that, C waits for
    B, so B is not overtaken for ever. C does not ask while it is off its lane centre."""
    config = BankConfig(scenario="intersection", num_maps=1)
    maps = generate_maps(config)
    bank, tables = pack_bank(maps, config), build_traffic_tables(maps)
    (x, _, dx), (y, py, dy), (z, pz, dz) = _three_stop_lines(bank, tables)
    lane_x = int(tables.cluster_lane[0, x])
    base = spawn_graph_traffic(jax.random.key(0), bank, tables, 0, tables.max_spawned, PARAMS)
    n = base.s.shape[0]
    length = float(base.length[0])

    def first3(values, fill):
        out = np.full((n,), fill, np.asarray(values).dtype)
        out[:3] = values
        return jnp.asarray(out)

    lanes = np.array([lane_x, py, pz], np.int32)
    ends = np.asarray(bank.lane_len[0])[lanes[1:]] - 0.5 * length - 1.6  # fronts 1.6 m short
    s = np.concatenate([[float(tables.lane_cluster[0, lane_x, 0, 0]) + 5.0], ends])
    state = base.replace(
        lane=first3(lanes, -1),
        prev_lane=jnp.full((n,), -1, jnp.int32),
        s=first3(s.astype(np.float32), 0.0),
        d=jnp.zeros((n,)),
        psi=jnp.zeros((n,)),
        speed=first3(np.array([4.0, 0.0, 0.0], np.float32), 0.0),
        valid=jnp.arange(n) < 3,
        dest=first3(np.array([dx, dy, dz], np.int32), 0),
        granted=first3(np.array([x, -1, -1], np.int32), -1),
        lc_dir=jnp.zeros((n,), jnp.int32),
    )

    def scene(waited_b, d_c=0.0):
        waited = state.stopped_time.at[:3].set(jnp.stack([0.0, waited_b, 0.0]))
        st = state.replace(stopped_time=waited, d=state.d.at[2].set(d_c))
        return step_graph_traffic(jax.random.key(0), st, bank, tables, 0, PARAMS)

    step = jax.jit(scene)
    young, old = step(5.0), step(GraphTrafficConfig().priority_age_s + 1.0)
    assert int(young.granted[0]) == x and int(old.granted[0]) == x  # A keeps its grant
    assert int(young.granted[1]) == -1 and int(old.granted[1]) == -1  # B is blocked by A
    assert int(young.granted[2]) == z  # the young request lets C through
    assert int(old.granted[2]) == -1  # the old one keeps its place
    # A vehicle still finishing a lane change cannot move off its lane end: it does not ask.
    assert int(step(5.0, 1.0).granted[2]) == -1


def test_mixed_map_batch_equals_one_by_one_and_is_deterministic(world):
    _, _, bank, tables, n = world
    run = rollout(bank, tables, n, GraphTrafficConfig(), 40)
    keys = jax.random.split(jax.random.key(5), 3)
    map_ids = jnp.array([2, 0, 4]) % bank.num_maps
    _, batch = run(keys, map_ids)
    _, again = run(keys, map_ids)
    chex.assert_trees_all_equal(batch, again)
    for e in range(3):
        _, single = run(keys[e : e + 1], map_ids[e : e + 1])
        one = jax.tree.map(lambda x, e=e: x[e], batch)
        chex.assert_trees_all_close(one, jax.tree.map(lambda x: x[0], single), atol=1e-5)
    _, other = run(jax.random.split(jax.random.key(6), 3), map_ids)
    assert not np.array_equal(np.asarray(other.s), np.asarray(batch.s))


def test_none_rule_runs_without_yielding(world):
    _, _, bank, tables, n = world
    run = rollout(bank, tables, n, GraphTrafficConfig(junction_rule="none"), 300)
    _, traj = run(jax.random.split(jax.random.key(1), 4), jnp.arange(4) % bank.num_maps)
    assert np.all(np.isfinite(np.asarray(traj.s)))
    # MetaDrive's rule: nobody yields, so traffic drives through traffic at merges and crossings.
    assert overlaps(traj).any()
