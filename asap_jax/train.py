"""Training fully on device: collection, replay and SGD in one jitted chunk; logging at the edge.

Structure (purejaxrl / brax style):

- iteration: collect `rollout_steps` decisions from `num_envs` vmapped envs, then
  `updates_per_iteration` SAC updates on replay samples (SAC), or one PPO update (epochs ×
  minibatches) on the rollout (PPO). Both are `lax.scan`s.
- chunk: `iterations_per_chunk` iterations in one `lax.scan`, jitted once (AOT-compiled, so
  compile time is reported apart) and returning scalar metrics. Multi-seed runs `vmap` the whole
  chunk over seeds.
- `run`: the Python loop over chunks: metrics (tensorboard, JSON lines, progress bar), evaluation,
  checkpoints every N chunks and on SIGINT/SIGTERM, and exact resume.

SAC in control space and in skill space are the same code: they are different environments. The
environment contract is `asap_jax.types.Environment`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import signal
import threading
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from asap_jax import checkpoint as ckpt
from asap_jax.agents.ppo import PPO, PPOBatch, compute_gae
from asap_jax.agents.replay import ReplayBuffer, ReplayState, make_replay_buffer
from asap_jax.agents.sac import SAC
from asap_jax.metrics_log import MetricsLogger, ProgressBar
from asap_jax.types import Environment, EnvParams, Metrics, PolicyFn, PyTree, Transition
from envs import validation

Agent = SAC | PPO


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


def _env_metric_names(env: Environment, env_params: EnvParams) -> tuple[str, ...]:
    """Names in `info["metrics"]`, found by tracing one step abstractly."""

    def one_step(key):
        obs, state = env.reset(key, env_params)
        return env.step(key, state, jnp.zeros((env.action_size,), jnp.float32), env_params)

    info = jax.eval_shape(one_step, jax.random.key(0))[5]
    if "final_observation" not in info:
        raise ValueError(
            "env.step must return info['final_observation'] (the true last observation on "
            "episode ends); wrap the env in an auto-reset wrapper that provides it"
        )
    return tuple(sorted(info.get("metrics", {})))


def _validate_env(env: Environment, agent: Agent) -> None:
    for attr in ("reset", "step", "action_size", "observation_shape", "observation_dtype"):
        if not hasattr(env, attr):
            raise TypeError(
                f"env lacks `{attr}`; it must follow asap_jax.types.Environment (gymnax envs: "
                "wrap them in asap_jax.adapters.GymnaxAdapter)"
            )
    if int(env.action_size) != agent.action_size:
        raise ValueError(
            f"env.action_size={env.action_size} but the agent was built for "
            f"action_size={agent.action_size}"
        )
    if tuple(env.observation_shape) != tuple(agent.obs_shape):
        raise ValueError(
            f"env.observation_shape={tuple(env.observation_shape)} but the agent was built for "
            f"{tuple(agent.obs_shape)}"
        )
    if np.dtype(env.observation_dtype) != np.dtype(agent.obs_dtype):
        raise ValueError(
            f"env.observation_dtype={np.dtype(env.observation_dtype)} but the agent was built "
            f"for {np.dtype(agent.obs_dtype)}"
        )


def _check_action(action: jax.Array, num_envs: int, action_size: int) -> None:
    if action.shape != (num_envs, action_size):
        raise ValueError(
            f"the policy produced actions of shape {action.shape}; the env expects "
            f"(num_envs, action_size) = ({num_envs}, {action_size})"
        )


def _episode_stats(
    episode_return: jax.Array,
    episode_length: jax.Array,
    reward: jax.Array,
    done: jax.Array,
    info: dict[str, Any],
    metric_names: Sequence[str],
) -> tuple[jax.Array, jax.Array, Metrics]:
    """Updates running returns/lengths (num_envs,) and sums the statistics of ended episodes."""
    episode_return = episode_return + reward
    episode_length = episode_length + 1
    done_f = done.astype(jnp.float32)
    stats = {
        "episodes": jnp.sum(done_f),
        "return_sum": jnp.sum(done_f * episode_return),
        "length_sum": jnp.sum(done_f * episode_length),
        "reward_sum": jnp.sum(reward),
    }
    for name in metric_names:
        stats[f"metric/{name}"] = jnp.sum(done_f * info["metrics"][name].astype(jnp.float32))
    episode_return = jnp.where(done, 0.0, episode_return)
    episode_length = jnp.where(done, 0, episode_length)
    return episode_return, episode_length, stats


def _ratio(num: jax.Array, den: jax.Array) -> jax.Array:
    return jnp.where(den > 0, num / jnp.maximum(den, 1e-12), jnp.nan)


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


def make_train(
    config: TrainConfig,
    env: Environment,
    env_params: EnvParams,
    agent: Agent,
    *,
    compact: CompactReplay | None = None,
    num_seeds: int = 1,
) -> Trainer:
    """Builds the on-device training functions for one seed.

    Args:
        config: loop settings.
        env: an auto-resetting environment (`asap_jax.types.Environment`).
        env_params: its parameters (shared by all envs).
        agent: `make_sac(...)` or `make_ppo(...)` for this env's shapes.
        compact: store scenes in replay and re-render batches (SAC only).
        num_seeds: seeds that will be vmapped together (sizes the replay memory check).

    Returns:
        `Trainer` with `init(key, agent_state=None)`, `iteration(state)` and `chunk(state)`;
        chunk metrics are scalars named `train/...` plus `env_steps`.
    """
    if not isinstance(agent, SAC | PPO):
        raise TypeError(f"agent must be a SAC or PPO bundle (make_sac/make_ppo), got {type(agent)}")
    _validate_env(env, agent)
    is_sac = isinstance(agent, SAC)
    if compact is not None and not is_sac:
        raise ValueError("CompactReplay is for SAC's replay; PPO keeps no replay")
    metric_names = _env_metric_names(env, env_params)
    num_envs, action_size = config.num_envs, agent.action_size
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    buffer = None
    if is_sac:
        obs_spec = jax.ShapeDtypeStruct(tuple(agent.obs_shape), np.dtype(agent.obs_dtype))
        item_obs = obs_spec
        if compact is not None:
            item_obs = _check_compact(compact, env, env_params, obs_spec)
        example = replay_item_spec(item_obs, action_size)
        buffer = make_replay_buffer(config.replay_capacity, example, num_buffers=num_seeds)
    else:
        rollout = num_envs * config.rollout_steps
        if rollout % agent.config.minibatch_size:
            raise ValueError(
                f"PPO rollout num_envs × rollout_steps = {rollout} is not divisible by "
                f"PPOConfig.minibatch_size={agent.config.minibatch_size}"
            )

    def init(key: jax.Array, agent_state: PyTree | None = None) -> TrainState:
        """Initial state; `agent_state` (e.g. `sac.init_from(...)`) replaces a fresh agent."""
        agent_key, env_key, key = jax.random.split(key, 3)
        if agent_state is None:
            agent_state = agent.init(agent_key)
        obs, env_state = v_reset(jax.random.split(env_key, num_envs), env_params)
        return TrainState(
            agent=agent_state,
            env_state=env_state,
            obs=obs,
            scene=None if compact is None else jax.vmap(compact.scene_fn)(env_state),
            replay=buffer.init() if is_sac else None,
            key=key,
            episode_return=jnp.zeros((num_envs,), jnp.float32),
            episode_length=jnp.zeros((num_envs,), jnp.int32),
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
        )

    def sac_iteration(ts: TrainState) -> tuple[TrainState, Metrics]:
        def env_step(ts: TrainState, _) -> tuple[TrainState, tuple[Transition, Metrics]]:
            key, act_key, random_key, step_key = jax.random.split(ts.key, 4)
            action = agent.act(agent.policy_params(ts.agent), ts.obs, act_key, False)
            _check_action(action, num_envs, action_size)
            if config.random_steps > 0:
                random_action = jax.random.uniform(random_key, action.shape, minval=-1, maxval=1)
                action = jnp.where(ts.env_steps < config.random_steps, random_action, action)
            obs, env_state, reward, terminated, truncated, info = v_step(
                jax.random.split(step_key, num_envs), ts.env_state, action, env_params
            )
            reward = reward.astype(jnp.float32)
            if compact is None:
                scene = None
                stored_obs, stored_next = ts.obs, info["final_observation"]
            else:
                scene = jax.vmap(compact.scene_fn)(env_state)
                stored_obs, stored_next = ts.scene, info["scene"]
            transition = Transition(
                obs=stored_obs,
                action=action,
                reward=reward,
                next_obs=stored_next,
                terminated=terminated.astype(jnp.float32),
            )
            ep_return, ep_length, stats = _episode_stats(
                ts.episode_return,
                ts.episode_length,
                reward,
                terminated | truncated,
                info,
                metric_names,
            )
            ts = ts.replace(
                key=key,
                obs=obs,
                env_state=env_state,
                scene=scene,
                episode_return=ep_return,
                episode_length=ep_length,
                env_steps=ts.env_steps + num_envs,
            )
            return ts, (transition, stats)

        ts, (transitions, stats) = jax.lax.scan(env_step, ts, None, config.rollout_steps)
        # time-major (T, num_envs, ...) → (T·num_envs, ...), oldest first
        flat = jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), transitions)
        replay = buffer.add(ts.replay, flat)

        def sgd(agent_state: PyTree, key: jax.Array) -> tuple[PyTree, Metrics]:
            def one_update(agent_state, key):
                sample_key, update_key = jax.random.split(key)
                batch = buffer.sample(replay, sample_key, config.batch_size)
                if compact is not None:
                    render = jax.vmap(compact.render_fn)
                    batch = batch._replace(obs=render(batch.obs), next_obs=render(batch.next_obs))
                return agent.update(agent_state, batch, update_key)

            keys = jax.random.split(key, config.updates_per_iteration)
            agent_state, metrics = jax.lax.scan(one_update, agent_state, keys)
            return agent_state, jax.tree.map(jnp.mean, metrics)

        key, sgd_key = jax.random.split(ts.key)
        metric_shapes = jax.eval_shape(sgd, ts.agent, sgd_key)[1]

        def skip(agent_state, key):
            return agent_state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shapes)

        can_update = replay.size >= config.min_replay_size
        agent_state, losses = jax.lax.cond(can_update, sgd, skip, ts.agent, sgd_key)
        ts = ts.replace(agent=agent_state, replay=replay, key=key, iteration=ts.iteration + 1)
        out = jax.tree.map(jnp.sum, stats)
        out["updates"] = can_update.astype(jnp.float32) * config.updates_per_iteration
        out["replay_size"] = replay.size.astype(jnp.float32)
        out.update({f"loss/{k}": v for k, v in losses.items()})
        return ts, out

    def ppo_iteration(ts: TrainState) -> tuple[TrainState, Metrics]:
        gamma = agent.config.gamma

        def env_step(ts: TrainState, _):
            key, act_key, step_key = jax.random.split(ts.key, 3)
            params = agent.policy_params(ts.agent)
            action, raw_action, log_prob, value = agent.sample(params, ts.obs, act_key)
            _check_action(action, num_envs, action_size)
            obs, env_state, reward, terminated, truncated, info = v_step(
                jax.random.split(step_key, num_envs), ts.env_state, action, env_params
            )
            reward = reward.astype(jnp.float32)
            # A time-limit end is not terminal: bootstrap from V of the true last observation.
            final_value = agent.value(params, info["final_observation"])
            bootstrap = (truncated & ~terminated).astype(jnp.float32)
            done = terminated | truncated
            ep_return, ep_length, stats = _episode_stats(
                ts.episode_return, ts.episode_length, reward, done, info, metric_names
            )
            step = (
                ts.obs,
                raw_action,
                log_prob,
                value,
                reward + gamma * bootstrap * final_value,
                done,
            )
            ts = ts.replace(
                key=key,
                obs=obs,
                env_state=env_state,
                episode_return=ep_return,
                episode_length=ep_length,
                env_steps=ts.env_steps + num_envs,
            )
            return ts, (step, stats)

        ts, ((obs, raw_action, log_prob, value, reward, done), stats) = jax.lax.scan(
            env_step, ts, None, config.rollout_steps
        )
        last_value = agent.value(agent.policy_params(ts.agent), ts.obs)
        advantage, target = compute_gae(
            reward, value, done, last_value, gamma, agent.config.gae_lambda
        )
        batch = jax.tree.map(
            lambda x: x.reshape((-1, *x.shape[2:])),
            PPOBatch(obs, raw_action, log_prob, value, advantage, target),
        )
        key, update_key = jax.random.split(ts.key)
        agent_state, losses = agent.update(ts.agent, batch, update_key)
        ts = ts.replace(agent=agent_state, key=key, iteration=ts.iteration + 1)
        out = jax.tree.map(jnp.sum, stats)
        out["updates"] = jnp.asarray(
            agent.config.num_epochs * batch.obs.shape[0] // agent.config.minibatch_size,
            jnp.float32,
        )
        out.update({f"loss/{k}": v for k, v in losses.items()})
        return ts, out

    iteration = sac_iteration if is_sac else ppo_iteration

    def chunk(ts: TrainState) -> tuple[TrainState, Metrics]:
        """`iterations_per_chunk` iterations; returns summary scalars of the chunk."""
        ts, per_iter = jax.lax.scan(
            lambda s, _: iteration(s), ts, None, config.iterations_per_chunk
        )
        episodes = jnp.sum(per_iter["episodes"])
        updated = (per_iter["updates"] > 0).astype(jnp.float32)
        out = {
            "env_steps": ts.env_steps,
            "train/episodes": episodes,
            "train/episode_return": _ratio(jnp.sum(per_iter["return_sum"]), episodes),
            "train/episode_length": _ratio(jnp.sum(per_iter["length_sum"]), episodes),
            "train/reward_per_step": jnp.sum(per_iter["reward_sum"])
            / (config.iterations_per_chunk * config.rollout_steps * num_envs),
            "train/updates": jnp.sum(per_iter["updates"]),
        }
        if "replay_size" in per_iter:
            out["train/replay_size"] = per_iter["replay_size"][-1]
        for name in metric_names:
            out[f"train/{name}"] = _ratio(jnp.sum(per_iter[f"metric/{name}"]), episodes)
        for name, values in per_iter.items():
            if name.startswith("loss/"):
                out["train/" + name[5:]] = _ratio(jnp.sum(values * updated), jnp.sum(updated))
        return ts, out

    updates_per_iter = (
        config.updates_per_iteration
        if is_sac
        else agent.config.num_epochs
        * num_envs
        * config.rollout_steps
        // agent.config.minibatch_size
    )
    return Trainer(
        config=config,
        init=init,
        iteration=iteration,
        chunk=chunk,
        replay=buffer,
        env_steps_per_chunk=config.iterations_per_chunk * config.rollout_steps * num_envs,
        updates_per_chunk=config.iterations_per_chunk * updates_per_iter,
        metric_names=metric_names,
    )


def _check_compact(
    compact: CompactReplay, env: Environment, env_params: EnvParams, obs_spec: jax.ShapeDtypeStruct
) -> PyTree:
    """Validates the CompactReplay hooks abstractly; returns the scene's shape structs."""

    def probe(key):
        obs, state = env.reset(key, env_params)
        scene = compact.scene_fn(state)
        _, _, _, _, _, info = env.step(
            key, state, jnp.zeros((env.action_size,), jnp.float32), env_params
        )
        if "scene" not in info:
            raise ValueError(
                "CompactReplay needs the env to return info['scene'] (the scene of "
                "info['final_observation'])"
            )
        return scene, compact.render_fn(scene), info["scene"]

    scene, rendered, info_scene = jax.eval_shape(probe, jax.random.key(0))
    if (rendered.shape, rendered.dtype) != (obs_spec.shape, obs_spec.dtype):
        raise ValueError(
            f"CompactReplay.render_fn gives {rendered.dtype}{rendered.shape}, but the env's "
            f"observations are {obs_spec.dtype}{obs_spec.shape}"
        )
    if jax.tree.structure(scene) != jax.tree.structure(info_scene) or any(
        a.shape != b.shape
        for a, b in zip(jax.tree.leaves(scene), jax.tree.leaves(info_scene), strict=True)
    ):
        raise ValueError("CompactReplay.scene_fn(state) and info['scene'] differ in structure")
    return scene


