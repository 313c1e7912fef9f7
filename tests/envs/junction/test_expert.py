"""The junction expert (``envs.junction.expert``): its settings are checked, and on a small
batch of roundabout episodes with the demonstrations' perturbation it arrives above a floor.

Over 256 episodes it arrives in 85 % with 2.3 % collisions (README); the floor here is one
fixed-seed batch of 8 (5 arrive, 2 crash on this machine), deterministic on one machine, so it
catches a regression, not a small drift."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import ego as ego_lib
from envs.junction import expert as expert_lib

EPISODES = 8


@pytest.mark.parametrize(
    "field, value", [("desired_speed", -1.0), ("noise_std", math.nan), ("conflict_margin_m", -0.5)]
)
def test_bad_settings_are_refused_with_the_field_named(field, value):
    with pytest.raises(ValueError, match=field):
        expert_lib.JunctionExpertConfig(**{field: value})


@pytest.mark.slow
def test_expert_arrives_without_crashing_on_a_small_roundabout_batch():
    env, params = envs.make("roundabout")
    expert = expert_lib.JunctionExpertConfig()
    reset_keys, run_keys = jnp.split(jax.random.split(jax.random.key(3), 2 * EPISODES), 2)
    states = jax.jit(jax.vmap(env.reset_state, (0, None)))(reset_keys, params)
    num_steps = int(np.max(np.asarray(states.time_limit)))  # every episode ends by then

    def episode(state, run_key):
        def body(carry, k):
            st, memory = carry
            act_key, step_key = jax.random.split(k)
            action, memory, info = expert_lib.expert_step(env, expert, st, memory, act_key)
            move = lambda e: ego_lib.bicycle_step(env.config, e, action)
            new = env.transition(step_key, st, move, params)[0]
            new = jax.tree.map(lambda a, b: jnp.where(st.done, a, b), st, new)
            return (new, memory), info.waiting & ~st.done

        (final, _), waiting = jax.lax.scan(
            body, (state, expert_lib.initial_memory()), jax.random.split(run_key, num_steps)
        )
        return final, jnp.any(waiting)

    final, waited = jax.jit(jax.vmap(episode))(states, run_keys)
    arrived = np.asarray(final.arrived & ~final.crashed & ~final.out_of_road)
    print(f"roundabout expert: {arrived.sum()}/{EPISODES} arrived, waited in {waited.sum()}")
    assert arrived.sum() >= 5
    assert np.asarray(final.crashed).sum() <= 2
    assert np.any(np.asarray(waited))  # it met traffic at a junction and yielded
