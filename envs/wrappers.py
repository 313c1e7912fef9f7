"""Wrappers around the functional environment contract, each with one job.

Every wrapper exposes the surface of the environment it wraps: the ``envs.types.SceneEnv``
members (``reset``, ``step``, ``reset_state``, ``observe``, ``transition``, ``end_flags``,
``metrics``, ``timed_out``, ``scene``, ``config``, ``action_size``, ``observation_shape``,
``observation_dtype`` and ``default_params()``) are forwarded explicitly, so structural checks
such as ``isinstance(wrapper, SceneEnv)`` see them; other attributes are forwarded through
``__getattr__``. A wrapper that changes one of them overrides it; one that wraps the state in
a pytree of its own also overrides ``scene``.

Wrappers compare and hash by identity, like the environments they wrap, so jitted functions
that take one as a static argument retrace only for a new wrapper object.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from envs import validation
from envs.highway.state import Ego, EnvState


class Wrapper:
    """Forwards everything to the wrapped environment.

    Args:
        env: the wrapped environment (``envs.HighwayEnv`` or another wrapper).
    """

    def __init__(self, env: Any):
        self.env = env

    def __getattr__(self, name: str) -> Any:
        if name == "env":  # not set yet (a copy or unpickling in progress)
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def unwrapped(self) -> Any:
        """The innermost environment."""
        env = self.env
        while isinstance(env, Wrapper):
            env = env.env
        return env

    # ------------------------------------------------------------------ spaces and config

    @property
    def config(self) -> Any:
        """The wrapped environment's static config."""
        return self.env.config

    @property
    def action_size(self) -> int:
        """Number of action dimensions (as the wrapped environment)."""
        return self.env.action_size

    @property
    def observation_shape(self) -> Any:
        """Shape of one observation (as the wrapped environment)."""
        return self.env.observation_shape

    @property
    def observation_dtype(self) -> Any:
        """dtype of one observation (as the wrapped environment)."""
        return self.env.observation_dtype

    def default_params(self) -> Any:
        """The wrapped environment's default parameters."""
        return self.env.default_params()

    # ------------------------------------------------------------------ episode

    def reset_state(self, key: jax.Array, params: Any) -> Any:
        """A new episode's state, without the observation."""
        return self.env.reset_state(key, params)

    def reset(self, key: jax.Array, params: Any) -> tuple[Any, Any]:
        """Start an episode. Returns ``(obs, state)``."""
        return self.env.reset(key, params)

    def step(self, key: jax.Array, state: Any, action: jax.Array, params: Any) -> tuple:
        """One decision step: ``(obs, state, reward, terminated, truncated, info)``."""
        return self.env.step(key, state, action, params)

    def observe(self, state: Any, params: Any) -> Any:
        """The observation of ``state``."""
        return self.env.observe(state, params)

    def transition(
        self, key: jax.Array, state: Any, move_ego: Callable[[Ego], Ego], params: Any
    ) -> tuple:
        """One simulation step of the wrapped environment, without the observation."""
        return self.env.transition(key, state, move_ego, params)

    def end_flags(self, state: Any) -> tuple[jax.Array, jax.Array]:
        """``(terminated, truncated)`` of ``state``."""
        return self.env.end_flags(state)

    def metrics(self, state: Any) -> dict[str, jax.Array]:
        """Episode metrics of ``state``."""
        return self.env.metrics(state)

    def timed_out(self, state: Any) -> jax.Array:
        """Whether the time limit ended the episode of ``state``."""
        return self.env.timed_out(state)

    def scene(self, state: Any) -> EnvState:
        """The highway ``EnvState`` inside ``state``."""
        return self.env.scene(state)


