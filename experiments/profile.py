"""Where along the route an agent is slow: its speed profile against the expert's.

An agent that times out drives too slowly somewhere. ``speed_profile`` bins skill decisions by
the road completion at which they start (the fraction of the route behind the ego, as in the
episode metrics) and reports, per bin, how many decisions an episode spends there, the mean ego
speed and the fraction of decisions started below ``slow_mps`` (waiting or crawling).
``agent_decisions`` rolls a policy out through the skill environment; ``demo_decisions`` reads
the same quantities from a run's demonstrations (their scenes are stored at every skill
boundary), so the two profiles compare decision for decision. ``python -m experiments.evaluate
--profile PATH`` writes both.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from asap_jax.demos import Demonstrations

SLOW_MPS = 1.0  # a decision started below this ego speed counts as waiting, m/s


def agent_decisions(
    skill_env: Any,
    env_params: Any,
    act: Callable[[jax.Array, jax.Array], jax.Array],
    key: jax.Array,
    episodes: int,
    max_decisions: int,
) -> dict[str, np.ndarray]:
    """Roll ``act`` out for ``episodes`` episodes and record every decision's start.

    Args:
        skill_env: the skill-space environment (``asap_jax.skill_env.SkillEnv``).
        env_params: its parameters.
        act: ``(obs (E, ...), key) -> (E, action_size)`` actions.
        key: PRNG key of the episodes.
        episodes: E, parallel episodes.
        max_decisions: D, decisions per episode at most.

    Returns:
        ``speed`` (D, E) ego speed at the decision's start (m/s), ``completion`` (D, E) road
        completion there, ``alive`` (D, E) bool, the episode had not ended before it.
    """
    env = skill_env.env
    reset_key, run_key = jax.random.split(key)
    obs, state = jax.vmap(skill_env.reset, (0, None))(
        jax.random.split(reset_key, episodes), env_params
    )
    step = jax.vmap(skill_env.step, (0, 0, 0, None))

    def body(carry, k):
        obs, state, done = carry
        k_act, k_step = jax.random.split(k)
        record = (state.ego.speed, jax.vmap(env.metrics)(state)["road_completion"], ~done)
        action = act(obs, k_act)
        obs, state, _, terminated, truncated, _ = step(
            jax.random.split(k_step, episodes), state, action, env_params
        )
        return (obs, state, done | terminated | truncated), record

    init = (obs, state, jnp.zeros(episodes, bool))
    rollout = jax.jit(lambda init, keys: jax.lax.scan(body, init, keys)[1])
    speed, completion, alive = jax.device_get(
        rollout(init, jax.random.split(run_key, max_decisions))
    )
    return {"speed": speed, "completion": completion, "alive": alive}


def demo_decisions(env: Any, demos: Demonstrations) -> dict[str, np.ndarray]:
    """The expert's decisions from its demonstrations, in ``agent_decisions``' layout.

    The scene at every skill boundary is stored; the k-th scene of an episode starts a
    decision when it lies before the episode's last state (``k h < length - 1``).
    """
    scenes = jax.tree_util.tree_map(jnp.asarray, demos.scenes)
    completion = jax.vmap(jax.vmap(env.metrics))(scenes)["road_completion"]
    num = scenes.ego.speed.shape[1]
    alive = np.arange(num)[None, :] * demos.horizon < (demos.lengths[:, None] - 1)
    return {
        "speed": np.asarray(scenes.ego.speed).T,
        "completion": np.asarray(completion).T,
        "alive": alive.T,
    }


def speed_profile(
    decisions: dict[str, np.ndarray], bins: int = 10, slow_mps: float = SLOW_MPS
) -> list[dict[str, float]]:
    """Decisions binned by the road completion at their start.

    Args:
        decisions: ``agent_decisions`` or ``demo_decisions`` output.
        bins: equal bins of road completion in [0, 1] (completion 1 falls in the last).
        slow_mps: speed below which a decision counts as waiting, m/s.

    Returns:
        One row per bin: ``completion_lo``, ``completion_hi``, ``decisions_per_episode`` (mean
        over all episodes, so the rows add up to the mean episode length in decisions),
        ``mean_speed`` (m/s, None for an empty bin) and ``slow_fraction`` (None when empty).
        A decision whose speed or completion is not finite (a diverged scene) is in no bin:
        the rows then add up to less than the episode length, and no row holds a NaN.
    """
    raw_speed = np.asarray(decisions["speed"], np.float64)
    raw_completion = np.asarray(decisions["completion"], np.float64)
    alive = np.asarray(decisions["alive"], bool)
    kept = alive & np.isfinite(raw_speed) & np.isfinite(raw_completion)
    speed, completion = raw_speed[kept], raw_completion[kept]
    episodes = alive.shape[1]
    index = np.clip((completion * bins).astype(int), 0, bins - 1)
    rows = []
    for b in range(bins):
        here = speed[index == b]
        rows.append(
            {
                "completion_lo": b / bins,
                "completion_hi": (b + 1) / bins,
                "decisions_per_episode": here.size / episodes,
                "mean_speed": float(here.mean()) if here.size else None,
                "slow_fraction": float((here < slow_mps).mean()) if here.size else None,
            }
        )
    return rows


def format_profiles(agent: list[dict], expert: list[dict] | None) -> str:
    """The two profiles side by side as a text table."""

    def cell(row):
        if row["mean_speed"] is None:
            return f"{0.0:9.1f} {'-':>6} {'-':>6}"
        return (
            f"{row['decisions_per_episode']:9.1f} {row['mean_speed']:6.2f} "
            f"{row['slow_fraction']:6.2f}"
        )

    head = "completion | agent: decisions/ep  m/s  slow"
    head += " | expert: decisions/ep  m/s  slow" if expert is not None else ""
    lines = [head]
    for i, row in enumerate(agent):
        line = f"{row['completion_lo']:4.1f}-{row['completion_hi']:3.1f}  | {cell(row)}"
        if expert is not None:
            line += f" | {cell(expert[i])}"
        lines.append(line)
    return "\n".join(lines)
