"""Presets of the ASAP-RL pipeline (``smoke``, ``cpu``, ``paper``) as plain dataclasses.

``PipelineConfig`` gathers every setting of the pipeline; ``preset(name)`` returns one and the
command line (``experiments.highway``) overrides single fields. Everything here is static and
JSON-able, so it is saved with the run and compared on ``--resume``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Literal

import envs
from asap_jax.agents.sac import SACConfig
from asap_jax.experts import RuleExpertConfig
from asap_jax.priors import ActorPretrainConfig
from asap_jax.skill_env import REFERENCE_MAX_HORIZON
from asap_jax.skills import RecoveryConfig
from asap_jax.train import TrainConfig
from envs import validation

PRESETS = ("smoke", "cpu", "paper")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Every setting of the ASAP-RL pipeline (paper Algorithm 1).

    Attributes:
        preset: the preset this config started from.
        seed: base seed; stage k uses seed + k, the final RL stage seeds seed .. seed + n - 1.
        num_seeds: seeds of the final ASAP-RL stage, trained together in one ``vmap``.
        env: overrides passed to ``envs.make("highway", ...)`` (road, traffic, observation).
        skill: skill semantics, ``"paper"`` or ``"reference"``.
        horizon: T, simulation steps per skill.
        expert: ``"rule"`` (rule-based driver in control space) or ``"rl"`` (a skill-space SAC
            agent trained without priors, rolled out deterministically, successes kept).
        demo_episodes: expert episodes rolled out (vmapped).
        demo_max_steps: simulation-step budget per rule-expert episode.
        demo_successful_only: keep only successful episodes (the paper's choice for the RL
            expert).
        rule_expert: settings of the rule-based expert (action perturbation included).
        expert_train: training budget of the RL expert (``expert="rl"``).
        recovery: skill recovery settings.
        recovery_batch: segments per recovery call.
        actor_pretrain: actor pretraining settings.
        critic_pretrain_updates: critic updates with the pretrained actor frozen (the
            original: 4000).
        critic_train: collection settings of critic pretraining (its ``num_chunks`` ×
            ``iterations_per_chunk`` × ``updates_per_iteration`` is set from the updates).
        sac: SAC settings of every skill-space learner.
        train: the ASAP-RL training budget (and of the No-Prior expert if not given).
        eval_episodes: held-out episodes of the final evaluation (fresh seeds).
        eval_max_decisions: decision budget per evaluation episode.
        gif_episodes: evaluation episodes drawn as GIFs.
    """

    preset: str = "cpu"
    seed: int = 0
    num_seeds: int = 1
    env: dict[str, Any] = dataclasses.field(default_factory=dict)
    skill: Literal["paper", "reference"] = "paper"
    horizon: int = 10
    expert: Literal["rule", "rl"] = "rule"
    demo_episodes: int = 64
    demo_max_steps: int = 1200
    demo_successful_only: bool = False
    rule_expert: RuleExpertConfig = RuleExpertConfig()
    expert_train: TrainConfig | None = None
    recovery: RecoveryConfig = RecoveryConfig()
    recovery_batch: int = 4096
    actor_pretrain: ActorPretrainConfig = ActorPretrainConfig()
    critic_pretrain_updates: int = 4000
    critic_train: TrainConfig = TrainConfig()
    sac: SACConfig = SACConfig()
    train: TrainConfig = TrainConfig()
    eval_episodes: int = 100
    eval_max_decisions: int = 300
    gif_episodes: int = 1

    def __post_init__(self):
        owner = "PipelineConfig"
        count = functools.partial(validation.check_int, owner)
        validation.check_choice(owner, "preset", self.preset, PRESETS)
        count("seed", self.seed, lo=0, hi=2**31 - 1)
        validation.check_type(owner, "env", self.env, dict)
        validation.check_choice(owner, "skill", self.skill, ("paper", "reference"))
        validation.check_choice(owner, "expert", self.expert, ("rule", "rl"))
        for name in (
            "num_seeds",
            "horizon",
            "demo_episodes",
            "demo_max_steps",
            "recovery_batch",
            "critic_pretrain_updates",
            "eval_episodes",
            "eval_max_decisions",
        ):
            count(name, getattr(self, name), lo=1)
        count("gif_episodes", self.gif_episodes, lo=0)
        validation.check_bool(owner, "demo_successful_only", self.demo_successful_only)
        for name, cls in (
            ("rule_expert", RuleExpertConfig),
            ("recovery", RecoveryConfig),
            ("actor_pretrain", ActorPretrainConfig),
            ("critic_train", TrainConfig),
            ("sac", SACConfig),
            ("train", TrainConfig),
        ):
            validation.check_type(owner, name, getattr(self, name), cls)
        if self.expert_train is not None:
            validation.check_type(owner, "expert_train", self.expert_train, TrainConfig)
        if self.skill == "reference" and self.horizon > REFERENCE_MAX_HORIZON:
            raise ValueError(
                f"{owner}.horizon must be <= {REFERENCE_MAX_HORIZON} steps with skill "
                f"'reference' (its 30-m path at 1 m per step at most), got {self.horizon}."
            )
        if self.demo_max_steps < self.horizon:
            raise ValueError(
                f"{owner}.demo_max_steps ({self.demo_max_steps}) must cover at least one skill "
                f"(horizon = {self.horizon} steps)."
            )
        # The environment overrides are checked now, before anything is built or written.
        try:
            envs.make("highway", **self.env)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{owner}.env: {err}") from err

    def replace(self, **changes: Any) -> PipelineConfig:
        """A copy with ``changes`` (validated again)."""
        return dataclasses.replace(self, **changes)


