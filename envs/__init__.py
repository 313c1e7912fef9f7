"""Driving environments as pure JAX functions.

Importing the package registers the Gymnasium ids ``asap_jax/Highway-v0`` and
``asap_jax/HighwayBEV-v0`` (``envs.gym_ids``).

``envs.make("highway", **overrides) -> (env, params)``; ``overrides`` may name any field of
``HighwayConfig`` (static: shapes, episode generation) or ``EnvParams`` (traced: behaviour gains,
speeds, reward weights). ``envs.types.SceneEnv`` is the contract the environment and every
``envs.Wrapper`` implement.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

from envs.gym_ids import register_highway_envs
from envs.highway.config import (
    BEVConfig,
    EnvParams,
    HighwayConfig,
    validate_params,
)
from envs.highway.env import HighwayEnv
from envs.highway.state import Ego, EnvState, Traffic
from envs.junction.config import JunctionConfig
from envs.junction.env import JunctionEnv
from envs.road import Road
from envs.types import SceneEnv
from envs.wrappers import AutoResetWrapper, PooledAutoResetWrapper, VmapWrapper, Wrapper

__all__ = [
    "AutoResetWrapper",
    "BEVConfig",
    "Ego",
    "EnvParams",
    "EnvState",
    "HighwayConfig",
    "HighwayEnv",
    "JunctionConfig",
    "JunctionEnv",
    "PooledAutoResetWrapper",
    "Road",
    "SceneEnv",
    "Traffic",
    "VmapWrapper",
    "Wrapper",
    "make",
    "registered",
    "validate_params",
]

_ENVS = {
    "highway": (HighwayEnv, HighwayConfig),
    "roundabout": (JunctionEnv, JunctionConfig),
    "intersection": (JunctionEnv, JunctionConfig),
}

# Importing the package registers its Gymnasium ids (``envs.gym_ids``); the simulator behind
# them is built only by ``gymnasium.make``.
register_highway_envs()


def registered() -> tuple[str, ...]:
    """Names accepted by ``make``."""
    return tuple(_ENVS)


def make(
    name: str, config: HighwayConfig | JunctionConfig | None = None, **overrides: Any
) -> tuple[Any, EnvParams]:
    """Build an environment and its default parameters.

    Args:
        name: environment name: ``"highway"``, ``"roundabout"`` or ``"intersection"`` (the
            lane-graph scenarios, ``envs.junction``).
        config: a full static config to start from (defaults to ``HighwayConfig()``, or
            ``JunctionConfig(scenario=name)``).
        **overrides: fields of the static config or of ``EnvParams``; ``bev`` may be a dict of
            ``BEVConfig`` fields.

    Returns:
        ``(env, params)``.

    Raises:
        ValueError: unknown name or override, or an impossible configuration.
    """
    if name not in _ENVS:
        raise ValueError(f"Unknown environment {name!r}; available: {', '.join(_ENVS)}.")
    env_cls, config_cls = _ENVS[name]
    config_fields = {f.name for f in dataclasses.fields(config_cls)}
    param_fields = {f.name for f in dataclasses.fields(EnvParams)}
    unknown = set(overrides) - config_fields - param_fields
    if unknown:
        raise ValueError(
            f"Unknown option(s) for {name!r}: {', '.join(sorted(unknown))}. Static options: "
            f"{', '.join(sorted(config_fields))}. Traced parameters: "
            f"{', '.join(sorted(param_fields))}."
        )
    cfg_over = {k: v for k, v in overrides.items() if k in config_fields}
    if config is None:
        config = config_cls(scenario=name) if config_cls is JunctionConfig else config_cls()
    elif not isinstance(config, config_cls):
        raise ValueError(
            f"make({name!r}): config must be a {config_cls.__name__}, got {type(config).__name__}."
        )
    if config_cls is JunctionConfig and cfg_over.get("scenario", name) != name:
        raise ValueError(
            f"make({name!r}): scenario must be {name!r}, got {cfg_over['scenario']!r}."
        )
    if isinstance(cfg_over.get("bev"), dict):
        cfg_over["bev"] = dataclasses.replace(config.bev, **cfg_over["bev"])
    config = dataclasses.replace(config, **cfg_over)
    values = {k: v for k, v in overrides.items() if k in param_fields}
    validate_params(EnvParams().replace(**values))  # types, ranges, float32 overflow
    env = env_cls(config)
    params = env.default_params().replace(
        **{k: jnp.asarray(v, jnp.float32) for k, v in values.items()}
    )
    return env, params
