"""The scene-environment contract: who satisfies it, ``scene`` through wrappers, entry checks."""

import copy
import inspect

import chex
import jax
import jax.numpy as jnp
import pytest
from flax import struct

import envs
from envs.gym_adapter import FunctionalGymEnv
from envs.types import SceneEnv

TINY = dict(num_blocks=0, first_block_m=60.0, max_vehicles=8, traffic_density=0.05)
METHODS = sorted(n for n, v in vars(SceneEnv).items() if callable(v) and not n.startswith("_"))
DATA = sorted(SceneEnv.__annotations__)


@struct.dataclass
class CountedState:
    inner: envs.EnvState
    count: jax.Array  # () int32 decision steps taken


class StepCounter(envs.Wrapper):
    """Keeps a decision-step count beside the scene's state: a state-wrapping wrapper."""

    def reset_state(self, key, params):
        return CountedState(self.env.reset_state(key, params), jnp.int32(0))

    def reset(self, key, params):
        obs, state = self.env.reset(key, params)
        return obs, CountedState(state, jnp.int32(0))

    def step(self, key, state, action, params):
        obs, inner, *rest = self.env.step(key, state.inner, action, params)
        return (obs, CountedState(inner, state.count + 1), *rest)

    def observe(self, state, params):
        return self.env.observe(state.inner, params)

    def scene(self, state):
        return self.env.scene(state.inner)


@pytest.fixture(scope="module")
def tiny():
    env, params = envs.make("highway", **TINY)
    state = jax.jit(env.reset_state)(jax.random.PRNGKey(0), params)
    return env, params, state


def assert_follows_scene_contract(env) -> None:
    """Every member exists and every method takes the contract's arguments, by name."""
    assert isinstance(env, SceneEnv)
    for name in DATA:
        getattr(env, name)
    for name in METHODS:
        wanted = list(inspect.signature(getattr(SceneEnv, name)).parameters)[1:]
        assert list(inspect.signature(getattr(env, name)).parameters) == wanted, name


def test_the_highway_env_and_its_wrappers_follow_the_scene_contract(tiny):
    env, _, _ = tiny
    assert set(METHODS) >= {"reset_state", "observe", "transition", "end_flags", "scene"}
    for candidate in (
        env,
        envs.AutoResetWrapper(env),
        envs.VmapWrapper(env),
        StepCounter(env),
        envs.AutoResetWrapper(StepCounter(env)),
    ):
        assert_follows_scene_contract(candidate)


def test_objects_without_the_contract_are_not_scene_envs():
    class ResetStepOnly:
        action_size = 2
        observation_shape = (3,)
        observation_dtype = jnp.float32

        def reset(self, key, params): ...

        def step(self, key, state, action, params): ...

    assert not isinstance(ResetStepOnly(), SceneEnv)
    assert not isinstance(envs.AutoResetWrapper(ResetStepOnly()), SceneEnv)


def test_scene_reaches_the_env_state_through_every_wrapper(tiny):
    env, _, state = tiny
    counted = CountedState(state, jnp.int32(4))
    assert env.scene(state) is state
    assert envs.AutoResetWrapper(env).scene(state) is state
    assert StepCounter(env).scene(counted) is state
    assert envs.AutoResetWrapper(StepCounter(env)).scene(counted) is state
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), counted)
    scenes = envs.VmapWrapper(StepCounter(env)).scene(batch)
    chex.assert_trees_all_equal(scenes, batch.inner)


def test_rendering_draws_the_scene_inside_a_wrapped_state():
    env, params = envs.make("highway", **TINY)
    frames = []
    for wrapped in (env, StepCounter(env)):
        gym_env = FunctionalGymEnv(wrapped, params, render_mode="rgb_array", render_size_px=32)
        gym_env.reset(seed=3)
        frames.append(gym_env.render())
    assert isinstance(gym_env.state, CountedState)
    chex.assert_shape(frames[0], (32, 32, 3))
    chex.assert_trees_all_equal(frames[0], frames[1])


def test_wrappers_compare_by_identity_and_copy(tiny):
    env, _, _ = tiny
    a, b = envs.AutoResetWrapper(env), envs.AutoResetWrapper(env)
    assert a == a and a != b and hash(a) == object.__hash__(a)
    clone = copy.copy(a)
    assert clone.env is env and clone.unwrapped is env


def test_the_config_and_spaces_are_forwarded(tiny):
    env, params, _ = tiny
    wrapped = envs.AutoResetWrapper(StepCounter(env))
    assert wrapped.config is env.config and wrapped.action_size == 2
    assert wrapped.observation_shape == env.observation_shape == (env.vector_size,)
    chex.assert_trees_all_equal(wrapped.default_params(), params)


def test_a_wrong_action_shape_or_dtype_is_a_clear_error(tiny):
    env, params, state = tiny
    key = jax.random.PRNGKey(1)
    with pytest.raises(ValueError, match=r"shape \(2,\) \[steer, accel\].*got shape \(3,\)"):
        jax.eval_shape(env.step, key, state, jnp.zeros(3), params)
    with pytest.raises(ValueError, match=r"float array of shape \(2,\).*got int32"):
        jax.eval_shape(env.step, key, state, jnp.zeros(2, jnp.int32), params)
    with pytest.raises(ValueError, match=r"position must be .* shape \(2,\) \[x, y\]"):
        jax.eval_shape(env.step_to, key, state, jnp.zeros(3), params)
    with pytest.raises(ValueError, match=r"HighwayEnv.step_to.*dtype int32"):
        jax.eval_shape(env.step_to, key, state, jnp.zeros(2, jnp.int32), params)


def test_the_checks_see_one_env_under_vmap(tiny):
    env, params, state = tiny
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 4), state)
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    vm = envs.VmapWrapper(env)
    out = jax.eval_shape(vm.step, keys, batch, jnp.zeros((4, 2)), params)
    chex.assert_shape(out[2], (4,))
    with pytest.raises(ValueError, match=r"shape \(2,\).*got shape \(2, 2\)"):
        jax.eval_shape(vm.step, keys, batch, jnp.zeros((4, 2, 2)), params)


def test_keys_must_be_one_prng_key(tiny):
    env, params, state = tiny
    two_keys = jax.random.split(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"HighwayEnv.reset: key must be one PRNG key"):
        jax.eval_shape(env.reset, two_keys, params)
    with pytest.raises(ValueError, match=r"HighwayEnv.reset_state: key must be one PRNG key"):
        jax.eval_shape(env.reset_state, two_keys, params)
    with pytest.raises(ValueError, match=r"HighwayEnv.step: key must be one PRNG key"):
        jax.eval_shape(env.step, two_keys, state, jnp.zeros(2), params)
    with pytest.raises(ValueError, match=r"got int"):
        env.reset(0, params)
    # Typed keys are as good as raw ones.
    typed = jax.eval_shape(env.reset, jax.random.key(0), params)
    raw = jax.eval_shape(env.reset, jax.random.PRNGKey(0), params)
    chex.assert_trees_all_equal_shapes_and_dtypes(typed, raw)
