"""A gymnax environment (Pendulum-v1) trains through `GymnaxAdapter`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.adapters import GymnaxAdapter
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.testing.fakes import FAST_COMPILE
from asap_jax.training import TrainConfig, run
from asap_jax.types import Environment


def test_adapter_rescales_actions_to_the_box_and_follows_the_contract():
    env = GymnaxAdapter("Pendulum-v1")
    assert isinstance(env, Environment)
    assert (env.action_size, env.observation_shape) == (1, (3,))
    np.testing.assert_allclose(
        env.rescale(jnp.array([-1.0, 0.0, 1.0])[:, None])[:, 0], [-2.0, 0.0, 2.0]
    )
    key = jax.random.key(0)
    _, state = env.reset(key, env.default_params)
    ours = env.step(key, state, jnp.array([0.5]), env.default_params)
    theirs = env.env.step(key, state, jnp.array([1.0]), env.default_params)  # 0.5 → torque 1
    np.testing.assert_allclose(ours[0], theirs[0], rtol=1e-6)
    np.testing.assert_allclose(ours[5]["final_observation"], theirs[5]["final_observation"])


def test_adapter_rejects_discrete_action_spaces():
    with pytest.raises(ValueError, match="Box action space"):
        GymnaxAdapter("CartPole-v1")


def test_sac_trains_on_gymnax_pendulum_through_the_adapter():
    env = GymnaxAdapter("Pendulum-v1")
    sac = make_sac(
        SACConfig(hidden_sizes=(32, 32)),
        env.observation_shape,
        env.observation_dtype,
        env.action_size,
    )
    # 25 iterations × 8 decisions: each of the 2 envs finishes exactly one 200-step episode.
    config = TrainConfig(
        num_chunks=1,
        iterations_per_chunk=25,
        num_envs=2,
        rollout_steps=8,
        updates_per_iteration=4,
        batch_size=32,
        replay_capacity=2000,
        min_replay_size=64,
        eval_episodes=2,
        eval_max_steps=200,
    )
    _, history = run(
        config,
        env,
        env.default_params,
        sac,
        key=jax.random.key(0),
        progress=False,
        compiler_options=FAST_COMPILE,
    )
    last = history.records[-1]
    assert last["env_steps"] == 25 * 8 * 2
    assert last["train/episodes"] == 2 and last["train/episode_length"] == 200
    assert last["train/updates"] == 4 * (25 - 3)  # updates start once 64 transitions are in
    assert last["eval/ended"] == 1.0 and last["eval/length"] == 200
    for name in ("critic_loss", "actor_loss", "alpha", "q_mean", "episode_return"):
        assert np.isfinite(last[f"train/{name}"]), name
    assert last["train/episode_return"] < 0  # Pendulum rewards are costs
