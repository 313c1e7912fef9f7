"""The skill-space environment: execution, reward sums, early termination, horizons."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from asap_jax.skill_env import SkillEnv
from tests.envs.test_contract import assert_follows_scene_contract

SMALL = dict(num_blocks=1, max_vehicles=40)


@pytest.fixture(scope="module")
def base():
    return envs.make("highway", **SMALL)


@pytest.mark.parametrize("skill", ["paper", "reference"])
def test_skill_reward_is_the_sum_of_its_simulation_steps(skill):
    env, params = envs.make("highway", num_blocks=1, max_vehicles=40, traffic_density=0.05)
    senv = SkillEnv(env, skill=skill, horizon=10)
    _, state = senv.reset(jax.random.PRNGKey(0), params)
    action = jnp.zeros(senv.action_size).at[-1 if skill == "reference" else 2].set(0.8)
    step = jax.jit(senv.step)
    step_to = jax.jit(env.step_to)
    for i in range(3):
        positions, _ = senv.plan(state, action)
        manual, st = 0.0, state
        for pos in positions:
            _, st, r, *_ = step_to(jax.random.PRNGKey(0), st, pos, params)
            manual += float(r)
        _, state, reward, *_, info = step(jax.random.PRNGKey(i), state, action, params)
        assert float(reward) == pytest.approx(manual, abs=1e-5)
        np.testing.assert_allclose(state.ego.x, st.ego.x, rtol=1e-6)
        np.testing.assert_allclose(info["executed"][:, :2], positions, atol=1e-4)
        assert int(state.step) == 10 * (i + 1)


def test_episode_ending_inside_a_skill_freezes_the_rest(base):
    env, params = base
    senv = SkillEnv(env, skill="constant", horizon=20)
    _, state = senv.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(senv.step)
    hard_left = jnp.array([1.0, 1.0])
    for i in range(10):
        _, state, reward, term, trunc, info = step(jax.random.PRNGKey(i), state, hard_left, params)
        if bool(term):
            break
    assert bool(term) and bool(info["out_of_road"])
    assert int(info["sim_steps"]) < 20
    # The executed positions stop changing after the episode ended.
    ex = np.asarray(info["executed"])[:, :2]
    last = int(info["sim_steps"]) - 1
    np.testing.assert_allclose(ex[last:], np.repeat(ex[last : last + 1], 20 - last, 0))
    np.testing.assert_allclose(float(sum(info["reward_terms"].values())), float(reward), atol=1e-5)


@pytest.mark.parametrize("horizon", [1, 5, 20])
def test_horizons_execute_that_many_simulation_steps(base, horizon):
    env, params = base
    senv = SkillEnv(env, skill="paper", horizon=horizon)
    obs, state = senv.reset(jax.random.PRNGKey(1), params)
    obs2, state, *_, info = jax.jit(senv.step)(
        jax.random.PRNGKey(0), state, jnp.array([0.0, 0.0, 0.2, 0.0]), params
    )
    assert int(state.step) == horizon
    assert info["trajectory"].shape == (horizon, 2)
    assert obs2.shape == obs.shape


def test_paper_skill_reaches_the_requested_speed(base):
    env, params = base
    senv = SkillEnv(env, skill="paper", horizon=10)
    _, state = senv.reset(jax.random.PRNGKey(2), params)
    # v_e = 5 m/s (unit 0 maps to the middle of [0, 10]) from rest, end acceleration 0.
    _, state, *_ = jax.jit(senv.step)(
        jax.random.PRNGKey(0), state, jnp.array([0.0, 0.0, 0.0, 0.0]), params
    )
    assert float(state.ego.speed) == pytest.approx(5.0, abs=0.3)
    assert float(state.ego.y) == pytest.approx(
        float(env.reset_state(jax.random.PRNGKey(2), params).ego.y), abs=1e-3
    )


def test_batched_skill_env_matches_unbatched(base):
    env, params = base
    senv = SkillEnv(env, skill="paper", horizon=5)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    actions = jnp.array([[0.3, -0.2, 0.5, 0.0], [-0.5, 0.1, 0.9, 0.5]])
    vm = envs.VmapWrapper(senv)
    _, states = vm.reset(keys, params)
    out = jax.jit(vm.step)(keys, states, actions, params)
    for i in range(2):
        _, st = senv.reset(keys[i], params)
        single = senv.step(keys[i], st, actions[i], params)
        np.testing.assert_allclose(single[0], out[0][i], rtol=1e-5, atol=1e-5)
        assert float(single[2]) == pytest.approx(float(out[2][i]), abs=1e-5)


def test_bad_skill_env_arguments_are_rejected(base):
    env, params = base
    with pytest.raises(ValueError, match="skill must be one of"):
        SkillEnv(env, skill="spline")
    with pytest.raises(ValueError, match="horizon"):
        SkillEnv(env, horizon=0)
    senv = SkillEnv(env, skill="paper")
    _, state = senv.reset(jax.random.PRNGKey(0), params)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        senv.step(jax.random.PRNGKey(0), state, jnp.zeros(3), params)


def test_skill_env_passes_the_gymnasium_checker():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    from asap_jax.skill_env import SKILL_GYM_ID, register_gym

    register_gym()
    env = gymnasium.make(
        SKILL_GYM_ID, num_blocks=0, spawn_range_m=60.0, max_vehicles=16, render_mode="rgb_array"
    )
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
    assert env.action_space.shape == (4,) and np.isfinite(reward)
    assert info["trajectory"].shape == (10, 2)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[-1] == 3


def test_skill_env_is_a_wrapper_that_follows_the_scene_contract(base):
    env, params = base
    senv = SkillEnv(env, skill="paper", horizon=5)
    assert isinstance(senv, envs.Wrapper) and senv.unwrapped is env
    assert_follows_scene_contract(senv)
    assert_follows_scene_contract(envs.AutoResetWrapper(senv))
    assert senv.config is env.config and senv.action_size == 4
    assert senv.observation_shape == env.observation_shape
    assert senv.observation_dtype == env.observation_dtype
    state = jax.jit(senv.reset_state)(jax.random.PRNGKey(0), params)
    assert senv.scene(state) is state and envs.AutoResetWrapper(senv).scene(state) is state
    chex.assert_trees_all_equal(senv.default_params(), params)
    # Identity semantics, as every wrapper: jitted programs take it as a static argument.
    twin = SkillEnv(env, skill="paper", horizon=5)
    assert senv == senv and senv != twin and hash(senv) == object.__hash__(senv)


def test_skill_env_entry_points_check_the_action_and_the_key(base):
    env, params = base
    senv = SkillEnv(env, skill="reference", horizon=5)
    state = jax.eval_shape(senv.reset_state, jax.random.PRNGKey(0), params)
    key, two_keys = jax.random.PRNGKey(1), jax.random.split(jax.random.PRNGKey(1))
    layout = r"shape \(3,\) \[lateral offset, yaw, end speed\]"
    with pytest.raises(ValueError, match=layout + r".*got shape \(4,\)"):
        jax.eval_shape(senv.step, key, state, jnp.zeros(4), params)
    with pytest.raises(ValueError, match=r"float array of " + layout):
        jax.eval_shape(senv.step, key, state, jnp.zeros(3, jnp.int32), params)
    with pytest.raises(ValueError, match=r"SkillEnv\('reference'\).step: key must be one PRNG"):
        jax.eval_shape(senv.step, two_keys, state, jnp.zeros(3), params)
    with pytest.raises(ValueError, match=r"SkillEnv.reset: key must be one PRNG key"):
        jax.eval_shape(senv.reset, two_keys, params)
    batch = jax.tree_util.tree_map(lambda x: jnp.zeros((2, *x.shape), x.dtype), state)
    out = jax.eval_shape(
        envs.VmapWrapper(senv).step, jax.random.split(key), batch, jnp.zeros((2, 3)), params
    )
    chex.assert_shape(out[2], (2,))


def test_junction_skill_id_passes_the_gymnasium_checker():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    import asap_jax

    env = gymnasium.make("asap_jax/RoundaboutSkill-v0", num_maps=1)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
    assert set(asap_jax.SKILL_GYM_IDS) >= {"asap_jax/RoundaboutSkill-v0"}
    assert env.action_space.shape == (4,) and np.isfinite(reward)
    assert info["trajectory"].shape == (10, 2)
