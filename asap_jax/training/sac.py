"""SAC's training iteration: collect into replay, then K gradient updates on replay samples."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from asap_jax.acting import collect_step
from asap_jax.agents.replay import ReplayBuffer
from asap_jax.agents.sac import SAC
from asap_jax.training.state import CompactReplay, TrainConfig, TrainState
from asap_jax.types import EnvParams, Metrics, PyTree, Transition


def make_sac_iteration(
    config: TrainConfig,
    agent: SAC,
    v_step: Callable,
    env_params: EnvParams,
    buffer: ReplayBuffer,
    metric_names: Sequence[str],
    compact: CompactReplay | None = None,
) -> Callable[[TrainState], tuple[TrainState, Metrics]]:
    """One SAC iteration of one seed.

    ``rollout_steps`` collection steps from the ``num_envs`` envs (the first ``random_steps``
    env steps act uniformly at random), every transition added to replay (oldest first), then
    ``updates_per_iteration`` updates on batches of ``batch_size`` once the replay holds
    ``min_replay_size`` transitions.

    Args:
        config: loop settings.
        agent: the SAC bundle.
        v_step: the env's ``step`` vmapped over (key, state, action).
        env_params: the env's parameters.
        buffer: the replay buffer (items as `asap_jax.training.replay_item_spec`).
        metric_names: the env's ``info["metrics"]`` entries.
        compact: scene replay hooks (scenes stored, batches re-rendered).

    Returns:
        ``iteration(ts) -> (ts, metrics)``; metrics are the sums of `acting.episode_stats`
        over the collected steps plus ``updates``, ``replay_size`` and ``loss/<name>`` (means
        over the iteration's updates, 0 when no update was made).
    """
    action_size = agent.action_size

    def env_step(ts: TrainState, _) -> tuple[TrainState, tuple[Transition, Metrics]]:
        key, act_key, random_key, step_key = jax.random.split(ts.key, 4)
        action = agent.act(agent.policy_params(ts.agent), ts.obs, act_key, False)
        if config.random_steps > 0:
            random_action = jax.random.uniform(random_key, action.shape, minval=-1, maxval=1)
            action = jnp.where(ts.env_steps < config.random_steps, random_action, action)
        obs_t, scene_t = ts.obs, ts.scene
        ts, out = collect_step(
            ts,
            action,
            step_key,
            v_step=v_step,
            env_params=env_params,
            metric_names=metric_names,
            action_size=action_size,
        )
        if compact is None:
            stored_obs, stored_next = obs_t, out.info["final_observation"]
        else:
            ts = ts.replace(scene=jax.vmap(compact.scene_fn)(ts.env_state))
            stored_obs, stored_next = scene_t, out.info["scene"]
        transition = Transition(
            obs=stored_obs,
            action=action,
            reward=out.reward,
            next_obs=stored_next,
            terminated=out.terminated.astype(jnp.float32),
        )
        return ts.replace(key=key), (transition, out.stats)

    def sgd(replay, agent_state: PyTree, key: jax.Array) -> tuple[PyTree, Metrics]:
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

    def iteration(ts: TrainState) -> tuple[TrainState, Metrics]:
        ts, (transitions, stats) = jax.lax.scan(env_step, ts, None, config.rollout_steps)
        # time-major (T, num_envs, ...) → (T·num_envs, ...), oldest first
        flat = jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), transitions)
        replay = buffer.add(ts.replay, flat)
        key, sgd_key = jax.random.split(ts.key)
        update = lambda agent_state, k: sgd(replay, agent_state, k)
        metric_shapes = jax.eval_shape(update, ts.agent, sgd_key)[1]

        def skip(agent_state, key):
            return agent_state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shapes)

        can_update = replay.size >= config.min_replay_size
        agent_state, losses = jax.lax.cond(can_update, update, skip, ts.agent, sgd_key)
        ts = ts.replace(agent=agent_state, replay=replay, key=key, iteration=ts.iteration + 1)
        out = jax.tree.map(jnp.sum, stats)
        out["updates"] = can_update.astype(jnp.float32) * config.updates_per_iteration
        out["replay_size"] = replay.size.astype(jnp.float32)
        out.update({f"loss/{k}": v for k, v in losses.items()})
        return ts, out

    return iteration