def evaluate(
    env: Environment,
    env_params: EnvParams,
    policy_fn: PolicyFn,
    key: jax.Array,
    num_episodes: int,
    max_steps: int,
) -> dict[str, jax.Array]:
    """Runs `num_episodes` vmapped episodes to their first end or `max_steps` steps.

    Pure and jittable (`num_episodes`, `max_steps` static). Each env contributes only its first
    episode; the loop stops early once every episode has ended.

    Args:
        env, env_params: the (auto-resetting) environment.
        policy_fn: (obs (B, ...), key) → actions (B, A); deterministic policies ignore the key.
        key: PRNG key.
        num_episodes: episodes (parallel envs).
        max_steps: decision-step budget per episode.

    Returns:
        return_mean, return_std, length_mean, completed (fraction of episodes that ended within
        the budget; unfinished ones count with their partial return), and the mean of every
        `info["metrics"]` entry over the episodes that ended (NaN if none did).
    """
    metric_names = _env_metric_names(env, env_params)
    reset_key, key = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(reset_key, num_episodes), env_params
    )
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    zeros = jnp.zeros((num_episodes,), jnp.float32)
    carry = {
        "t": jnp.zeros((), jnp.int32),
        "obs": obs,
        "state": state,
        "active": jnp.ones((num_episodes,), bool),
        "return": zeros,
        "length": zeros,
        "metrics": {name: zeros for name in metric_names},
    }

    def cond(c):
        return (c["t"] < max_steps) & jnp.any(c["active"])

    def body(c):
        act_key, step_key = jax.random.split(jax.random.fold_in(key, c["t"]))
        action = policy_fn(c["obs"], act_key)
        _check_action(action, num_episodes, int(env.action_size))
        obs, state, reward, terminated, truncated, info = v_step(
            jax.random.split(step_key, num_episodes), c["state"], action, env_params
        )
        active = c["active"]
        ended = (terminated | truncated) & active
        return {
            "t": c["t"] + 1,
            "obs": obs,
            "state": state,
            "active": active & ~ended,
            "return": c["return"] + jnp.where(active, reward, 0.0),
            "length": c["length"] + active.astype(jnp.float32),
            "metrics": {
                n: jnp.where(ended, info["metrics"][n].astype(jnp.float32), c["metrics"][n])
                for n in metric_names
            },
        }

    c = jax.lax.while_loop(cond, body, carry)
    finished = ~c["active"]
    num_finished = jnp.sum(finished.astype(jnp.float32))
    out = {
        "return_mean": jnp.mean(c["return"]),
        "return_std": jnp.std(c["return"]),
        "length_mean": jnp.mean(c["length"]),
        "completed": num_finished / num_episodes,
    }
    for n in metric_names:
        out[n] = _ratio(jnp.sum(jnp.where(finished, c["metrics"][n], 0.0)), num_finished)
    return out


