"""Acting in vmapped environments: one collection step for training, and the one evaluator.

The evaluator is used everywhere a policy is scored: the training loop's periodic evaluation,
the pipeline's final evaluation (`experiments.stages`), the paper comparison and the reports.
Its per-episode names are the only metric names of the project:

- ``return``: the summed reward of the episode (to its end, or to the step budget);
- ``length``: decisions taken;
- ``ended``: 1 if the episode ended (terminated or truncated) within the step budget;
- every entry of the environment's ``info["metrics"]`` (the highway's `METRIC_NAMES`:
  ``success``, ``road_completion``, ``collision``, ``passed_cars``, ``timeout``,
  ``mean_speed``), as they stand at the episode's end, or at the budget for an episode that
  has not ended.

Aggregates (`summarise_episodes`) keep these names for the mean over episodes and add
``return_std``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap_jax.types import Environment, EnvParams, Metrics, PyTree

EPISODE_NAMES = ("return", "length", "ended")


def check_action(action: jax.Array, num_envs: int, action_size: int) -> None:
    """Trace-time check of a batch of actions; raises ValueError naming both shapes."""
    if action.shape != (num_envs, action_size):
        raise ValueError(
            f"the policy produced actions of shape {action.shape}; the env expects "
            f"(num_envs, action_size) = ({num_envs}, {action_size})"
        )


def ratio(num: jax.Array, den: jax.Array) -> jax.Array:
    """num / den, NaN where den is 0 (e.g. a mean over no finished episode)."""
    return jnp.where(den > 0, num / jnp.maximum(den, 1e-12), jnp.nan)


def episode_stats(
    episode_return: jax.Array,
    episode_length: jax.Array,
    reward: jax.Array,
    done: jax.Array,
    info: dict[str, Any],
    metric_names: Sequence[str],
) -> tuple[jax.Array, jax.Array, Metrics]:
    """Updates running returns/lengths (num_envs,) and sums the statistics of ended episodes.

    Returns:
        (episode_return, episode_length) reset to 0 where ``done``, and scalar sums over the
        ended episodes: ``episodes``, ``return_sum``, ``length_sum``, ``reward_sum`` (all envs)
        and ``metric/<name>`` for every env metric.
    """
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


class StepResult(NamedTuple):
    """What one vmapped environment step gave (leading axis num_envs)."""

    reward: jax.Array  # (num_envs,) float32
    terminated: jax.Array  # (num_envs,) bool
    truncated: jax.Array  # (num_envs,) bool
    info: dict[str, Any]
    stats: Metrics  # sums over the episodes that ended at this step (see `episode_stats`)


def collect_step(
    ts: Any,
    action: jax.Array,
    key: jax.Array,
    *,
    v_step: Callable,
    env_params: EnvParams,
    metric_names: Sequence[str],
    action_size: int,
) -> tuple[Any, StepResult]:
    """Steps every environment of a training state and tracks its running episodes.

    Args:
        ts: a `asap_jax.training.TrainState` (its ``obs``, ``env_state``, ``episode_return``,
            ``episode_length`` and ``env_steps`` advance; ``key`` is left to the caller).
        action: (num_envs, action_size) actions.
        key: PRNG key of the step (split over the envs).
        v_step: the env's ``step`` vmapped over (key, state, action).
        env_params: the env's parameters.
        metric_names: the env's ``info["metrics"]`` entries.
        action_size: the env's action dimension (checked against ``action``).

    Returns:
        (the advanced state, `StepResult`).
    """
    num_envs = ts.episode_return.shape[0]
    check_action(action, num_envs, action_size)
    obs, env_state, reward, terminated, truncated, info = v_step(
        jax.random.split(key, num_envs), ts.env_state, action, env_params
    )
    reward = reward.astype(jnp.float32)
    episode_return, episode_length, stats = episode_stats(
        ts.episode_return, ts.episode_length, reward, terminated | truncated, info, metric_names
    )
    ts = ts.replace(
        obs=obs,
        env_state=env_state,
        episode_return=episode_return,
        episode_length=episode_length,
        env_steps=ts.env_steps + num_envs,
    )
    return ts, StepResult(reward, terminated, truncated, info, stats)


def evaluate(
    env: Environment,
    env_params: EnvParams,
    policy_fn: Callable[[PyTree, jax.Array], jax.Array],
    key: jax.Array,
    num_episodes: int,
    max_steps: int,
    *,
    final_states: bool = False,
) -> dict[str, Any]:
    """Runs ``num_episodes`` vmapped episodes to their first end or ``max_steps`` decisions.

    Pure and jittable (``num_episodes`` and ``max_steps`` static). Works on auto-resetting and on
    non-resetting environments alike: each env contributes only its first episode, and the loop
    stops once every episode has ended.

    Args:
        env, env_params: the environment (`asap_jax.types.Environment`); its ``step`` must return
            ``info["metrics"]`` (a dict of per-env scalars), as the highway and `SkillEnv` do.
        policy_fn: (obs (B, ...), key) → actions (B, A); deterministic policies ignore the key.
        key: PRNG key of the episodes.
        num_episodes: episodes (parallel envs).
        max_steps: decision budget per episode.
        final_states: also return ``"final_state"``, each episode's state at its first end
            (the last one reached if it did not end), with leaves of shape (num_episodes, ...),
            e.g. to see where a collision happened.

    Returns:
        Per-episode arrays of shape (num_episodes,): ``return``, ``length``, ``ended`` and
        every env metric (float32); ``"final_state"`` if asked for.
    """
    reset_key, key = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(reset_key, num_episodes), env_params
    )
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def act_and_step(obs, state, act_key, step_key):
        action = policy_fn(obs, act_key)
        check_action(action, num_episodes, int(env.action_size))
        return v_step(jax.random.split(step_key, num_episodes), state, action, env_params)

    metric_shapes = jax.eval_shape(act_and_step, obs, state, key, key)[5].get("metrics", {})
    zeros = jnp.zeros((num_episodes,), jnp.float32)
    carry = {
        "t": jnp.zeros((), jnp.int32),
        "obs": obs,
        "state": state,
        "active": jnp.ones((num_episodes,), bool),
        "return": zeros,
        "length": zeros,
        "metrics": {name: zeros for name in metric_shapes},
    }
    if final_states:
        carry["final"] = state

    def cond(c):
        return (c["t"] < max_steps) & jnp.any(c["active"])

    def body(c):
        act_key, step_key = jax.random.split(jax.random.fold_in(key, c["t"]))
        obs, state, reward, terminated, truncated, info = act_and_step(
            c["obs"], c["state"], act_key, step_key
        )
        active = c["active"]
        kept = {}
        if final_states:
            kept["final"] = jax.tree.map(
                lambda new, old: jnp.where(
                    active.reshape(active.shape + (1,) * (new.ndim - 1)), new, old
                ),
                state,
                c["final"],
            )
        return {
            **kept,
            "t": c["t"] + 1,
            "obs": obs,
            "state": state,
            "active": active & ~(terminated | truncated),
            "return": c["return"] + jnp.where(active, reward, 0.0),
            "length": c["length"] + active.astype(jnp.float32),
            "metrics": {
                n: jnp.where(active, v.astype(jnp.float32), c["metrics"][n])
                for n, v in info.get("metrics", {}).items()
            },
        }

    c = jax.lax.while_loop(cond, body, carry)
    out = {
        "return": c["return"],
        "length": c["length"],
        "ended": (~c["active"]).astype(jnp.float32),
    }
    out.update(c["metrics"])
    if final_states:
        out["final_state"] = c["final"]
    return out


def summarise_episodes(per_episode: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Mean over episodes of every per-episode value (same names), plus ``return_std``.

    Args:
        per_episode: `evaluate`'s output, arrays (..., num_episodes) (a leading seed axis is
            kept).
    """
    out = {name: jnp.mean(v, axis=-1) for name, v in per_episode.items()}
    out["return_std"] = jnp.std(per_episode["return"], axis=-1)
    return out


