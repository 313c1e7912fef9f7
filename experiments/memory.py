"""Memory every pipeline stage needs, computed from the configuration and checked at start-up.

The replay buffers dominate: a 200 × 200 × 5 uint8 BEV transition (obs and next obs) is 400 KB,
so the paper preset's critic pretraining (one buffer of 100 k transitions) would need 37 GiB and
its final stage (3 seeds) 112 GiB; storing scenes instead (``PipelineConfig.replay_scenes``, the
default for the BEV) takes 12 kB per transition (1.1 and 3.3 GiB). ``build_context`` calls
``check_needs`` before it writes ``config.json``, so a run that cannot fit is refused before any
stage starts, with every stage's number. The replay sizes come from the same functions that
size (and check) the buffers at construction (``asap_jax.training.replay_item_spec``,
``asap_jax.agents.replay.replay_memory_bytes``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any

import jax
import numpy as np

from asap_jax.agents.replay import available_memory_bytes, replay_memory_bytes
from asap_jax.training import replay_item_spec
from experiments.presets import PipelineConfig

GIB = 2**30
MEMORY_FRACTION = 0.8  # share of the free memory a stage may take (as the replay check)


@dataclasses.dataclass(frozen=True)
class StageNeed:
    """Peak memory of one pipeline stage.

    Attributes:
        stage: stage id (``demos``, ``expert_rl``, ``recovery``, ``actor``, ``critic``,
            ``asap_rl``, ``evaluate``).
        label: the stage's name in messages.
        bytes: what its largest allocations take.
        detail: how the number is made up.
        option: the setting that lowers it.
    """

    stage: str
    label: str
    bytes: int
    detail: str
    option: str = ""


def _tree_bytes(tree: Any) -> int:
    return int(
        sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))
    )


def stage_needs(
    config: PipelineConfig,
    *,
    obs_shape: tuple[int, ...],
    obs_dtype: Any,
    action_size: int,
    scene_bytes: int,
    scene_spec: Any = None,
) -> list[StageNeed]:
    """Bytes each stage of ``config``'s pipeline needs at its peak (pure arithmetic).

    Args:
        config: the pipeline configuration.
        obs_shape, obs_dtype: one observation of the agents.
        action_size: skill parameters per action.
        scene_bytes: bytes of one scene state (demonstrations store one per skill boundary).
        scene_spec: the scene's shape structs; with ``config.stores_scenes`` the replay holds
            scenes rather than observations.

    Returns:
        One ``StageNeed`` per stage, in pipeline order (``expert_rl`` only for
        ``expert="rl"``).
    """
    obs_spec = jax.ShapeDtypeStruct(tuple(obs_shape), np.dtype(obs_dtype))
    obs_bytes = _tree_bytes(obs_spec)
    stored = scene_spec if config.stores_scenes and scene_spec is not None else obs_spec
    item = replay_item_spec(stored, action_size)
    item_bytes = _tree_bytes(item)
    h = config.horizon
    e = config.demo_episodes
    decisions = -(-config.demo_max_steps // h)  # skill boundaries (stored scenes) per episode
    steps = decisions * h + 1
    # states (5 floats) and controls (2 floats) per step, a scene per skill boundary
    demo_bytes = e * (steps * 7 * 4 + decisions * scene_bytes)
    segments = e * decisions  # an upper bound: episodes that end early have fewer
    # DAgger: every round labels up to episodes x decisions states (one scene and one
    # skill's states and controls each), all of them held at once while a round rolls out.
    dagger = config.dagger
    dagger_decisions = dagger.max_decisions or config.eval_max_decisions
    labels = dagger.rounds * dagger.episodes * dagger_decisions
    rollout_bytes = 0
    if dagger.rounds:
        rollout_bytes = 2 * dagger.episodes * dagger_decisions * (scene_bytes + (h + 1) * 7 * 4)
    needs = []
    if config.expert == "rl":
        train = config.expert_train or config.train
        needs.append(
            StageNeed(
                "expert_rl",
                "RL expert",
                replay_memory_bytes(train.replay_capacity, item),
                f"replay 1 x {train.replay_capacity:,} x {item_bytes:,} B",
                "expert_train.replay_capacity",
            )
        )
    needs += [
        StageNeed(
            "demos",
            "demonstrations",
            demo_bytes,
            f"{e} episodes x {steps} steps, {decisions} scenes of {scene_bytes:,} B each",
            "demo_episodes",
        ),
        StageNeed(
            "recovery",
            "recovery",
            demo_bytes + 3 * segments * (h + 1) * 5 * 4,
            f"demonstrations + up to {segments:,} segments of {h + 1} states",
            "demo_episodes",
        ),
        StageNeed(
            "actor",
            "actor pretraining",
            (segments + labels) * (obs_bytes + scene_bytes + action_size * 4) + rollout_bytes,
            f"observations of up to {segments:,} segments"
            + (f" and {labels:,} DAgger labels" if labels else "")
            + f" x {obs_bytes:,} B",
            "demo_episodes, dagger.episodes or the observation size",
        ),
        StageNeed(
            "critic",
            "critic pretraining",
            replay_memory_bytes(config.critic_train.replay_capacity, item),
            f"replay 1 x {config.critic_train.replay_capacity:,} x {item_bytes:,} B",
            "critic_train.replay_capacity",
        ),
        StageNeed(
            "asap_rl",
            "asap_rl",
            replay_memory_bytes(config.train.replay_capacity, item, config.num_seeds),
            f"replay {config.num_seeds} x {config.train.replay_capacity:,} x {item_bytes:,} B",
            "train.replay_capacity or --num-seeds",
        ),
        StageNeed(
            "evaluate",
            "evaluation",
            config.eval_episodes * (obs_bytes + scene_bytes)
            + config.eval_max_decisions * scene_bytes,
            f"{config.eval_episodes} episodes",
            "eval_episodes",
        ),
    ]
    return needs


def pipeline_needs(config: PipelineConfig) -> list[StageNeed]:
    """``stage_needs`` of ``config``, with the shapes taken from its environment (built, not
    run: nothing the stages allocate is allocated here)."""
    from asap_jax.skill_env import SkillEnv

    env, env_params = config.make_env()
    skill_env = SkillEnv(env, skill=config.skill, horizon=config.horizon)
    return needs_of(config, env, env_params, skill_env.action_size)


def needs_of(
    config: PipelineConfig, env: Any, env_params: Any, action_size: int
) -> list[StageNeed]:
    """``stage_needs`` for a built control-space ``env`` and its skill ``action_size``."""
    scene = jax.eval_shape(lambda k: env.reset_state(k, env_params), jax.random.PRNGKey(0))
    return stage_needs(
        config,
        obs_shape=tuple(env.observation_shape),
        obs_dtype=env.observation_dtype,
        action_size=action_size,
        scene_bytes=_tree_bytes(scene),
        scene_spec=scene,
    )


def describe(
    needs: Iterable[StageNeed], available: int | None = None, where: str = ""
) -> list[str]:
    """One short line per stage (and a heading with the available memory)."""
    needs = list(needs)
    head = "memory per stage"
    if available is not None:
        head += f" (available: {available / GIB:.1f} GiB of {where}; a stage may use "
        head += f"{MEMORY_FRACTION:.0%})"
    lines = [head + ":"]
    width = max((len(n.label) for n in needs), default=0)
    lines += [f"  {n.label:<{width}}  {_size(n.bytes):>10}  ({n.detail})" for n in needs]
    return lines


def _size(num_bytes: int) -> str:
    if num_bytes >= GIB:
        return f"{num_bytes / GIB:.2f} GiB"
    if num_bytes >= 2**20:
        return f"{num_bytes / 2**20:.1f} MiB"
    return f"{num_bytes / 2**10:.1f} KiB"


def check_needs(
    needs: Iterable[StageNeed],
    *,
    available: int | None = None,
    where: str | None = None,
    fraction: float = MEMORY_FRACTION,
) -> None:
    """Raises MemoryError listing every stage's need if one of them does not fit.

    Args:
        needs: the stages the run will reach.
        available: free bytes (default: measured, as the replay's construction-time check:
            the device's allocator limit on an accelerator, the host's available RAM on CPU).
        where: what ``available`` measures (for the message).
        fraction: share of ``available`` one stage may take.
    """
    needs = list(needs)
    if available is None:
        available, measured = available_memory_bytes()
        where = where or measured
    where = where or "memory"
    limit = fraction * available
    too_big = [n for n in needs if n.bytes > limit]
    if not too_big:
        return
    listing = ", ".join(f"{n.label}: {n.bytes / GIB:.1f} GiB" for n in needs)
    options = "; ".join(f"{n.label}: lower {n.option}" for n in too_big if n.option)
    raise MemoryError(
        f"this run needs more memory than there is ({listing}; available: "
        f"{available / GIB:.1f} GiB of {where}, of which a stage may use {fraction:.0%}, "
        f"{limit / GIB:.1f} GiB). Too big: {', '.join(n.label for n in too_big)}. "
        f"{options}; or use a smaller observation (--bev-size) or a machine with more memory. "
        "Nothing was written."
    )
