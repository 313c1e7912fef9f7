"""Shared types: the environment contract every trainer in `asap_jax` accepts, and transitions.

The contract is structural (a `typing.Protocol`): any object with these attributes and functions
plugs in, whether it is our highway env, its skill-space wrapper, a gymnax environment behind
`asap_jax.adapters.GymnaxAdapter`, or a tiny test task.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import numpy as np

PyTree = Any
EnvState = Any
EnvParams = Any
Info = dict[str, Any]
Metrics = dict[str, jax.Array]

# A policy as the trainer and `evaluate` call it: a batch of observations (B, *obs_shape) and a
# key in, a batch of actions (B, action_size) in [-1, 1] out.
PolicyFn = Callable[[jax.Array, jax.Array], jax.Array]


@runtime_checkable
class Environment(Protocol):
    """A functional, single-environment, auto-resetting environment.

    All functions are pure and act on one environment; trainers batch them with `jax.vmap`
    (`in_axes=(0, 0, 0, None)` for `step`, params shared).

    Attributes:
        action_size: number of action dimensions. Actions are float32 in [-1, 1]^action_size;
            mapping them to physical units is the environment's job.
        observation_shape: shape of one observation, e.g. `(obs_dim,)` or `(H, W, C)`; an
            environment with dict observations gives a dict of shapes (the highway env's
            `"both"` mode: `{"vector": (obs_dim,), "bev": (H, W, C)}`).
        observation_dtype: `float32` for vector observations or `uint8` for images (H, W, C)
            (a dict of dtypes for dict observations); networks scale uint8 images to [0, 1]
            themselves.

    Auto-reset: when `terminated | truncated`, `step` returns the observation and state of a new
    episode, and `info["final_observation"]` holds the true last observation of the finished
    episode (on non-final steps it equals the returned observation). Trainers bootstrap from
    `info["final_observation"]` and cut bootstrapping only on `terminated`, so truncation by a
    time limit is handled correctly.

    Optional `info` entries the trainers understand:
        `info["metrics"]`: dict of float32 scalars describing the episode (e.g. success,
            road_completion, collision), valid on the final step of an episode. Trainers average
            them over the episodes that ended and log them as `train/<name>` / `eval/<name>`.
        `info["scene"]`: a compact pytree from which the observation `info["final_observation"]`
            can be re-rendered (see `asap_jax.training.CompactReplay`).
    """

    action_size: int
    observation_shape: tuple[int, ...] | dict[str, tuple[int, ...]]
    observation_dtype: Any

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[PyTree, EnvState]:
        """Starts an episode. Returns `(obs, state)`, obs of shape `observation_shape`.

        The observation is an array, or a dict of arrays where `observation_shape` is a dict.
        """
        ...

    def step(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[PyTree, EnvState, jax.Array, jax.Array, jax.Array, Info]:
        """Advances one decision step with `action` of shape `(action_size,)` in [-1, 1].

        Returns:
            `(obs, state, reward, terminated, truncated, info)`: reward a float32 scalar,
            terminated / truncated boolean scalars, info a dict with at least
            `"final_observation"`.
        """
        ...


class Transition(NamedTuple):
    """One off-policy transition (s, a, r, s') as stored in replay; add a leading batch axis.

    Attributes:
        obs: observation s_t, `observation_shape` (or the compact scene of s_t).
        action: (action_size,) float32 in [-1, 1], the action executed in the env.
        reward: () float32, r_t (for a skill env: the reward summed over the skill).
        next_obs: the true s_{t+1} (pre-reset final observation on episode ends), or its scene.
        terminated: () float32, 1.0 when s_{t+1} is terminal, so no bootstrapping from it.
    """

    obs: PyTree
    action: jax.Array
    reward: jax.Array
    next_obs: PyTree
    terminated: jax.Array


def is_uint8(dtype: Any) -> bool:
    """Whether `dtype` denotes uint8 (image observations)."""
    return np.dtype(dtype) == np.uint8
