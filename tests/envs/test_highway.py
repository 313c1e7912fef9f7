"""The highway environment: rollout invariants, events, determinism, reset statistics, API."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.geometry import boxes_overlap
from envs.highway.env import METRIC_NAMES, REWARD_TERMS

SMALL = dict(num_blocks=2, max_vehicles=40)
NUM_ENVS, NUM_STEPS = 12, 150


@pytest.fixture(scope="module")
def small():
    env, params = envs.make("highway", **SMALL)
    return env, params


@pytest.fixture(scope="module")
def rollout(small):
    """A scanned rollout of many envs with random actions (episodes freeze once done)."""
    env, params = small

    def run(key, steer_bias):
        reset_key, act_key = jax.random.split(key)
        _, state = env.reset(reset_key, params)

        def body(state, k):
            a_key, s_key = jax.random.split(k)
            # Noisy throttle and steering; a steady steering bias in some envs drives them off.
            noise = jax.random.uniform(a_key, (2,), minval=-1, maxval=1)
            action = noise * jnp.array([0.1, 1.0]) + jnp.stack([steer_bias, 0.3])
            _, nxt, reward, term, trunc, info = env.step(s_key, state, action, params)
            return nxt, (nxt, reward, term, trunc, info)

        _, out = jax.lax.scan(body, state, jax.random.split(act_key, NUM_STEPS))
        return state, out

    keys = jax.random.split(jax.random.PRNGKey(0), NUM_ENVS)
    steer_bias = jnp.where(jnp.arange(NUM_ENVS) % 2 == 0, 0.0, 0.15)
    first, (states, rewards, term, trunc, info) = jax.jit(jax.vmap(run))(keys, steer_bias)
    return first, states, rewards, term, trunc, info


def test_rollout_state_is_finite(rollout):
    _, states, rewards, *_ = rollout
    for leaf in jax.tree_util.tree_leaves(states):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf)))
    assert bool(jnp.all(jnp.isfinite(rewards)))


def test_traffic_never_overlaps_traffic(rollout):
    _, states, *_ = rollout
    t = states.traffic
    boxes = jnp.stack([t.x, t.y, t.heading, t.length, t.width], axis=-1)  # (E, T, N, 5)
    overlap = boxes_overlap(boxes[..., :, None, :], boxes[..., None, :, :])
    pair_valid = t.valid[..., :, None] & t.valid[..., None, :]
    n = t.x.shape[-1]
    overlap = overlap & pair_valid & ~jnp.eye(n, dtype=bool)
    assert not bool(jnp.any(overlap))


def test_speeds_stay_in_range(rollout, small):
    env, params = small
    _, states, *_ = rollout
    assert bool(jnp.all(states.ego.speed >= 0))
    assert bool(jnp.all(states.ego.speed <= env.config.ego_max_speed + 1e-5))
    v = jnp.where(states.traffic.valid, states.traffic.speed, 0.0)
    assert bool(jnp.all(v >= 0)) and bool(jnp.all(v <= params.traffic_max_speed))


def test_valid_mask_is_consistent(rollout):
    first, states, *_ = rollout
    valid = jnp.concatenate([first.traffic.valid[:, None], states.traffic.valid], axis=1)
    # No vehicle appears from nowhere: once invalid, a slot stays invalid.
    assert not bool(jnp.any(valid[:, 1:] & ~valid[:, :-1]))
    t = states.traffic
    road = states.road
    on_road = (t.s - 0.5 * t.length < road.length[..., None]) & (t.d > 0)
    on_road &= t.d < (road.num_lanes * road.lane_width)[..., None]
    assert bool(jnp.all(on_road | ~t.valid))
    # Traffic is spawned on every lane in use and nowhere else.
    assert bool(
        jnp.all((first.traffic.lane < first.road.num_lanes[:, None]) | ~first.traffic.valid)
    )


def test_ego_events_are_consistent(rollout, small):
    env, _ = small
    _, states, rewards, term, trunc, info = rollout
    terminal = states.crashed | states.out_of_road | states.arrived
    np.testing.assert_array_equal(term, terminal)
    assert not bool(jnp.any(term & trunc))
    # A crash means the ego box overlaps some valid vehicle.
    t = states.traffic
    c = env.config
    ego = jnp.stack(
        [
            states.ego.x,
            states.ego.y,
            states.ego.heading,
            jnp.full_like(states.ego.x, c.ego_length_m),
            jnp.full_like(states.ego.x, c.ego_width_m),
        ],
        axis=-1,
    )
    boxes = jnp.stack([t.x, t.y, t.heading, t.length, t.width], axis=-1)
    touching = jnp.any(boxes_overlap(ego[..., None, :], boxes) & t.valid, axis=-1)
    assert bool(jnp.all(touching | ~states.crashed))
    # Out-of-road means a footprint corner lies beyond a road edge.
    assert bool(jnp.any(states.out_of_road))
    assert bool(jnp.any(~states.done[:, -1]))  # and some episodes survive the whole rollout
    assert set(info["reward_terms"]) == set(REWARD_TERMS)
    assert set(info["metrics"]) == set(METRIC_NAMES)
    total = sum(info["reward_terms"].values())
    np.testing.assert_allclose(total, rewards, atol=1e-5)


def test_finished_episodes_freeze(rollout):
    _, states, rewards, *_ = rollout
    done = states.done
    after = done[:, :-1]
    np.testing.assert_array_equal(jnp.where(after, rewards[:, 1:], 0.0), 0.0)
    same_x = states.ego.x[:, 1:] == states.ego.x[:, :-1]
    assert bool(jnp.all(same_x | ~after))


def test_same_key_same_episode_and_different_keys_differ(small):
    env, params = small
    reset = jax.jit(env.reset)
    o1, s1 = reset(jax.random.PRNGKey(3), params)
    o2, s2 = reset(jax.random.PRNGKey(3), params)
    o3, s3 = reset(jax.random.PRNGKey(4), params)
    for a, b in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(s1.traffic.s, s3.traffic.s)


def test_reset_statistics_match_the_configuration():
    env, params = envs.make("highway", num_blocks=3, max_vehicles=64)
    keys = jax.random.split(jax.random.PRNGKey(1), 400)
    states = jax.jit(jax.vmap(env.reset_state, in_axes=(0, None)))(keys, params)
    lanes = np.asarray(states.road.num_lanes)
    assert set(np.unique(lanes)) == {4, 5, 6}
    for n in (4, 5, 6):
        assert 0.2 < np.mean(lanes == n) < 0.47
    widths = np.asarray(states.road.lane_width)
    assert widths.min() >= 3.0 and widths.max() <= 4.5
    assert abs(widths.mean() - 3.75) < 0.08
    blocks = np.diff(np.asarray(states.road.block_ends), axis=1)
    assert blocks.min() >= 40.0 and blocks.max() <= 80.0
    # Density: floor(lanes x slots x 0.3) vehicles on 10 m slots within the first 200 m.
    count = np.asarray(states.traffic.valid.sum(-1))
    expected = np.floor(lanes * env.config.slots_per_lane * 0.3)
    np.testing.assert_array_equal(count, expected)
    # Each vehicle sits on its slot, or exactly the jam distance ahead of the vehicle behind it
    # (spawning moves a vehicle forward out of its follower's jam distance).
    t = states.traffic
    s_all, lane_all, len_all, valid_all = (np.asarray(x) for x in (t.s, t.lane, t.length, t.valid))
    s = s_all[valid_all]
    assert s.min() >= 15.0
    on_slot = np.abs(np.mod(s - 15.0 + 5.0, 10.0) - 5.0) < 1e-3
    assert on_slot.mean() > 0.8
    for e in range(0, 400, 20):
        for lane in np.unique(lane_all[e][valid_all[e]]):
            sel = valid_all[e] & (lane_all[e] == lane)
            order = np.argsort(s_all[e][sel])
            ss, ll = s_all[e][sel][order], len_all[e][sel][order]
            gaps = np.diff(ss) - 0.5 * (ll[1:] + ll[:-1])
            moved = np.abs(np.mod(ss[1:] - 15.0 + 5.0, 10.0) - 5.0) >= 1e-3
            np.testing.assert_allclose(gaps[moved], float(params.idm_min_gap), atol=1e-3)
    speeds = np.asarray(states.lane_speeds)
    assert speeds.min() >= 11 / 3.6 - 1e-4 and speeds.max() <= 19 / 3.6 + 1e-4
    lengths = np.asarray(states.traffic.length)[np.asarray(states.traffic.valid)]
    assert {round(float(x), 2) for x in np.unique(lengths)} == {4.25, 4.4, 4.5, 5.8}


def test_fixed_map_set_draws_only_those_roads():
    env, params = envs.make("highway", num_maps=5, map_seed=7, num_blocks=2)
    keys = jax.random.split(jax.random.PRNGKey(0), 200)
    states = jax.jit(jax.vmap(env.reset_state, in_axes=(0, None)))(keys, params)
    roads = {round(float(x), 3) for x in states.road.length}
    assert len(roads) == 5


def test_batched_equals_unbatched(small):
    env, params = small
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    actions = jnp.array([[0.1, 0.5], [-0.2, 1.0], [0.0, -1.0]])
    vm = envs.VmapWrapper(env)
    obs_b, st_b = jax.jit(vm.reset)(keys, params)
    step = jax.jit(env.step)
    vstep = jax.jit(vm.step)
    out_b = vstep(keys, st_b, actions, params)
    for i in range(3):
        _, st = env.reset(keys[i], params)
        out = step(keys[i], st, actions[i], params)
        np.testing.assert_allclose(out[0], out_b[0][i], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(out[1].traffic.s, out_b[1].traffic.s[i], rtol=1e-6)
        assert float(out[2]) == pytest.approx(float(out_b[2][i]))


def test_auto_reset_contract(small):
    env, params = small
    wrapped = envs.AutoResetWrapper(env)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(wrapped.step)
    # Hard left steering drives off the road within a few seconds.
    action = jnp.array([1.0, 1.0])
    key = jax.random.PRNGKey(1)
    for _ in range(80):
        key, k = jax.random.split(key)
        obs, new_state, reward, term, trunc, info = step(k, state, action, params)
        if bool(term | trunc):
            break
        np.testing.assert_array_equal(info["final_observation"], obs)
        state = new_state
    else:
        pytest.fail("the episode never ended")
    assert bool(info["out_of_road"]) and float(info["metrics"]["collision"]) == 1.0
    assert float(reward) <= -5.0 + 1.0 + 1e-6
    # The returned state is a fresh episode; the final observation is the old one's.
    assert int(new_state.step) == 0 and not bool(new_state.done)
    assert not np.array_equal(info["final_observation"], obs)
    np.testing.assert_allclose(obs, env.observe(new_state, params), rtol=1e-6)


def test_non_finite_actions_and_targets_never_reach_the_state(small):
    """``step`` sanitises actions and ``step_to`` its target: every state leaf stays finite."""
    env, params = small
    _, state = env.reset(jax.random.PRNGKey(0), params)
    x, y = float(state.ego.x), float(state.ego.y)
    actions = jnp.array([[jnp.nan, 0.5], [jnp.inf, -jnp.inf], [5.0, -7.0], [0.0, 0.0]] * 2)
    targets = jnp.array(
        [
            [1e30, 0.0],
            [-1e30, 0.0],
            [jnp.nan, y],
            [jnp.inf, -jnp.inf],
            [jnp.nan, jnp.nan],
            [-jnp.inf, jnp.nan],
            [1e30, -1e30],
            [x + 0.5, y],  # reachable: reached exactly
        ],
        jnp.float32,
    )

    def both(action, target):  # one compiled program for both kinds of step
        key = jax.random.PRNGKey(1)
        return env.step(key, state, action, params), env.step_to(key, state, target, params)

    out, out_to = jax.jit(jax.vmap(both))(actions, targets)
    for leaf in jax.tree_util.tree_leaves((out, out_to)):
        assert bool(jnp.all(jnp.isfinite(leaf)))
    ego = out_to[1].ego
    speed = np.asarray(ego.speed)
    assert np.all(speed >= 0.0) and np.all(speed <= env.config.ego_max_speed)
    moved = np.hypot(np.asarray(ego.x) - x, np.asarray(ego.y) - y)
    assert np.all(moved <= env.config.ego_max_speed * env.config.dt * (1 + 1e-4))
    assert moved[2] == moved[4] == 0.0  # a NaN coordinate keeps the ego's
    assert float(ego.x[0]) > x > float(ego.x[1])  # ±1e30: one step towards the target
    assert float(ego.x[7]) == x + 0.5 and float(speed[7]) == pytest.approx(5.0, rel=1e-4)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step_to(jax.random.PRNGKey(1), state, jnp.zeros(3), params)


def test_wrong_action_shape_is_a_clear_error(small):
    env, params = small
    _, state = env.reset(jax.random.PRNGKey(0), params)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step(jax.random.PRNGKey(0), state, jnp.zeros((3,)), params)


def test_progress_reward_and_arrival_by_following_the_lane():
    # A short road driven straight at full throttle: +1 per 10 m, arrival, success.
    env, params = envs.make("highway", num_blocks=0, first_block_m=60.0, traffic_density=0.0)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(env.step)
    total, progress = 0.0, 0.0
    for _ in range(200):
        _, state, reward, term, trunc, info = step(
            jax.random.PRNGKey(0), state, jnp.array([0.0, 1.0]), params
        )
        total += float(reward)
        progress += float(info["reward_terms"]["progress"])
        if bool(term | trunc):
            break
    assert bool(state.arrived) and float(info["metrics"]["success"]) == 1.0
    assert progress == np.floor((float(state.ego.x) - 5.0) / 10.0)
    assert total == pytest.approx(progress + 1.0)  # destination bonus 1 by default
    assert float(info["metrics"]["road_completion"]) == 1.0


def test_time_limit_truncates_unless_configured_terminal():
    for terminal in (False, True):
        env, params = envs.make(
            "highway",
            num_blocks=0,
            traffic_density=0.0,
            timeout_is_terminal=terminal,
            time_limit_speed=20.0,
        )
        _, state = env.reset(jax.random.PRNGKey(0), params)
        step = jax.jit(env.step)
        for _ in range(int(state.time_limit)):
            _, state, _, term, trunc, info = step(
                jax.random.PRNGKey(0), state, jnp.zeros(2), params
            )
        assert bool(info["timeout"])
        assert bool(term) is terminal and bool(trunc) is not terminal


def test_passed_cars_are_counted_and_rewarded():
    # One slow car ahead in a side lane; the ego drives past it.
    env, params = envs.make(
        "highway",
        num_blocks=1,
        traffic_density=0.05,
        max_vehicles=8,
        lane_counts=(4,),
        lane_width_range_m=(4.0, 4.0),
    )
    _, state = env.reset(jax.random.PRNGKey(2), params)
    t = state.traffic
    keep = jnp.arange(t.s.shape[0]) == 0
    state = state.replace(
        traffic=t.replace(
            valid=keep,
            s=t.s.at[0].set(30.0),
            x=t.x.at[0].set(30.0),
            d=t.d.at[0].set(14.0),
            y=t.y.at[0].set(14.0),
            lane=t.lane.at[0].set(3),
        )
    )
    step = jax.jit(env.step)
    passed_reward = 0.0
    for _ in range(100):
        _, state, _, term, trunc, info = step(
            jax.random.PRNGKey(0), state, jnp.array([0.0, 1.0]), params
        )
        passed_reward += float(info["reward_terms"]["pass_car"])
    assert int(state.passed_count) == 1
    assert passed_reward == pytest.approx(0.1)


@pytest.mark.parametrize("num_lanes", [4, 6])
@pytest.mark.parametrize("count_from", ["left", "right"])
def test_ego_spawn_lane_counts_from_the_chosen_road_edge(num_lanes, count_from):
    # MetaDrive's lane 2 counts from the left edge (the centre line); the road's from the right.
    env, params = envs.make(
        "highway", lane_counts=(num_lanes,), ego_spawn_lane=2, ego_spawn_lane_from=count_from
    )
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    states = jax.jit(jax.vmap(env.reset_state, in_axes=(0, None)))(keys, params)
    assert (np.asarray(states.road.num_lanes) == num_lanes).all()
    expected = num_lanes - 1 - 2 if count_from == "left" else 2
    lane = np.floor(np.asarray(states.ego.y) / np.asarray(states.road.lane_width))
    np.testing.assert_array_equal(lane, expected)
    # The ego sits on its lane's centre line.
    centre = (expected + 0.5) * np.asarray(states.road.lane_width)
    np.testing.assert_allclose(np.asarray(states.ego.y), centre, atol=1e-5)


def test_ego_spawn_lane_from_defaults_to_the_right_edge():
    assert envs.make("highway")[0].config.ego_spawn_lane_from == "right"


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (dict(lane_counts=(0,)), "lane_counts"),
        (dict(traffic_density=-0.1), "traffic_density"),
        (dict(dt=0.0), "dt"),
        (dict(max_vehicles=10), "max_vehicles"),
        (dict(lane_width_range_m=(4.0, 3.0)), "lane_width_range_m"),
        (dict(ego_spawn_lane=5), "ego_spawn_lane"),
        (dict(ego_spawn_lane=4, ego_spawn_lane_from="left"), "ego_spawn_lane"),
        (dict(ego_spawn_lane_from="middle"), "ego_spawn_lane_from"),
        (dict(observation="pixels"), "observation"),
        (dict(no_such_option=1), "Unknown option"),
        (dict(idm_delta=float("nan")), "finite"),
    ],
)
def test_impossible_configs_fail_at_construction(override, message):
    with pytest.raises(ValueError, match=message):
        envs.make("highway", **override)


def test_unknown_environment_name():
    with pytest.raises(ValueError, match="available: highway"):
        envs.make("city")
