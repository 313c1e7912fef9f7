"""Wrappers around the functional environment contract, each with one job.

Every wrapper exposes the same surface as the environment it wraps: ``reset(key, params)``,
``step(key, state, action, params)``, ``observe(state, params)``, ``action_size``,
``observation_shape``, ``observation_dtype`` and ``default_params()``; other attributes are
forwarded to the wrapped environment.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


class Wrapper:
    """Forwards everything to the wrapped environment."""

    def __init__(self, env: Any):
        self.env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, key, params):
        return self.env.reset(key, params)

    def step(self, key, state, action, params):
        return self.env.step(key, state, action, params)

    @property
    def unwrapped(self) -> Any:
        """The innermost environment."""
        env = self.env
        while isinstance(env, Wrapper):
            env = env.env
        return env


def _select(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


class AutoResetWrapper(Wrapper):
    """Starts a new episode as soon as one ends (gymnax v1 convention).

    On the step that ends an episode, the returned observation and state belong to the new
    episode, ``info["final_observation"]`` holds the last observation of the finished one (on
    other steps it equals the observation) and ``info["metrics"]`` still holds the finished
    episode's metrics. The reset uses a key split from the step key.

    Cost: under ``vmap`` both branches run, so every step also draws a reset state; the reset
    observation is computed only once, on the selected state.
    """

    def step(self, key, state, action, params):
        step_key, reset_key = jax.random.split(key)
        obs, next_state, reward, terminated, truncated, info = self.env.step(
            step_key, state, action, params
        )
        done = terminated | truncated
        reset_state = self.env.reset_state(reset_key, params)
        new_state = _select(done, reset_state, next_state)
        new_obs = _select(done, self.env.observe(reset_state, params), obs)
        info = dict(info, final_observation=obs)
        return new_obs, new_state, reward, terminated, truncated, info


class VmapWrapper(Wrapper):
    """Batches ``reset`` and ``step`` over a leading axis of keys, states and actions.

    ``params`` are shared by every environment; ``reset`` takes a batch of keys (B, 2).
    """

    def reset(self, key, params):
        return jax.vmap(self.env.reset, in_axes=(0, None))(key, params)

    def step(self, key, state, action, params):
        return jax.vmap(self.env.step, in_axes=(0, 0, 0, None))(key, state, action, params)

    def observe(self, state, params):
        return jax.vmap(self.env.observe, in_axes=(0, None))(state, params)
