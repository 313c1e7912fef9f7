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
    default_params,
    validate_params,
)
from envs.highway.env import HighwayEnv
from envs.highway.state import Ego, EnvState, Traffic
from envs.road import Road
from envs.types import SceneEnv
from envs.wrappers import AutoResetWrapper, VmapWrapper, Wrapper

__all__ = [
    "AutoResetWrapper",
    "BEVConfig",
    "Ego",
    "EnvParams",
    "EnvState",
    "HighwayConfig",
    "HighwayEnv",
    "Road",
    "SceneEnv",
    "Traffic",
    "VmapWrapper",
    "Wrapper",
    "make",
    "registered",
    "validate_params",
]

_ENVS = {"highway": (HighwayEnv, HighwayConfig)}

# Importing the package registers its Gymnasium ids (``envs.gym_ids``); the simulator behind
# them is built only by ``gymnasium.make``.
register_highway_envs()


def registered() -> tuple[str, ...]:
    """Names accepted by ``make``."""
    return tuple(_ENVS)


def make(name: str, config: HighwayConfig | None = None, **overrides: Any) -> tuple[Any, EnvParams]:
    """Build an environment and its default parameters.

    Args:
        name: environment name (``"highway"``).
        config: a full static config to start from (defaults to ``HighwayConfig()``).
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
    if isinstance(cfg_over.get("bev"), dict):
        base_bev = (config or config_cls()).bev
        cfg_over["bev"] = dataclasses.replace(base_bev, **cfg_over["bev"])
    config = dataclasses.replace(config or config_cls(), **cfg_over)
    values = {k: v for k, v in overrides.items() if k in param_fields}
    validate_params(EnvParams().replace(**values))  # types, ranges, float32 overflow
    params = default_params().replace(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})
    return env_cls(config), params