def preset(name: str) -> PipelineConfig:
    """The named preset.

    ``smoke``: seconds per stage, for tests and CI (tiny road, few vehicles, tiny budgets).
    ``cpu``: the whole pipeline on a 2-core CPU in well under an hour: vector observations and
    an MLP (SAC on the BEV is compute-bound on a CPU: about 1 update/s), a 3-block road (about
    250 m, the first 200 m with dense traffic), the time limit as a terminal (as the original;
    the vector observation carries the remaining time), 512 perturbed rule-expert episodes.
    ``paper``: the paper's setting, meant for a GPU: 200 × 200 × 5 BEV, the paper's networks, the
    original's 10-block highway, batch 128, 3 seeds.
    """
    if name == "smoke":
        return PipelineConfig(
            preset="smoke",
            num_seeds=2,
            env=dict(num_blocks=0, first_block_m=80.0, spawn_range_m=60.0, max_vehicles=16),
            demo_episodes=4,
            demo_max_steps=300,
            recovery_batch=256,
            actor_pretrain=ActorPretrainConfig(epochs=3, batch_size=32),
            critic_pretrain_updates=16,
            critic_train=TrainConfig(
                num_envs=2,
                batch_size=32,
                replay_capacity=512,
                min_replay_size=32,
                eval_every_chunks=0,
                checkpoint_every_chunks=0,
            ),
            sac=SACConfig(hidden_sizes=(32, 32)),
            train=TrainConfig(
                num_chunks=2,
                iterations_per_chunk=8,
                num_envs=2,
                updates_per_iteration=2,
                batch_size=32,
                replay_capacity=512,
                min_replay_size=32,
                eval_every_chunks=1,
                eval_episodes=2,
                eval_max_steps=40,
                checkpoint_every_chunks=1,
            ),
            eval_episodes=4,
            eval_max_decisions=40,
        )
    if name == "cpu":
        return PipelineConfig(
            preset="cpu",
            num_seeds=3,
            env=dict(num_blocks=3, timeout_is_terminal=True),
            demo_episodes=512,
            rule_expert=RuleExpertConfig(noise_std=0.2),
            demo_max_steps=1000,
            actor_pretrain=ActorPretrainConfig(epochs=60),
            critic_pretrain_updates=4000,
            critic_train=TrainConfig(
                num_envs=16,
                batch_size=128,
                replay_capacity=100_000,
                min_replay_size=256,
                eval_every_chunks=0,
                checkpoint_every_chunks=1,
            ),
            sac=SACConfig(hidden_sizes=(256, 256)),
            train=TrainConfig(
                num_chunks=30,
                iterations_per_chunk=250,
                num_envs=16,
                updates_per_iteration=4,
                batch_size=128,
                replay_capacity=100_000,
                min_replay_size=256,
                eval_every_chunks=2,
                eval_episodes=32,
                eval_max_steps=150,
                checkpoint_every_chunks=2,
            ),
            eval_episodes=100,
            eval_max_decisions=150,
        )
    if name == "paper":
        return PipelineConfig(
            preset="paper",
            num_seeds=3,
            env=dict(observation="bev"),
            demo_episodes=256,
            demo_max_steps=2000,
            actor_pretrain=ActorPretrainConfig(epochs=300, batch_size=32),
            critic_pretrain_updates=4000,
            critic_train=TrainConfig(
                num_envs=12,
                batch_size=128,
                replay_capacity=100_000,
                min_replay_size=128,
                eval_every_chunks=0,
                checkpoint_every_chunks=1,
            ),
            sac=SACConfig(architecture="paper"),
            train=TrainConfig(
                num_chunks=50,
                iterations_per_chunk=100,
                num_envs=12,
                rollout_steps=10,
                updates_per_iteration=10,
                batch_size=128,
                replay_capacity=100_000,
                min_replay_size=128,
                eval_every_chunks=5,
                eval_episodes=10,
                eval_max_steps=300,
                checkpoint_every_chunks=5,
            ),
            eval_episodes=100,
            eval_max_decisions=300,
        )
    raise ValueError(f"unknown preset {name!r}; choose one of {PRESETS}.")