@dataclasses.dataclass
class History:
    """Per-chunk records of a run, against environment steps (for learning curves).

    Attributes:
        records: one dict per completed chunk: `chunk`, `env_steps`, `train/...`, `eval/...`
            (when evaluated) and `time/...` (wall clock; not reproducible). Values are floats or
            None, or per-seed lists for multi-seed runs.
        compile_time_s: seconds spent compiling the chunk function in this call (0 when an
            earlier `run` with the same objects had compiled it).
        interrupted: the run stopped early on SIGINT/SIGTERM (after saving a checkpoint).
    """

    records: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    compile_time_s: float = 0.0
    interrupted: bool = False

    @property
    def train(self) -> list[dict[str, Any]]:
        return [{k: v for k, v in r.items() if not k.startswith("eval/")} for r in self.records]

    @property
    def eval(self) -> list[dict[str, Any]]:
        return [
            {k: v for k, v in r.items() if not k.startswith(("train/", "time/"))}
            for r in self.records
            if any(k.startswith("eval/") for k in r)
        ]

    def curve(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(env_steps, values) of metric `name` over the chunks that recorded it."""
        pts = [(r["env_steps"], r[name]) for r in self.records if r.get(name) is not None]
        if not pts:
            return np.zeros(0), np.zeros(0)
        steps, values = zip(*pts, strict=True)
        return np.asarray(steps), np.asarray(values, dtype=float)


# Chunk metrics that are counts (always finite) and ratios over finished episodes (NaN when no
# episode finished in the chunk, which is fine). Every other `train/` metric is an agent loss or
# statistic, averaged over the chunk's updates: it must be finite whenever updates were made.
_COUNT_METRICS = ("train/episodes", "train/updates", "train/replay_size", "train/reward_per_step")
_EPISODE_METRICS = ("train/episode_return", "train/episode_length")
NON_FINITE_HINT = (
    "Likely causes: a learning rate or reward scale too large for float32, NaN or infinite "
    "observations or rewards from the environment, or NaN initial parameters. The run stopped "
    "without saving this chunk; the newest checkpoint (if any) is the last good state."
)


def check_chunk_metrics(
    metrics: dict[str, Any], env_metric_names: Sequence[str], chunk: int, env_steps: int
) -> None:
    """Stop the run when a chunk's losses or counters are NaN or infinite.

    Args:
        metrics: the chunk's `train/...` metrics (scalars, or per-seed vectors).
        env_metric_names: the environment's episode metrics (ratios over finished episodes,
            allowed to be NaN).
        chunk: 1-based chunk index, for the message.
        env_steps: environment steps after the chunk, for the message.

    Raises:
        NonFiniteLossError: names every non-finite metric, the chunk and the likely causes.
    """
    episodic = {*_EPISODE_METRICS, *(f"train/{n}" for n in env_metric_names)}
    counts = {k: v for k, v in metrics.items() if k in _COUNT_METRICS}
    losses = {
        k: v
        for k, v in metrics.items()
        if k.startswith("train/") and k not in episodic and k not in _COUNT_METRICS
    }
    where = f"chunk {chunk} (env step {env_steps:,})"
    validation.check_finite_metrics(counts, where=where, hint=NON_FINITE_HINT)
    updated = np.asarray(metrics.get("train/updates", 1.0)) > 0
    validation.check_finite_metrics(losses, where=where, hint=NON_FINITE_HINT, mask=updated)


def _to_host(x: Any) -> Any:
    """Scalar (or per-seed vector) jax value → float / None / list for JSON."""
    a = np.asarray(jax.device_get(x), dtype=np.float64)
    if a.ndim == 0:
        return None if math.isnan(a) else float(a)
    return [None if math.isnan(v) else float(v) for v in a]


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    if isinstance(value, np.integer | np.floating):
        return value.item()
    if isinstance(value, np.dtype | type):
        return str(np.dtype(value)) if isinstance(value, np.dtype) else value.__name__
    return repr(value)


def run_config_dict(
    train_config: TrainConfig, env: Environment, agent: Agent, seeds: Sequence[int] | None
) -> dict[str, Any]:
    """The configuration stored with (and compared against) checkpoints.

    `num_chunks` is left out so that a finished run can be extended by resuming with more.
    """
    cfg = _jsonable(train_config)
    cfg.pop("num_chunks")
    return {
        "train": cfg,
        "agent": {"type": type(agent).__name__, **_jsonable(agent.config)},
        "env": {
            "type": type(env).__name__,
            "observation_shape": list(env.observation_shape),
            "observation_dtype": str(np.dtype(env.observation_dtype)),
            "action_size": int(env.action_size),
        },
        "seeds": None if seeds is None else [int(s) for s in seeds],
    }


class _StopRequest:
    """SIGINT/SIGTERM → finish the current chunk, save, stop (main thread only)."""

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signum is not None:  # second signal: the user insists
            raise KeyboardInterrupt
        self.signum = signum

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class _Programs(NamedTuple):
    """The jitted functions of one (config, env, agent) combination, reused across runs."""

    trainer: Trainer
    init_fn: Callable
    chunk_fn: Callable
    eval_fn: Callable
    fold: Callable
    refs: tuple  # keeps the keyed objects alive, so their ids stay unique while cached
    compiled: dict


# Repeated `run` calls with the same objects (a resumed run, several stages of one experiment
# script, tests) reuse compiled programs instead of paying XLA compile time again.
_PROGRAMS: OrderedDict[tuple, _Programs] = OrderedDict()
_MAX_CACHED_PROGRAMS = 4


def _programs(
    train_config,
    env,
    env_params,
    agent,
    compact,
    eval_env,
    eval_env_params,
    multi,
    num_seeds,
    compiler_options,
) -> _Programs:
    refs = (env, env_params, agent, compact, eval_env, eval_env_params)
    cache_key = (
        dataclasses.replace(train_config, num_chunks=1),
        multi,
        num_seeds,
        tuple(sorted((compiler_options or {}).items())),
        *(id(r) for r in refs),
    )
    if cache_key in _PROGRAMS:
        _PROGRAMS.move_to_end(cache_key)
        return _PROGRAMS[cache_key]
    trainer = make_train(train_config, env, env_params, agent, compact=compact, num_seeds=num_seeds)

    def eval_one(agent_state, eval_key):
        params = agent.policy_params(agent_state)
        return evaluate(
            eval_env,
            eval_env_params,
            lambda obs, k: agent.act(params, obs, k, True),
            eval_key,
            train_config.eval_episodes,
            train_config.eval_max_steps,
        )

    jit = functools.partial(jax.jit, compiler_options=compiler_options)
    if multi:
        init_fn = jit(jax.vmap(trainer.init, in_axes=(0, None)))
        chunk_fn = jit(jax.vmap(trainer.chunk), donate_argnums=0)
        eval_fn = jit(jax.vmap(eval_one))
        fold = jit(jax.vmap(jax.random.fold_in, in_axes=(0, None)))
    else:
        init_fn = jit(trainer.init)
        chunk_fn = jit(trainer.chunk, donate_argnums=0)
        eval_fn = jit(eval_one)
        fold = jit(jax.random.fold_in)
    programs = _Programs(trainer, init_fn, chunk_fn, eval_fn, fold, refs, {})
    _PROGRAMS[cache_key] = programs
    while len(_PROGRAMS) > _MAX_CACHED_PROGRAMS:
        _PROGRAMS.popitem(last=False)
    return programs


def run(
    train_config: TrainConfig,
    env: Environment,
    env_params: EnvParams,
    agent: Agent,
    *,
    key: jax.Array | None = None,
    seeds: Sequence[int] | None = None,
    run_dir: str | Path | None = None,
    resume: bool = False,
    init_state: PyTree | None = None,
    eval_env: Environment | None = None,
    eval_env_params: EnvParams | None = None,
    compact: CompactReplay | None = None,
    progress: bool = True,
    tensorboard: bool = True,
    callback: Callable[[dict[str, Any]], None] | None = None,
    compiler_options: dict[str, Any] | None = None,
) -> tuple[TrainState, History]:
    """Trains for `train_config.num_chunks` chunks with logging, evaluation and checkpoints.

    Args:
        train_config: loop settings.
        env, env_params: training environment.
        agent: `make_sac(...)` or `make_ppo(...)`.
        key: PRNG key of a single-seed run (state without a seed axis). Give `key` or `seeds`.
        seeds: integer seeds of a multi-seed run: one `vmap` over seeds; every state leaf and
            metric then has a leading seed axis.
        run_dir: where metrics.jsonl, tb/ and checkpoints/ go (None: nothing is written).
        resume: continue from the newest checkpoint in run_dir; the continued run reproduces an
            uninterrupted one exactly. Without it, a run_dir that has checkpoints is an error.
        init_state: agent state to start from (e.g. `sac.init_from(...)` for double
            initialisation); shared by all seeds.
        eval_env, eval_env_params: evaluation env (default: the training env).
        compact: scene replay hooks (see `CompactReplay`).
        progress: show a rich progress bar.
        tensorboard: write tensorboard event files (when run_dir is set).
        callback: called with each chunk's record after logging (e.g. for live plots).
        compiler_options: XLA options for every jitted function, e.g.
            `{"xla_backend_optimization_level": 0}` trades run speed for a ~2× faster CPU
            compile (smoke runs, tests).

    Returns:
        (final TrainState, History).
    """
    if (key is None) == (seeds is None):
        raise ValueError("run needs exactly one of key= (single seed) or seeds= (multi-seed)")
    multi = seeds is not None
    num_seeds = len(seeds) if multi else 1
    eval_env = env if eval_env is None else eval_env
    eval_env_params = env_params if eval_env_params is None else eval_env_params
    config_dict = run_config_dict(train_config, env, agent, seeds)
    ckpt_dir = None if run_dir is None else Path(run_dir) / "checkpoints"
    latest = None if ckpt_dir is None else ckpt.latest_checkpoint(ckpt_dir)
    if latest is not None:
        # Checked before anything is built or compiled, and nothing is written on failure.
        if not resume:
            raise FileExistsError(
                f"{run_dir} already holds checkpoints ({latest.name}); pass resume=True to "
                "continue that run or choose a new run_dir"
            )
        # The newest checkpoint whose metadata reads decides; unreadable ones are reported
        # (and skipped) when the state is restored below.
        for path in reversed(ckpt.list_checkpoints(ckpt_dir)):
            try:
                ckpt.check_config(path, config_dict)
            except ckpt.CheckpointConfigError:
                raise
            except ckpt.CheckpointError:
                continue
            break
    programs = _programs(
        train_config,
        env,
        env_params,
        agent,
        compact,
        eval_env,
        eval_env_params,
        multi,
        num_seeds,
        compiler_options,
    )
    trainer = programs.trainer
    keys = jnp.stack([jax.random.key(int(s)) for s in seeds]) if multi else key
    # Evaluation keys are derived from the run's key and the chunk index, apart from the
    # training stream, so evaluating never changes training and resumes reproduce it.
    eval_base = programs.fold(keys, 0x5EED)

    state = programs.init_fn(keys, init_state)
    history = History()
    start_chunk = 0
    if latest is not None:
        skipped: list[str] = []
        restored, meta, _, unreadable = ckpt.restore_latest(
            ckpt_dir, state, config_dict, warn=skipped.append
        )
        for bad, why in zip(unreadable, skipped, strict=True):
            # Out of the way of pruning and of a new save of the same step, never deleted.
            kept = ckpt.set_aside(bad)
            warnings.warn(f"{why}; moved it to {kept}", RuntimeWarning, stacklevel=2)
        state = jax.tree.map(jnp.asarray, restored)
        start_chunk = int(meta["step"])
        history.records = meta["extras"].get("history", [])

    signature = (
        str(jax.tree.structure(state)),
        tuple((x.shape, str(x.dtype)) for x in jax.tree.leaves(state)),
    )
    compiled_chunk = programs.compiled.get(signature)
    if compiled_chunk is None:
        t0 = time.perf_counter()
        compiled_chunk = programs.chunk_fn.lower(state).compile()
        history.compile_time_s = time.perf_counter() - t0
        programs.compiled[signature] = compiled_chunk

    logger = None
    if run_dir is not None:
        logger = MetricsLogger(run_dir, tensorboard=tensorboard, history=history.records)
    bar = ProgressBar(train_config.num_chunks, start_chunk, enabled=progress)
    compiled_msg = (
        f"chunk compiled in {history.compile_time_s:.1f} s"
        if history.compile_time_s
        else "compiled chunk reused"
    )
    bar.print(
        f"{compiled_msg}; {trainer.env_steps_per_chunk:,} "
        f"env steps and {trainer.updates_per_chunk:,} updates per chunk"
        + (f"; resuming after chunk {start_chunk}" if start_chunk else "")
    )

    def save(step: int) -> None:
        if ckpt_dir is not None:
            ckpt.save_checkpoint(
                ckpt_dir,
                step,
                state,
                config_dict,
                extras={"history": history.records},
                keep=train_config.keep_checkpoints,
            )

    try:
        with _StopRequest() as stop:
            for c in range(start_chunk, train_config.num_chunks):
                t0 = time.perf_counter()
                state, metrics = compiled_chunk(state)
                metrics = jax.device_get(metrics)  # one transfer for the check and the log
                wall = time.perf_counter() - t0
                record: dict[str, Any] = {"chunk": c + 1}
                env_steps = np.asarray(metrics.pop("env_steps"))
                record["env_steps"] = int(env_steps.reshape(-1)[0])
                # Before anything is logged or saved: a broken state never becomes a checkpoint.
                check_chunk_metrics(metrics, trainer.metric_names, c + 1, record["env_steps"])
                record.update({k: _to_host(v) for k, v in metrics.items()})
                record["time/chunk_s"] = wall
                record["time/env_steps_per_s"] = trainer.env_steps_per_chunk * num_seeds / wall
                record["time/updates_per_s"] = trainer.updates_per_chunk * num_seeds / wall
                every = train_config.eval_every_chunks
                if every and ((c + 1) % every == 0 or c + 1 == train_config.num_chunks):
                    t0 = time.perf_counter()
                    results = programs.eval_fn(state.agent, programs.fold(eval_base, c + 1))
                    record.update({f"eval/{k}": _to_host(v) for k, v in results.items()})
                    record["time/eval_s"] = time.perf_counter() - t0
                history.records.append(record)
                if logger is not None:
                    logger.log(record)
                bar.update(record)
                if callback is not None:
                    callback(record)
                last = c + 1 == train_config.num_chunks
                periodic = train_config.checkpoint_every_chunks and (
                    (c + 1) % train_config.checkpoint_every_chunks == 0
                )
                if last or periodic or stop.signum is not None:
                    save(c + 1)
                if stop.signum is not None and not last:
                    history.interrupted = True
                    where = f"; checkpoint in {ckpt_dir}" if ckpt_dir is not None else ""
                    bar.print(
                        f"stopped by {signal.Signals(stop.signum).name} after chunk {c + 1}"
                        f"{where}; rerun with resume=True to continue"
                    )
                    break
    finally:
        bar.close()
        if logger is not None:
            logger.close()
    return state, history
