"""``PooledAutoResetWrapper``: a batch step, restarts drawn from a pool of R reset states."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

TINY = dict(num_blocks=0, first_block_m=60.0, max_vehicles=8, traffic_density=0.05)
BATCH, POOL = 6, 2
# Envs 0, 2, 3 and 5 reach their time limit on the next step: more endings than pool states.
ENDING = np.array([True, False, True, True, False, True])


@pytest.fixture(scope="module")
def setup():
    env, params = envs.make("highway", **TINY)
    wrapped = envs.PooledAutoResetWrapper(env, POOL)
    keys = jax.random.split(jax.random.PRNGKey(3), BATCH)
    _, state = jax.jit(wrapped.reset)(keys, params)
    ending = jnp.asarray(ENDING)
    state = state.replace(step=jnp.where(ending, state.time_limit - 1, state.step))
    actions = jnp.zeros((BATCH, env.action_size))
    step_keys = jax.random.split(jax.random.PRNGKey(4), BATCH)
    out = jax.jit(wrapped.step)(step_keys, state, actions, params)
    return env, params, wrapped, state, actions, step_keys, out


def _leaves_equal(a, b):
    """Integer and boolean leaves exactly, float leaves to float32 rounding (other programs)."""
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)
        else:
            np.testing.assert_array_equal(x, y)


def test_running_envs_step_as_the_vmapped_auto_reset_wrapper(setup):
    env, params, _, state, actions, step_keys, out = setup
    obs, new_state, reward, terminated, truncated, info = out
    ref = jax.jit(envs.VmapWrapper(envs.AutoResetWrapper(env)).step)(
        step_keys, state, actions, params
    )
    done = np.asarray(terminated | truncated)
    np.testing.assert_array_equal(done, ENDING)
    np.testing.assert_array_equal(np.asarray(reward), np.asarray(ref[2]))
    np.testing.assert_array_equal(
        np.asarray(info["final_observation"]), np.asarray(ref[5]["final_observation"])
    )
    assert set(info) == set(ref[5])
    running = ~done
    _leaves_equal(
        jax.tree_util.tree_map(lambda x: x[running], new_state),
        jax.tree_util.tree_map(lambda x: x[running], ref[1]),
    )
    np.testing.assert_array_equal(np.asarray(obs)[running], np.asarray(ref[0])[running])


def test_the_kth_ending_starts_from_pool_state_k_mod_r(setup):
    env, params, _, _, _, step_keys, out = setup
    obs, new_state, *_ = out
    reset_keys = jax.vmap(jax.random.split)(step_keys)[:, 1]
    pool = jax.vmap(env.reset_state, in_axes=(0, None))(reset_keys[:POOL], params)
    for rank, i in enumerate(np.flatnonzero(ENDING)):
        expected = jax.tree_util.tree_map(lambda x, k=rank % POOL: x[k], pool)
        _leaves_equal(jax.tree_util.tree_map(lambda x, i=i: x[i], new_state), expected)
        np.testing.assert_allclose(obs[i], env.observe(expected, params), rtol=1e-6, atol=1e-6)
        assert int(new_state.step[i]) == 0 and not bool(new_state.done[i])
    # The first R endings start from distinct states; the (R + 1)-th repeats the first.
    first, second, third = np.flatnonzero(ENDING)[:3]
    assert float(new_state.ego.y[first]) != float(new_state.ego.y[second])
    assert float(new_state.ego.y[third]) == float(new_state.ego.y[first])


def test_a_pool_as_large_as_the_batch_never_repeats_a_start(setup):
    env, params, _, state, actions, step_keys, _ = setup
    wrapped = envs.PooledAutoResetWrapper(env, BATCH)
    _, new_state, _, terminated, truncated, _ = jax.jit(wrapped.step)(
        step_keys, state, actions, params
    )
    starts = np.asarray(new_state.ego.y)[np.asarray(terminated | truncated)]
    assert len(np.unique(starts)) == len(starts) == ENDING.sum()


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_bad_pool_sizes_are_refused(bad):
    env, _ = envs.make("highway", **TINY)
    with pytest.raises(
        ValueError, match=r"PooledAutoResetWrapper.num_resets must be an integer >= 1"
    ):
        envs.PooledAutoResetWrapper(env, bad)


def test_keys_without_one_per_environment_are_refused(setup):
    env, params, wrapped, state, actions, _, _ = setup
    with pytest.raises(ValueError, match=f"one key per environment, a leading axis of {BATCH}"):
        wrapped.step(jax.random.PRNGKey(0), state, actions, params)


def test_a_pool_larger_than_the_batch_is_refused(setup):
    env, params, _, state, actions, step_keys, _ = setup
    wrapped = envs.PooledAutoResetWrapper(env, BATCH + 1)
    with pytest.raises(ValueError, match=f"exceeds the batch of {BATCH} environments"):
        wrapped.step(step_keys, state, actions, params)
