"""Adapters from other functional environment APIs to `asap_jax.types.Environment`."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


class GymnaxAdapter:
    """A gymnax (>= 1.0) environment with a continuous Box action space, as our contract.

    - Actions in [−1, 1]^A are rescaled affinely to the Box bounds [low, high].
    - gymnax 1.0's `step` already auto-resets and returns `info["final_observation"]`; the
      adapter keeps that and drops gymnax's extra info entries that are not arrays we use.
    - Observations are returned as float32 with the Box's shape.

    Args:
        env_id_or_env: a gymnax id such as "Pendulum-v1", or a gymnax `Environment` instance.
        params: gymnax env params (default: the env's `default_params`); also exposed as
            `default_params` for `reset`/`step` callers.
        **make_kwargs: forwarded to `gymnax.make` when an id is given.
    """

    def __init__(self, env_id_or_env: str | Any, params: Any = None, **make_kwargs):
        import gymnax
        from gymnax.environments import spaces

        if isinstance(env_id_or_env, str):
            env, default_params = gymnax.make(env_id_or_env, **make_kwargs)
        else:
            env, default_params = env_id_or_env, env_id_or_env.default_params
        self.env = env
        self.default_params = default_params if params is None else params
        action_space = env.action_space(self.default_params)
        if not isinstance(action_space, spaces.Box):
            raise ValueError(
                f"GymnaxAdapter needs a continuous Box action space; {env.name} has "
                f"{type(action_space).__name__}"
            )
        shape = tuple(action_space.shape)
        if len(shape) != 1:
            raise ValueError(f"GymnaxAdapter supports 1-D action spaces, got shape {shape}")
        self.action_size = int(shape[0])
        self._low = jnp.broadcast_to(jnp.asarray(action_space.low, jnp.float32), shape)
        self._high = jnp.broadcast_to(jnp.asarray(action_space.high, jnp.float32), shape)
        self.observation_shape = tuple(env.observation_space(self.default_params).shape)
        self.observation_dtype = jnp.float32

    def rescale(self, action: jax.Array) -> jax.Array:
        """[−1, 1]^A → [low, high]^A (affine; inputs are clipped to [−1, 1] first)."""
        action = jnp.clip(action, -1.0, 1.0)
        return self._low + 0.5 * (action + 1.0) * (self._high - self._low)

    def reset(self, key: jax.Array, params: Any) -> tuple[jax.Array, Any]:
        obs, state = self.env.reset(key, params)
        return jnp.asarray(obs, jnp.float32).reshape(self.observation_shape), state

    def step(self, key: jax.Array, state: Any, action: jax.Array, params: Any):
        out = self.env.step(key, state, self.rescale(action), params)
        if len(out) != 6:
            raise RuntimeError(
                "GymnaxAdapter needs gymnax >= 1.0 (step returning obs, state, reward, "
                f"terminated, truncated, info); this gymnax returned {len(out)} values"
            )
        obs, state, reward, terminated, truncated, info = out
        as_obs = lambda x: jnp.asarray(x, jnp.float32).reshape(self.observation_shape)
        new_info = {"final_observation": as_obs(info["final_observation"])}
        return (
            as_obs(obs),
            state,
            jnp.asarray(reward, jnp.float32),
            jnp.asarray(terminated, bool),
            jnp.asarray(truncated, bool),
            new_info,
        )
