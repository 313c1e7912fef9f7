"""Tests of the Gymnasium adapter: spaces, seeding, jit-once, rendering, registration, check_env."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from gymnasium.utils.env_checker import check_env

import envs
from envs import gym_adapter, gym_ids
from envs.gym_adapter import FunctionalGymEnv


@struct.dataclass
class ToyState:
    pos: jax.Array  # (2,) m
    t: jax.Array  # () int32


class ToyEnv:
    """A 2-D point mass with the functional API; counts how often reset and step are traced."""

    action_size = 2
    observation_shape = (3,)
    observation_dtype = jnp.float32

    def __init__(self):
        self.traces = {"reset": 0, "step": 0}

    def default_params(self):
        return {"gain": jnp.float32(0.5)}

    def _obs(self, state):
        return jnp.concatenate([state.pos, state.t[None].astype(jnp.float32)])

    def reset(self, key, params):
        self.traces["reset"] += 1
        state = ToyState(pos=jax.random.uniform(key, (2,), minval=-1, maxval=1), t=jnp.int32(0))
        return self._obs(state), state

    def step(self, key, state, action, params):
        self.traces["step"] += 1
        pos = state.pos + params["gain"] * action + 0.01 * jax.random.normal(key, (2,))
        state = ToyState(pos=pos, t=state.t + 1)
        distance = jnp.linalg.norm(pos)
        info = {"distance": distance, "nested": {"t": state.t}}
        return self._obs(state), state, -distance, distance > 3.0, state.t >= 20, info


def make_toy(gain: float = 0.5):
    env = ToyEnv()
    return env, {"gain": jnp.float32(gain)}


def test_spaces_follow_the_wrapped_env():
    gym_env = FunctionalGymEnv(*make_toy())
    assert gym_env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert gym_env.observation_space.shape == (3,)
    assert gym_env.observation_space.dtype == np.float32
    bev_env, params = envs.make("highway", observation="bev", bev={"size_px": 32})
    space = FunctionalGymEnv(bev_env, params).observation_space
    assert space == gymnasium.spaces.Box(0, 255, (32, 32, 5), np.uint8)
    both_env, params = envs.make("highway", observation="both", bev={"size_px": 32})
    space = FunctionalGymEnv(both_env, params).observation_space
    assert isinstance(space, gymnasium.spaces.Dict)
    assert space["bev"] == gymnasium.spaces.Box(0, 255, (32, 32, 5), np.uint8)
    assert space["vector"].shape == (both_env.vector_size,) and space["vector"].dtype == np.float32


def test_toy_env_passes_check_env_and_traces_reset_and_step_once():
    toy, params = make_toy()
    gym_env = FunctionalGymEnv(toy, params)
    check_env(gym_env, skip_render_check=True)
    for seed in range(3):
        gym_env.reset(seed=seed)
        for _ in range(5):
            gym_env.step(gym_env.action_space.sample())
    assert toy.traces == {"reset": 1, "step": 1}


def test_seeded_resets_and_steps_are_reproducible_and_seed_sensitive():
    gym_env = FunctionalGymEnv(*make_toy())

    def rollout(seed):
        obs = [gym_env.reset(seed=seed)[0]]
        for _ in range(4):
            obs.append(gym_env.step(np.array([0.3, -0.2], np.float32))[0])
        return np.stack(obs)

    np.testing.assert_array_equal(rollout(7), rollout(7))
    assert not np.allclose(rollout(7), rollout(8))


def test_step_returns_host_types():
    gym_env = FunctionalGymEnv(*make_toy())
    gym_env.reset(seed=0)
    obs, reward, terminated, truncated, info = gym_env.step(np.zeros(2, np.float32))
    assert isinstance(obs, np.ndarray) and obs.dtype == np.float32
    assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
    assert isinstance(info["distance"], float) and info["nested"]["t"] == 1


def test_step_before_reset_asks_for_a_reset():
    with pytest.raises(gymnasium.error.ResetNeeded):
        FunctionalGymEnv(*make_toy()).step(np.zeros(2, np.float32))


def test_highway_vector_env_passes_check_env():
    gym_env = FunctionalGymEnv(*envs.make("highway", observation="vector"))
    check_env(gym_env, skip_render_check=True)


def test_registered_bev_id_passes_check_env_with_rendering():
    gym_env = gymnasium.make(
        gym_adapter.HIGHWAY_BEV_ID, bev={"size_px": 48}, render_mode="rgb_array"
    )
    check_env(gym_env.unwrapped)
    obs, _ = gym_env.reset(seed=3)
    assert obs.shape == (48, 48, 5) and obs.dtype == np.uint8
    frame = gym_env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    gym_env.close()


def test_registered_vector_id_has_a_vector_observation():
    gym_env = gymnasium.make(gym_adapter.HIGHWAY_ID)
    obs, _ = gym_env.reset(seed=0)
    env, _ = envs.make("highway")
    assert obs.shape == env.observation_shape and obs.dtype == np.float32


def test_register_env_is_generic_and_passes_kwargs_to_the_factory():
    spec = gym_adapter.register_env(
        "asap_jax_test/Toy-v0", "tests.envs.test_gym_adapter:make_toy", gain=0.0, force=True
    )
    assert spec.kwargs["factory"] == "tests.envs.test_gym_adapter:make_toy"
    gym_env = gymnasium.make("asap_jax_test/Toy-v0")
    obs0, _ = gym_env.reset(seed=0)
    obs1 = gym_env.step(np.ones(2, np.float32))[0]
    np.testing.assert_allclose(obs1[:2], obs0[:2], atol=0.05)  # gain 0: only the 0.01 m noise
    assert gymnasium.make("asap_jax_test/Toy-v0", gain=1.0).unwrapped.params["gain"] == 1.0


def test_rgb_rendering_needs_a_highway_env():
    with pytest.raises(TypeError, match="HighwayConfig"):
        FunctionalGymEnv(*make_toy(), render_mode="rgb_array")
    with pytest.raises(ValueError, match="render_mode"):
        FunctionalGymEnv(*make_toy(), render_mode="human")


def test_readme_gymnasium_example_runs_in_a_fresh_interpreter():
    # The ids are registered by importing the package: no extra call, no test-suite state.
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    example = next(b for b in blocks if "gymnasium.make(" in b)
    check = (
        "\nassert obs.shape == env.observation_space.shape and skill_env.action_space.shape == (4,)"
    )
    result = subprocess.run(
        [sys.executable, "-c", example + check],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert result.returncode == 0, result.stderr[-2000:]


@pytest.mark.parametrize("env_id", [gym_ids.ROUNDABOUT_ID, gym_ids.INTERSECTION_ID])
def test_registered_junction_vector_ids_pass_check_env(env_id):
    gym_env = gymnasium.make(env_id, num_maps=1)
    check_env(gym_env.unwrapped, skip_render_check=True)
    obs, _ = gym_env.reset(seed=0)
    assert obs.shape == gym_env.unwrapped.env.observation_shape and obs.dtype == np.float32
    assert gym_env.action_space.shape == (2,)
    gym_env.close()


@pytest.mark.slow
def test_registered_junction_bev_id_passes_check_env():
    gym_env = gymnasium.make(gym_ids.INTERSECTION_BEV_ID, num_maps=1, bev={"size_px": 32})
    check_env(gym_env.unwrapped, skip_render_check=True)
    obs, _ = gym_env.reset(seed=0)
    assert obs.shape == (32, 32, 5) and obs.dtype == np.uint8
    gym_env.close()