def _select(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


class AutoResetWrapper(Wrapper):
    """Starts a new episode as soon as one ends (gymnax v1 convention).

    On the step that ends an episode, the returned observation and state belong to the new
    episode, ``info["final_observation"]`` holds the last observation of the finished one (on
    other steps it equals the observation), ``info["scene"]`` its scene (when the wrapped env
    has ``scene``) and ``info["metrics"]`` still holds the finished episode's metrics. The
    reset uses a key split from the step key.

    Cost: under ``vmap`` both branches run, so every step also draws a reset state; the reset
    observation is computed only once, on the selected state.
    """

    def step(self, key, state, action, params):
        """One step of the wrapped environment, then a reset where the episode ended."""
        step_key, reset_key = jax.random.split(key)
        obs, next_state, reward, terminated, truncated, info = self.env.step(
            step_key, state, action, params
        )
        done = terminated | truncated
        reset_state = self.env.reset_state(reset_key, params)
        new_state = _select(done, reset_state, next_state)
        new_obs = _select(done, self.env.observe(reset_state, params), obs)
        info = dict(info, final_observation=obs)
        if hasattr(self.env, "scene"):
            # The scene ``final_observation`` is rendered from (compact replay re-renders it);
            # dropped by XLA when nothing reads it.
            info["scene"] = self.env.scene(next_state)
        return new_obs, new_state, reward, terminated, truncated, info


class VmapWrapper(Wrapper):
    """Batches ``reset``, ``step``, ``observe`` and ``scene`` over a leading axis.

    ``params`` are shared by every environment; ``reset`` takes a batch of keys (B, 2) (or (B,)
    typed keys), ``step`` batches of keys, states and actions (B, action_size).
    """

    def reset(self, key, params):
        """Start B episodes from B keys. Returns ``(obs, state)`` with a leading axis B."""
        return jax.vmap(self.env.reset, in_axes=(0, None))(key, params)

    def step(self, key, state, action, params):
        """Advance B environments one decision step each."""
        return jax.vmap(self.env.step, in_axes=(0, 0, 0, None))(key, state, action, params)

    def observe(self, state, params):
        """The observations of B states."""
        return jax.vmap(self.env.observe, in_axes=(0, None))(state, params)

    def scene(self, state):
        """The B highway scenes of B states, as one ``EnvState`` with a leading axis B."""
        return jax.vmap(self.env.scene)(state)


class PooledAutoResetWrapper(VmapWrapper):
    """Batched auto-reset from a small pool of reset states drawn once per step.

    A :class:`VmapWrapper` (batched ``reset``, ``observe`` and ``scene``) whose ``step``
    restarts finished episodes
    like :class:`AutoResetWrapper` (same outputs and ``info`` keys), but draws only
    ``num_resets`` = R new episode states per step for the whole batch instead of one per
    environment (as EnvPool and Craftax's optimistic reset do): the k-th environment, in batch
    order, whose episode ended on this step starts from pool state k mod R. Under vmap
    ``AutoResetWrapper`` draws and observes B reset states on every step, whether or not an
    episode ended, which is a large share of a cheap step; here it is R of each.

    Pool state k is ``env.reset_state`` of environment k's reset key (the second half of
    ``jax.random.split`` of its step key, as ``AutoResetWrapper`` splits it), so the result is a
    pure function of the keys. When more than R episodes end on one step, some of them start
    from the same state; they then diverge with their own keys and actions. Choose R at least
    the number of episodes that end per step (B / mean episode length), more where episodes
    end together, e.g. at a shared time limit.

    Args:
        env: the per-environment environment (not batched).
        num_resets: R >= 1, reset states drawn per step; at most the batch size.
    """

    def __init__(self, env: Any, num_resets: int):
        super().__init__(env)
        self.num_resets = validation.check_int(
            "PooledAutoResetWrapper", "num_resets", num_resets, lo=1
        )

    def step(self, key, state, action, params):
        """One step of B environments, then restarts from the pool where an episode ended.

        Args:
            key: (B,) keys (or (B, 2) raw keys), one per environment.
            state: B states (leading axis B).
            action: (B, action_size) actions.
            params: shared environment parameters.

        Returns:
            ``(obs, state, reward, terminated, truncated, info)`` with a leading axis B, as
            ``VmapWrapper(AutoResetWrapper(env)).step`` returns them.
        """
        batch = jax.tree_util.tree_leaves(state)[0].shape[0]
        if jnp.shape(key)[:1] != (batch,):
            raise ValueError(
                f"PooledAutoResetWrapper.step takes one key per environment, a leading axis of "
                f"{batch}; got keys of shape {jnp.shape(key)}."
            )
        if self.num_resets > batch:
            raise ValueError(
                f"PooledAutoResetWrapper: num_resets={self.num_resets} exceeds the batch of "
                f"{batch} environments; use at most {batch}."
            )
        step_key, reset_key = jax.vmap(jax.random.split, out_axes=1)(key)
        obs, next_state, reward, terminated, truncated, info = jax.vmap(
            self.env.step, in_axes=(0, 0, 0, None)
        )(step_key, state, action, params)
        done = terminated | truncated
        pool = jax.vmap(self.env.reset_state, in_axes=(0, None))(
            reset_key[: self.num_resets], params
        )
        pool_obs = jax.vmap(self.env.observe, in_axes=(0, None))(pool, params)
        slot = jnp.mod(jnp.cumsum(done.astype(jnp.int32)) - 1, self.num_resets)
        restart = jax.tree_util.tree_map(lambda leaf: leaf[slot], (pool, pool_obs))
        new_state = jax.vmap(_select)(done, restart[0], next_state)
        new_obs = jax.vmap(_select)(done, restart[1], obs)
        info = dict(info, final_observation=obs)
        if hasattr(self.env, "scene"):
            info["scene"] = jax.vmap(self.env.scene)(next_state)
        return new_obs, new_state, reward, terminated, truncated, info