def make_evaluator(
    env: Environment,
    env_params: EnvParams,
    act: Callable[[PyTree, jax.Array, jax.Array], jax.Array],
    num_episodes: int,
    max_steps: int,
    *,
    compiler_options: dict[str, Any] | None = None,
    final_states: bool = False,
) -> Callable[[PyTree, jax.Array], dict[str, Any]]:
    """A compiled evaluator of one policy family, reused for every parameter set.

    Args:
        env, env_params: the environment (see `evaluate`).
        act: ``act(policy_params, obs, key) -> actions``, e.g.
            ``lambda p, o, k: sac.act(p, o, k, True)``.
        num_episodes, max_steps: see `evaluate`.
        compiler_options: XLA options of the compiled program.
        final_states: also return each episode's final state (see `evaluate`).

    Returns:
        ``evaluator(policy_params, key) -> per-episode host arrays`` (see `evaluate`); the
        parameters are traced, so every seed and checkpoint of one agent shares one program.
    """

    def run(policy_params: PyTree, key: jax.Array) -> dict[str, jax.Array]:
        return evaluate(
            env,
            env_params,
            lambda obs, k: act(policy_params, obs, k),
            key,
            num_episodes,
            max_steps,
            final_states=final_states,
        )

    compiled = jax.jit(run, compiler_options=compiler_options)

    def evaluator(policy_params: PyTree, key: jax.Array) -> dict[str, np.ndarray]:
        return jax.device_get(compiled(policy_params, key))

    return evaluator
