"""PPO's training iteration: a rollout of T steps, GAE, then epochs of minibatch updates."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from asap_jax.acting import collect_step
from asap_jax.agents.ppo import PPO, PPOBatch, compute_gae
from asap_jax.training.state import TrainConfig, TrainState
from asap_jax.types import EnvParams, Metrics


def make_ppo_iteration(
    config: TrainConfig,
    agent: PPO,
    v_step: Callable,
    env_params: EnvParams,
    metric_names: Sequence[str],
) -> Callable[[TrainState], tuple[TrainState, Metrics]]:
    """One PPO iteration of one seed.

    ``rollout_steps`` steps from the ``num_envs`` envs, GAE(γ, λ) advantages with bootstrapping
    from V of the true last observation at time-limit ends, then one `PPO.update` (epochs ×
    minibatches) on the flattened rollout.

    Args:
        config: loop settings.
        agent: the PPO bundle.
        v_step: the env's ``step`` vmapped over (key, state, action).
        env_params: the env's parameters.
        metric_names: the env's ``info["metrics"]`` entries.

    Returns:
        ``iteration(ts) -> (ts, metrics)``: the sums of `acting.episode_stats` over the rollout,
        ``updates`` and ``loss/<name>``.
    """
    gamma = agent.config.gamma

    def env_step(ts: TrainState, _):
        key, act_key, step_key = jax.random.split(ts.key, 3)
        params = agent.policy_params(ts.agent)
        action, raw_action, log_prob, value = agent.sample(params, ts.obs, act_key)
        obs_t = ts.obs
        ts, out = collect_step(
            ts,
            action,
            step_key,
            v_step=v_step,
            env_params=env_params,
            metric_names=metric_names,
            action_size=agent.action_size,
        )
        # A time-limit end is not terminal: bootstrap from V of the true last observation.
        final_value = agent.value(params, out.info["final_observation"])
        bootstrap = (out.truncated & ~out.terminated).astype(jnp.float32)
        step = (
            obs_t,
            raw_action,
            log_prob,
            value,
            out.reward + gamma * bootstrap * final_value,
            out.terminated | out.truncated,
        )
        return ts.replace(key=key), (step, out.stats)

    def iteration(ts: TrainState) -> tuple[TrainState, Metrics]:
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
        out["updates"] = jnp.asarray(updates_per_iteration(config, agent), jnp.float32)
        out.update({f"loss/{k}": v for k, v in losses.items()})
        return ts, out

    return iteration


def updates_per_iteration(config: TrainConfig, agent: PPO) -> int:
    """Minibatch updates of one PPO iteration: epochs × rollout / minibatch size."""
    rollout = config.num_envs * config.rollout_steps
    return agent.config.num_epochs * rollout // agent.config.minibatch_size
