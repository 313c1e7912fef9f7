"""The on-device training loop: one seed's init, iteration and chunk as pure functions.

- iteration: collect ``rollout_steps`` decisions from ``num_envs`` vmapped envs, then
  ``updates_per_iteration`` SAC updates on replay samples (`asap_jax.training.sac`), or one PPO
  update (epochs × minibatches) on the rollout (`asap_jax.training.ppo`). Both are ``lax.scan``s.
- chunk: ``iterations_per_chunk`` iterations in one ``lax.scan``, returning scalar metrics; the
  runner (`asap_jax.training.runner`) compiles it once and vmaps it over seeds.

SAC in control space and in skill space are the same code: they are different environments. The
environment contract is `asap_jax.types.Environment`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from asap_jax.acting import ratio
from asap_jax.agents.ppo import PPO
from asap_jax.agents.replay import make_replay_buffer
from asap_jax.agents.sac import SAC
from asap_jax.training.ppo import make_ppo_iteration
from asap_jax.training.ppo import updates_per_iteration as ppo_updates_per_iteration
from asap_jax.training.sac import make_sac_iteration
from asap_jax.training.state import (
    CompactReplay,
    TrainConfig,
    Trainer,
    TrainState,
    replay_item_spec,
)
from asap_jax.types import Environment, EnvParams, Metrics, PyTree

Agent = SAC | PPO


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

    if is_sac:
        iteration = make_sac_iteration(
            config, agent, v_step, env_params, buffer, metric_names, compact
        )
    else:
        iteration = make_ppo_iteration(config, agent, v_step, env_params, metric_names)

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
            "train/episode_return": ratio(jnp.sum(per_iter["return_sum"]), episodes),
            "train/episode_length": ratio(jnp.sum(per_iter["length_sum"]), episodes),
            "train/reward_per_step": jnp.sum(per_iter["reward_sum"])
            / (config.iterations_per_chunk * config.rollout_steps * num_envs),
            "train/updates": jnp.sum(per_iter["updates"]),
        }
        if "replay_size" in per_iter:
            out["train/replay_size"] = per_iter["replay_size"][-1]
        for name in metric_names:
            out[f"train/{name}"] = ratio(jnp.sum(per_iter[f"metric/{name}"]), episodes)
        for name, values in per_iter.items():
            if name.startswith("loss/"):
                out["train/" + name[5:]] = ratio(jnp.sum(values * updated), jnp.sum(updated))
        return ts, out

    updates_per_iter = (
        config.updates_per_iteration if is_sac else ppo_updates_per_iteration(config, agent)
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
