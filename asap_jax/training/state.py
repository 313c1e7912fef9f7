"""The training loop's data: its settings, its state and the bundle of its pure functions."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from asap_jax.agents.replay import ReplayBuffer, ReplayState
from asap_jax.types import Metrics, PyTree, Transition
from envs import validation


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static training-loop settings.

    Attributes:
        num_chunks: chunks in the run (a run can be extended by resuming with a larger value).
        iterations_per_chunk: iterations per jitted chunk (metrics/eval/checkpoint granularity).
        num_envs: parallel environments.
        rollout_steps: decisions per env per iteration (PPO: the rollout length T).
        updates_per_iteration: SAC gradient updates per iteration (ignored by PPO, whose
            update count is set by PPOConfig.num_epochs and minibatch_size).
        batch_size: SAC replay batch per update (the release: 128 skill space, 64 control).
        replay_capacity: SAC replay size in transitions, per seed.
        min_replay_size: SAC updates start once the replay holds this many transitions.
        random_steps: the first `random_steps` env steps (summed over envs) use uniform random
            actions (0 as released).
        eval_every_chunks: evaluate after every N chunks (0: never).
        eval_episodes: episodes per evaluation (vmapped).
        eval_max_steps: step budget per evaluation episode.
        checkpoint_every_chunks: checkpoint after every N chunks (0: only at the end and on
            SIGINT/SIGTERM).
        keep_checkpoints: checkpoints kept on disk.
    """

    num_chunks: int = 10
    iterations_per_chunk: int = 100
    num_envs: int = 1
    rollout_steps: int = 1
    updates_per_iteration: int = 1
    batch_size: int = 128
    replay_capacity: int = 100_000
    min_replay_size: int = 128
    random_steps: int = 0
    eval_every_chunks: int = 1
    eval_episodes: int = 10
    eval_max_steps: int = 1000
    checkpoint_every_chunks: int = 10
    keep_checkpoints: int = 2

    def __post_init__(self):
        positive = (
            "num_chunks",
            "iterations_per_chunk",
            "num_envs",
            "rollout_steps",
            "updates_per_iteration",
            "batch_size",
            "replay_capacity",
            "min_replay_size",
            "eval_episodes",
            "eval_max_steps",
            "keep_checkpoints",
        )
        for name in positive:
            validation.check_int("TrainConfig", name, getattr(self, name), lo=1)
        for name in ("random_steps", "eval_every_chunks", "checkpoint_every_chunks"):
            validation.check_int("TrainConfig", name, getattr(self, name), lo=0)
        if self.min_replay_size > self.replay_capacity:
            raise ValueError(
                f"TrainConfig.min_replay_size={self.min_replay_size} exceeds replay_capacity="
                f"{self.replay_capacity}; updates would never start"
            )
        if self.num_envs * self.rollout_steps > self.replay_capacity:
            raise ValueError(
                f"one iteration adds num_envs × rollout_steps = "
                f"{self.num_envs * self.rollout_steps} transitions, more than replay_capacity="
                f"{self.replay_capacity}"
            )


class CompactReplay(NamedTuple):
    """Store scenes instead of observations in replay and re-render sampled batches.

    For large image observations (a 200×200×5 BEV is 200 KB; its scene, a few KB). With this
    hook the replay item is `Transition(obs=scene_t, ..., next_obs=scene_{t+1})` and every sampled
    batch is mapped through `render_fn` before the update.

    Attributes:
        render_fn: scene → observation for one example (vmapped by the trainer); must give
            exactly the observation the env would (same shape and dtype).
        scene_fn: env state → scene of the observation returned with that state (used for s_t,
            including right after a reset).

    The env must put in `info["scene"]` the scene of `info["final_observation"]` (the true
    s_{t+1}, before any auto-reset), so that render_fn(info["scene"]) == final_observation.
    """

    render_fn: Callable[[PyTree], jax.Array]
    scene_fn: Callable[[Any], PyTree]


@struct.dataclass
class TrainState:
    """The whole training state of one seed; everything a resume needs.

    Attributes:
        agent: the learner state (SACState or PPOState).
        env_state: (num_envs, ...) env states.
        obs: (num_envs, *obs_shape) current observations.
        scene: (num_envs, ...) scenes of `obs` with CompactReplay, else None.
        replay: ReplayState (SAC) or None (PPO).
        key: PRNG key of the training stream.
        episode_return: (num_envs,) float32 return of the running episodes.
        episode_length: (num_envs,) int32 length of the running episodes.
        env_steps: () int32 decisions taken so far, summed over envs.
        iteration: () int32 iterations done.
    """

    agent: PyTree
    env_state: PyTree
    obs: jax.Array
    scene: PyTree
    replay: ReplayState | None
    key: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    env_steps: jax.Array
    iteration: jax.Array


class Trainer(NamedTuple):
    """Pure functions of one seed (see `make_train`); vmap them for several seeds."""

    config: TrainConfig
    init: Callable[..., TrainState]
    iteration: Callable[[TrainState], tuple[TrainState, Metrics]]
    chunk: Callable[[TrainState], tuple[TrainState, Metrics]]
    replay: ReplayBuffer | None
    env_steps_per_chunk: int
    updates_per_chunk: int
    metric_names: tuple[str, ...]


def replay_item_spec(obs_spec: PyTree, action_size: int) -> Transition:
    """The shape structs of one SAC replay item: a whole transition (obs and next_obs both
    stored, see `asap_jax.agents.replay`).

    Args:
        obs_spec: `jax.ShapeDtypeStruct` of one observation (or of one scene, compact replay).
        action_size: action dimension.

    Returns:
        A `Transition` of shape structs, for `make_replay_buffer` and memory estimates
        (`asap_jax.agents.replay.replay_memory_bytes`).
    """
    return Transition(
        obs=obs_spec,
        action=jax.ShapeDtypeStruct((action_size,), jnp.float32),
        reward=jax.ShapeDtypeStruct((), jnp.float32),
        next_obs=obs_spec,
        terminated=jax.ShapeDtypeStruct((), jnp.float32),
    )
