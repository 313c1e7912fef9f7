"""Gymnasium adapter for functional environments.

``FunctionalGymEnv`` wraps any environment with the functional API of ``envs``:
``reset(key, params) -> (obs, state)``, ``step(key, state, action, params) -> (obs, state, reward,
terminated, truncated, info)``, ``action_size``, ``observation_shape`` and ``observation_dtype``.
``reset`` and ``step`` are jitted once per adapter; the host sees NumPy arrays and Python scalars.

Registered ids (``envs.gym_ids``, registered by ``import envs``):

    asap_jax/Highway-v0      control space [steer, accel], vector observation
    asap_jax/HighwayBEV-v0   control space [steer, accel], (200, 200, 5) uint8 BEV observation

``gymnasium.make(id, **kwargs)`` passes ``kwargs`` to ``envs.make`` (static config fields or
traced parameters, e.g. ``bev={"size_px": 64}`` or ``traffic_density=0.2``). Other functional
environments (a skill-space env, say) are registered with ``register_env(id, "module:factory")``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

from envs.gym_ids import (
    ENTRY_POINT,
    HIGHWAY_BEV_ID,
    HIGHWAY_ID,
    register_env,
    register_highway_envs,
)
from envs.highway.config import HighwayConfig
from envs.render import render_rgb
from envs.types import SceneEnv

__all__ = [
    "ENTRY_POINT",
    "HIGHWAY_BEV_ID",
    "HIGHWAY_ID",
    "FunctionalGymEnv",
    "make_gym_env",
    "register_env",
    "register_highway_envs",
]


def _highway_config_of(env: Any) -> HighwayConfig:
    """The ``HighwayConfig`` of a scene environment (``envs.types.SceneEnv``)."""
    config = env.config if isinstance(env, SceneEnv) else None
    if not isinstance(config, HighwayConfig):
        raise TypeError(
            f"Cannot render an environment of type {type(env).__name__}: render_mode='rgb_array' "
            "needs a scene environment (envs.types.SceneEnv: a highway env or a wrapper of one) "
            "whose config is a HighwayConfig."
        )
    return config


def _space(shape: Any, dtype: Any) -> spaces.Space:
    """Observation space of one observation shape/dtype (dicts give a ``spaces.Dict``)."""
    if isinstance(shape, dict):
        return spaces.Dict({k: _space(shape[k], dtype[k]) for k in shape})
    dtype = np.dtype(dtype)
    if dtype == np.uint8:
        return spaces.Box(0, 255, tuple(shape), np.uint8)
    if np.issubdtype(dtype, np.floating):
        return spaces.Box(-np.inf, np.inf, tuple(shape), dtype)
    raise ValueError(f"Unsupported observation dtype {dtype}; expected uint8 or a float type.")


def _to_host(tree: Any) -> Any:
    """Device arrays to NumPy arrays, 0-d arrays to Python scalars (nested dicts kept)."""
    tree = jax.device_get(tree)
    return jax.tree_util.tree_map(lambda x: x.item() if np.ndim(x) == 0 else np.asarray(x), tree)


class FunctionalGymEnv(gymnasium.Env):
    """A ``gymnasium.Env`` around one functional environment.

    Args:
        env: functional environment (``reset``, ``step``, ``action_size``, ``observation_shape``,
            ``observation_dtype``; ``default_params()`` when ``params`` is omitted).
        params: traced parameters passed to every ``reset``/``step``.
        render_mode: ``None`` or ``"rgb_array"`` (``render_rgb`` of the highway scene
            ``env.scene(state)``; needs an ``envs.types.SceneEnv``).
        render_size_px: side of the rendered frame in pixels.
        render_meters_per_px: ground resolution of the rendered frame, m/px.

    Seeding: ``reset(seed=s)`` reseeds ``self.np_random``; every reset draws its JAX key from it
    and each step splits a fresh key from the reset's, so an episode is a function of the seed and
    the actions.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        env: Any,
        params: Any = None,
        *,
        render_mode: str | None = None,
        render_size_px: int = 400,
        render_meters_per_px: float = 0.25,
    ):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}."
            )
        self.env = env
        self.params = params if params is not None else env.default_params()
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, (int(env.action_size),), np.float32)
        self.observation_space = _space(env.observation_shape, env.observation_dtype)
        self._reset_fn = jax.jit(env.reset)
        self._step_fn = jax.jit(env.step)
        self._render_fn: Callable[[Any], jax.Array] | None = None
        if render_mode == "rgb_array":
            config = _highway_config_of(env)
            self._render_fn = jax.jit(
                lambda state: render_rgb(
                    config,
                    env.scene(state),
                    size_px=render_size_px,
                    meters_per_px=render_meters_per_px,
                )
            )
        self._key: jax.Array | None = None
        self._state: Any = None

    @property
    def state(self) -> Any:
        """The current functional state (``None`` before the first reset)."""
        return self._state

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Start an episode; ``options`` is not used."""
        super().reset(seed=seed)
        del options
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self._key, reset_key = jax.random.split(key)
        obs, self._state = self._reset_fn(reset_key, self.params)
        return _to_host(obs), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """One step of the wrapped env with ``action`` of shape (action_size,) in [-1, 1]."""
        if self._state is None:
            raise gymnasium.error.ResetNeeded("Call reset() before step().")
        action = jnp.asarray(np.asarray(action, np.float32).reshape(self.action_space.shape))
        self._key, step_key = jax.random.split(self._key)
        obs, self._state, reward, terminated, truncated, info = self._step_fn(
            step_key, self._state, action, self.params
        )
        obs, reward, terminated, truncated, info = _to_host(
            (obs, reward, terminated, truncated, info)
        )
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        """(H, W, 3) uint8 top-down frame in ``"rgb_array"`` mode, else ``None``."""
        if self._render_fn is None:
            return None
        if self._state is None:
            raise gymnasium.error.ResetNeeded("Call reset() before render().")
        return np.asarray(self._render_fn(self._state))


def make_gym_env(
    factory: str = "envs:make", render_mode: str | None = None, **kwargs: Any
) -> FunctionalGymEnv:
    """Entry point of the registered ids: ``FunctionalGymEnv(*factory(**kwargs))``.

    Args:
        factory: ``"module:function"`` returning ``(env, params)``, e.g. ``"envs:make"``.
        render_mode: passed to ``FunctionalGymEnv``.
        **kwargs: passed to the factory (for ``envs:make``: ``name`` and the overrides).
    """
    module_name, _, attr = factory.partition(":")
    if not module_name or not attr:
        raise ValueError(f"factory must look like 'package.module:function', got {factory!r}.")
    env, params = getattr(importlib.import_module(module_name), attr)(**kwargs)
    return FunctionalGymEnv(env, params, render_mode=render_mode)
