"""Traffic drives like traffic: lane changes in space, spawn gaps, fuzzed scene invariants."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from asap_jax.testing.fakes import FAST_COMPILE, fast_jit
from benchmarks.fuzz_traffic import make_chunk, zero_totals
from envs import spawn, traffic
from envs.highway.config import HighwayConfig, default_params
from envs.highway.state import Traffic
from envs.invariants import scene_violations
from envs.road import Road

CONFIG = HighwayConfig(num_blocks=2, max_vehicles=40)


@pytest.fixture(scope="module")
def env_params():
    return envs.make("highway", config=CONFIG)


def test_reproduction_ego_standing_still_keeps_traffic_on_the_road(env_params):
    # The reported reproduction: 64 resets, the ego brakes to a stand, 60 steps.
    env, params = env_params
    num_envs = 64
    _, state = fast_jit(jax.vmap(env.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(0), num_envs), params
    )

    def body(state, key):
        brake = jnp.tile(jnp.array([0.0, -1.0]), (num_envs, 1))
        _, state, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(key, num_envs), state, brake, params
        )
        return state, jax.vmap(scene_violations)(state)

    _, v = fast_jit(lambda s, k: jax.lax.scan(body, s, jax.random.split(k, 60)))(
        state, jax.random.PRNGKey(1)
    )
    assert float(jnp.max(v["off_road_m"])) < 0.0  # every body strictly inside the edges
    assert int(jnp.sum(v["traffic_overlaps"])) == 0 and bool(jnp.all(v["window_complete"]))
    max_heading = float(default_params().lane_change_max_heading_rad)
    assert float(jnp.max(v["max_rel_heading_rad"])) <= max_heading + 1e-5


def test_no_vehicle_brakes_at_the_limit_on_its_first_step(env_params):
    env, params = env_params
    num_envs = 64
    keys = jax.random.split(jax.random.PRNGKey(2), num_envs)

    @fast_jit
    def reset_and_step(keys):
        _, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
        _, after, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            keys, state, jnp.zeros((num_envs, 2)), params
        )
        return state, after

    state, after = reset_and_step(keys)
    t = state.traffic
    # Spawn gaps: bumper to bumper at least the jam distance within each lane.
    s, lane, length, valid = (np.asarray(x) for x in (t.s, t.lane, t.length, t.valid))
    for e in range(num_envs):
        for lane_id in np.unique(lane[e][valid[e]]):
            sel = valid[e] & (lane[e] == lane_id)
            order = np.argsort(s[e][sel])
            ss, ll = s[e][sel][order], length[e][sel][order]
            gaps = np.diff(ss) - 0.5 * (ll[1:] + ll[:-1])
            assert np.all(gaps >= float(params.idm_min_gap) - 1e-4)
    braking = np.asarray(after.traffic.accel)[valid]
    assert braking.min() > -float(params.idm_accel_max) - 1e-4  # milder than comfortable


def _spacing_loop(occupied, slot_s, length, lane_speed, s0, headway):
    """NumPy reference of ``spawn.spawn_spacing``, one vehicle at a time."""
    s_out, v_out = np.array(slot_s, float), np.zeros_like(slot_s, float)
    for r in range(occupied.shape[0]):
        idx = np.flatnonzero(occupied[r])
        for a, b in itertools.pairwise(idx):  # from the back forwards: push into the jam gap
            s_out[r, b] = max(slot_s[r, b], s_out[r, a] + 0.5 * (length[r, a] + length[r, b]) + s0)
        if len(idx):
            v_out[r, idx[-1]] = lane_speed[r]
        for b, a in itertools.pairwise(idx[::-1]):  # from the front backwards: speeds
            gap = s_out[r, b] - s_out[r, a] - 0.5 * (length[r, a] + length[r, b])
            v_out[r, a] = min(max((gap - s0) / headway, 0.0), lane_speed[r], v_out[r, b])
    return s_out, v_out


def test_spawn_spacing_matches_a_sequential_loop():
    rng = np.random.default_rng(0)
    lanes, k = 3, 20
    occupied = rng.uniform(size=(lanes, k)) < 0.5
    slot_s = np.tile(15.0 + 10.0 * np.arange(k), (lanes, 1))
    length = rng.choice([4.25, 4.4, 4.5, 5.8], size=(lanes, k))
    lane_speed = rng.uniform(3.0, 5.0, size=(lanes,))
    s, v = spawn.spawn_spacing(
        jnp.asarray(occupied),
        jnp.asarray(slot_s, jnp.float32),
        jnp.asarray(length, jnp.float32),
        jnp.asarray(lane_speed, jnp.float32)[:, None],
        min_gap=5.0,
        time_headway=1.5,
    )
    s_ref, v_ref = _spacing_loop(occupied, slot_s, length, lane_speed, 5.0, 1.5)
    np.testing.assert_allclose(np.asarray(s)[occupied], s_ref[occupied], atol=1e-4)
    np.testing.assert_allclose(np.asarray(v)[occupied], v_ref[occupied], atol=1e-4)


def _two_vehicle_scene(
    changer_speed: float, leader_gap: float, d0: float = 1.5, heading0: float = 0.0
) -> tuple[Road, Traffic]:
    """Vehicle 0 changing from lane 0 into lane 1 (at ``d0``); vehicle 1 in lane 1 ahead."""
    road = Road(
        num_lanes=jnp.int32(3),
        lane_width=jnp.float32(3.0),
        length=jnp.float32(500.0),
        block_ends=jnp.zeros((3,)),
    )
    s = jnp.array([50.0, 50.0 + leader_gap + 5.8])
    d = jnp.array([d0, 4.5])
    n = 2
    t = Traffic(
        s=s,
        d=d,
        x=s,
        y=d,
        heading=jnp.array([heading0, 0.0]),
        speed=jnp.array([changer_speed, 0.0]),
        accel=jnp.zeros((n,)),
        length=jnp.array([5.8, 5.8]),
        width=jnp.array([2.3, 2.3]),
        target_speed=jnp.array([4.0, 0.0]),
        lane=jnp.array([1, 1], jnp.int32),
        decision_timer=jnp.ones((n,)),
        valid=jnp.ones((n,), bool),
        seen_ahead=jnp.zeros((n,), bool),
        passed=jnp.zeros((n,), bool),
    )
    return road, t


@pytest.fixture(scope="module")
def traffic_step():
    config = HighwayConfig(max_vehicles=2, lane_counts=(3,), traffic_density=0.0)
    params = default_params()

    @jax.jit
    def step(road, t, lane_speeds):
        # The ego is far behind, standing still.
        return traffic.step_traffic(
            config, params, road, lane_speeds, t, -100.0, 1.5, 0.0, 4.5, 1.9
        )

    return step, params


def test_lane_change_follows_a_path_in_space(traffic_step):
    step, params = traffic_step
    road, t = _two_vehicle_scene(changer_speed=4.0, leader_gap=1e3)
    lane_speeds = jnp.array([4.0, 4.0, 4.0])
    rear, headings = [], []
    for _ in range(80):
        t = step(road, t, lane_speeds)
        headings.append(float(t.heading[0]))
        rear.append(float(t.d[0] - 0.5 * t.length[0] * np.sin(t.heading[0])))
    headings, rear = np.array(headings), np.array(rear)
    assert headings.max() <= float(params.lane_change_max_heading_rad) + 1e-6
    assert np.all(np.diff(rear) >= -1e-5)  # the rear moves monotonically towards lane 1
    assert rear[-1] == pytest.approx(4.5, abs=0.2) and abs(headings[-1]) < 0.05
    # The heading turns by at most max_curvature per metre travelled (4 m/s x 0.1 s).
    assert np.abs(np.diff(headings)).max() <= float(params.lane_change_max_curvature) * 0.4 + 1e-5


def test_a_vehicle_stopped_mid_change_does_not_move_sideways(traffic_step):
    step, _ = traffic_step
    # Vehicle 0 is half way into lane 1, turned 0.2 rad; vehicle 1 creeps 1.5 m ahead of it in
    # lane 1, so vehicle 0 brakes to a stop inside IDM's jam distance.
    road, t = _two_vehicle_scene(changer_speed=1.0, leader_gap=1.5, d0=3.0, heading0=0.2)
    lane_speeds = jnp.array([4.0, 0.0, 0.0])
    for _ in range(20):
        t = step(road, t, lane_speeds)
    assert float(t.speed[0]) == 0.0
    d_stopped, heading_stopped = float(t.d[0]), float(t.heading[0])
    assert 1.5 < d_stopped < 4.5  # mid change
    for _ in range(20):
        t = step(road, t, lane_speeds)
    assert float(t.d[0]) == pytest.approx(d_stopped, abs=1e-6)
    assert float(t.heading[0]) == pytest.approx(heading_stopped, abs=1e-6)


def test_fuzzed_rollout_holds_every_invariant(env_params):
    # The full-scale run is ``python -m benchmarks.fuzz_traffic`` (1.02 M steps).
    env, params = env_params
    env = envs.AutoResetWrapper(env)
    num_envs = 24
    _, state = fast_jit(jax.vmap(env.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(3), num_envs), params
    )
    run = make_chunk(env, params, num_envs, chunk=120, compiler_options=FAST_COMPILE)
    _, totals = run(state, zero_totals(), jax.random.PRNGKey(4))
    assert int(totals["episodes_ended"]) > 0  # the auto-reset path was exercised
    assert int(totals["traffic_overlaps"]) == 0
    assert int(totals["off_road_steps"]) == 0
    assert int(totals["non_finite"]) == 0
    assert int(totals["incomplete_windows"]) == 0


def test_windowed_overlap_count_equals_the_exact_one(env_params):
    rng = np.random.default_rng(1)
    n = 30
    s = rng.uniform(0, 60, n).astype(np.float32)
    d = rng.uniform(0, 12, n).astype(np.float32)
    road = Road(
        num_lanes=jnp.int32(4),
        lane_width=jnp.float32(3.0),
        length=jnp.float32(100.0),
        block_ends=jnp.zeros((1,)),
    )
    t = Traffic(
        s=jnp.asarray(s),
        d=jnp.asarray(d),
        x=jnp.asarray(s),
        y=jnp.asarray(d),
        heading=jnp.asarray(rng.uniform(-0.3, 0.3, n), jnp.float32),
        speed=jnp.zeros((n,)),
        accel=jnp.zeros((n,)),
        length=jnp.full((n,), 4.5),
        width=jnp.full((n,), 1.9),
        target_speed=jnp.zeros((n,)),
        lane=jnp.zeros((n,), jnp.int32),
        decision_timer=jnp.zeros((n,)),
        valid=jnp.asarray(rng.uniform(size=n) < 0.9),
        seen_ahead=jnp.zeros((n,), bool),
        passed=jnp.zeros((n,), bool),
    )

    env, params = env_params
    _, state = fast_jit(env.reset)(jax.random.PRNGKey(0), params)
    scene = state.replace(traffic=t, road=road)
    exact, windowed = fast_jit(lambda s: (scene_violations(s, None), scene_violations(s, 16)))(
        scene
    )
    assert int(exact["traffic_overlaps"]) > 0  # a dense random scene does overlap
    assert bool(windowed["window_complete"])
    assert int(windowed["traffic_overlaps"]) == int(exact["traffic_overlaps"])
