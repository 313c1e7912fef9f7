"""The roundabout and intersection environments: contract, events, batching, skills, errors."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from asap_jax.skill_env import SkillEnv
from envs.types import SceneEnv


@pytest.fixture(scope="module", params=["roundabout", "intersection"])
def world(request):
    env, params = envs.make(request.param, num_maps=2, observation="both")
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    return request.param, env, params, reset, step


def test_make_builds_both_scenarios_with_the_highway_contract(world):
    scenario, env, params, reset, _ = world
    assert isinstance(env, SceneEnv)
    assert env.config.scenario == scenario
    # The original's reward versions: no destination bonus in the roundabout, +1 at the X.
    assert float(params.reward_destination) == {"roundabout": 0.0, "intersection": 1.0}[scenario]
    obs, state = reset(jax.random.split(jax.random.key(0), 3), params)
    assert obs["vector"].shape == (3, env.vector_size) and obs["vector"].dtype == jnp.float32
    assert obs["bev"].shape == (3, 200, 200, 5) and obs["bev"].dtype == jnp.uint8
    assert np.all(np.isfinite(np.asarray(obs["vector"])))
    # The BEV shows the route around the ego and the traffic.
    assert (np.asarray(obs["bev"][..., 0]) == 128).mean() > 0.05
    assert np.asarray(state.traffic.valid).sum() > 0
    assert not np.asarray(state.done).any()


def test_a_step_reports_reward_terms_metrics_and_events(world):
    _, env, params, reset, step = world
    keys = jax.random.split(jax.random.key(1), 3)
    _, state = reset(keys, params)
    action = jnp.tile(jnp.array([0.0, 0.5]), (3, 1))
    for _ in range(30):
        obs, state, reward, term, trunc, info = step(keys, state, action, params)
    assert set(info["reward_terms"]) == {
        "progress",
        "destination",
        "crash",
        "out_of_road",
        "pass_car",
        "timeout",
    }
    assert set(info["metrics"]) >= {"success", "road_completion", "collision", "passed_cars"}
    # Straight ahead from the spawn lane at 3 s: moving along the route, still on the road.
    assert np.all(np.asarray(info["metrics"]["road_completion"]) > 0.0)
    assert np.all(np.asarray(info["metrics"]["mean_speed"]) > 1.0)
    assert not np.asarray(info["out_of_road"]).any()
    np.testing.assert_array_equal(np.asarray(term), np.asarray(state.done & ~trunc))


def test_driving_off_the_road_ends_the_episode_and_freezes_it(world):
    _, env, params, reset, step = world
    keys = jax.random.split(jax.random.key(2), 2)
    _, state = reset(keys, params)
    hard_left = jnp.tile(jnp.array([1.0, 1.0]), (2, 1))
    ended = np.zeros(2, bool)
    for _ in range(120):
        _, state, reward, term, _, info = step(keys, state, hard_left, params)
        ended |= np.asarray(term)
    assert ended.all()
    assert np.asarray(state.out_of_road | state.crashed).all()
    frozen = state
    _, state, reward, _, _, _ = step(keys, state, hard_left, params)
    chex.assert_trees_all_equal(state, frozen)
    assert np.all(np.asarray(reward) == 0.0)


def test_mixed_map_batch_equals_one_by_one_and_repeats_exactly(world):
    _, env, params, reset, step = world
    keys = jax.random.split(jax.random.key(3), 8)
    _, state = reset(keys, params)
    assert len(set(np.asarray(state.map_id).tolist())) == 2  # both maps in one batch
    action = jnp.tile(jnp.array([0.1, 0.3]), (8, 1))
    _, batch, *_ = step(keys, state, action, params)
    _, again, *_ = step(keys, state, action, params)
    chex.assert_trees_all_equal(batch, again)
    one_step = jax.jit(env.step)
    for e in (0, 5):
        one = jax.tree.map(lambda x, e=e: x[e], state)
        _, single, *_ = one_step(keys[e], one, action[e], params)
        chex.assert_trees_all_close(
            jax.tree.map(lambda x, e=e: x[e], batch), single, atol=1e-4, rtol=1e-5
        )


def test_skill_env_runs_reference_skills_on_the_lane_graph(world):
    _, env, params, _, _ = world
    skill_env = SkillEnv(env, skill="reference")
    obs, state = jax.jit(skill_env.reset)(jax.random.key(4), params)
    step = jax.jit(skill_env.step)
    for _ in range(3):
        obs, state, reward, term, trunc, info = step(
            jax.random.key(5), state, jnp.array([0.0, 0.0, 0.5]), params
        )
    assert info["executed"].shape == (10, 5) and int(info["sim_steps"]) == 10
    assert float(info["metrics"]["road_completion"]) > 0.0
    assert np.all(np.isfinite(np.asarray(obs["vector"])))


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (dict(junction_rule="fifo"), "junction_rule"),
        (dict(map_seed=-1), "map_seed"),
        (dict(traffic_density=1.5), "traffic_density"),
        (dict(ego_spawn_lane=4, lane_counts=(4,)), "ego_spawn_lane"),
        (dict(max_vehicles=3), "max_vehicles"),
        (dict(dt=-0.1), "dt"),
        (dict(lanes=3), "Unknown option"),
        (dict(bev={"draw_past_end": True}), "draw_past_end is for the straight highway"),
    ],
)
def test_bad_settings_fail_with_the_setting_named(overrides, match):
    with pytest.raises(ValueError, match=match):
        envs.make("roundabout", num_maps=1, **overrides)


def test_unknown_scenario_and_wrong_config_type_are_refused():
    with pytest.raises(ValueError, match="Unknown environment 'ring'"):
        envs.make("ring")
    with pytest.raises(ValueError, match="JunctionConfig"):
        envs.make("roundabout", config=envs.HighwayConfig())
    with pytest.raises(ValueError, match="scenario must be 'roundabout'"):
        envs.make("roundabout", scenario="intersection")
