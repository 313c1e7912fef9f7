"""Presets of the ASAP-RL pipeline (``smoke``, ``cpu``, ``cpu-bev``, ``paper``) as dataclasses.

``PipelineConfig`` gathers every setting of the highway pipeline: the environment's static
``HighwayConfig`` (shapes, road, observation), overrides of its traced ``EnvParams``
(``EnvParamsOverrides``) and the agents' configs. ``JunctionPipelineConfig`` is the same
pipeline on the roundabout or the intersection: a ``JunctionConfig`` and the junction expert's
settings in place of the highway's. ``preset(name, scenario)`` returns one: the paper's
setting is the base and the other presets replace what they scale down. ``resolve`` applies
the settings that follow from others (the command line calls it). Everything here is static and
JSON-able, so it is saved with the run and compared on ``--resume``.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any, Literal

import envs
from asap_jax.agents.sac import SACConfig
from asap_jax.experts import RuleExpertConfig
from asap_jax.files import register_added_setting
from asap_jax.priors import ActorPretrainConfig, DaggerConfig
from asap_jax.skill_env import REFERENCE_MAX_HORIZON
from asap_jax.skills import RecoveryConfig
from asap_jax.training import TrainConfig
from envs import validation
from envs.junction.config import JunctionConfig
from envs.junction.expert import JunctionExpertConfig

# The junction block joined the junction vector observation after runs were made: a saved
# junction configuration without ``num_conflicts`` had none (resumes and evaluations of such
# runs rebuild their agents).
register_added_setting(
    "num_conflicts", 0, lambda config: config.get("scenario") in ("roundabout", "intersection")
)
# DAgger joined the pipeline after runs were made: a saved pipeline configuration without
# ``dagger`` pretrained its actor by behaviour cloning alone.
register_added_setting(
    "dagger", dataclasses.asdict(DaggerConfig(rounds=0)), lambda config: "actor_pretrain" in config
)

# The junction expert's closing-speed term for the gap ahead of a lane change came later: a saved
# junction expert without ``safe_time_ahead_s`` needed the fixed gap alone. (Its braking for the
# speed caps of bends changed at the same time and is no setting: a resumed run whose
# demonstrations are not yet collected collects them with it.)
register_added_setting(
    "safe_time_ahead_s", 0.0, lambda config: "conflict_margin_m" in config and "noise_std" in config
)

# The BEV could draw the road on past its end later: a saved BEV configuration without
# ``draw_past_end`` drew the end.
register_added_setting(
    "draw_past_end", False, lambda config: "draw_oncoming" in config and "size_px" in config
)

# The shared encoder could be kept as pretrained later: a saved SAC configuration without
# ``train_encoder`` trained it.
register_added_setting("train_encoder", True, lambda config: "prior_kl" in config)

PresetName = Literal["smoke", "cpu", "cpu-bev", "paper"]
PRESETS: tuple[str, ...] = typing.get_args(PresetName)
ScenarioName = Literal["highway", "roundabout", "intersection"]
SCENARIOS: tuple[str, ...] = typing.get_args(ScenarioName)


@dataclasses.dataclass(frozen=True)
class EnvParamsOverrides:
    """Values of the traced ``envs.EnvParams`` that differ from its defaults.

    Every field is ``None`` (keep the ``EnvParams`` default) or a number in SI units. They are
    checked at construction with ``envs.validate_params``.

    Attributes:
        idm_accel_max: IDM comfortable acceleration a of the traffic (m/s²).
        idm_decel_comfort: IDM comfortable deceleration b (m/s²).
        idm_decel_max: hard braking limit of the traffic (m/s²).
        idm_min_gap: IDM jam distance s0, bumper to bumper (m).
        idm_time_headway: IDM time headway T (s).
        idm_delta: IDM acceleration exponent δ.
        mobil_politeness: MOBIL politeness p, in [0, 1].
        mobil_gain_threshold: MOBIL acceleration-gain threshold of a lane change (m/s²).
        mobil_safe_braking: MOBIL safe braking b_safe imposed on the new follower (m/s²).
        mobil_period: time between two lane-change decisions of a vehicle (s).
        lane_change_time: time constant of the lateral approach to the new lane (s).
        lane_change_max_lateral_speed: largest lateral speed of a lane change (m/s).
        lane_change_min_length_m: shortest distance constant of a lane change (m).
        lane_change_max_heading_rad: largest heading off the lane (rad).
        lane_change_max_curvature: heading change per metre travelled (1/m).
        lane_speed_mean: mean target speed of a lane's traffic (m/s).
        lane_speed_spread: half-width of the uniform lane target speed (m/s).
        traffic_max_speed: speed limit of the traffic (m/s).
        reward_progress: reward per ``progress_unit_m`` of progress.
        progress_unit_m: distance of one progress reward (m).
        reward_destination: reward for reaching the end of the road.
        reward_crash: reward for a collision.
        reward_out_of_road: reward for leaving the road.
        reward_pass_car: reward per car passed.
        reward_timeout: reward at the time limit.
    """

    idm_accel_max: float | None = None
    idm_decel_comfort: float | None = None
    idm_decel_max: float | None = None
    idm_min_gap: float | None = None
    idm_time_headway: float | None = None
    idm_delta: float | None = None
    mobil_politeness: float | None = None
    mobil_gain_threshold: float | None = None
    mobil_safe_braking: float | None = None
    mobil_period: float | None = None
    lane_change_time: float | None = None
    lane_change_max_lateral_speed: float | None = None
    lane_change_min_length_m: float | None = None
    lane_change_max_heading_rad: float | None = None
    lane_change_max_curvature: float | None = None
    lane_speed_mean: float | None = None
    lane_speed_spread: float | None = None
    traffic_max_speed: float | None = None
    reward_progress: float | None = None
    progress_unit_m: float | None = None
    reward_destination: float | None = None
    reward_crash: float | None = None
    reward_out_of_road: float | None = None
    reward_pass_car: float | None = None
    reward_timeout: float | None = None

    def __post_init__(self):
        envs.validate_params(envs.EnvParams().replace(**self.overrides()))

    def overrides(self) -> dict[str, float]:
        """The fields that are set (not None), as ``envs.make`` keyword arguments."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if getattr(self, f.name) is not None
        }


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Every setting of the ASAP-RL pipeline (paper Algorithm 1).

    Attributes:
        preset: the preset the other defaults come from: smoke (seconds per stage, for tests),
            cpu (vector observations, a 2-core CPU in under an hour), cpu-bev (the cpu preset
            from a 64 x 64 x 5 BEV of the same 100 m x 100 m and the shared patch encoder),
            paper (200 x 200 x 5 BEV and the paper's networks, for a GPU).
        seed: base seed; stage k uses seed + k, and seed i of the final RL stage is
            seed + 100 + i.
        num_seeds: seeds of the final ASAP-RL stage, trained together in one ``vmap``.
        env: static settings of the scenario (road, traffic, observation).
        env_params: traced parameters of the scenario (traffic behaviour, rewards); None keeps
            the scenario's default.
        skill: skill semantics: paper (4 parameters) or the released code's (3).
        horizon: T, simulation steps per skill.
        expert: rule (rule-based driver in control space) or rl (a skill-space SAC agent
            trained without priors, rolled out deterministically, successes kept; the paper's).
        demo_episodes: expert episodes rolled out (vmapped).
        demo_max_steps: simulation-step budget per rule-expert episode.
        demo_successful_only: keep only successful episodes (the paper's choice for the RL
            expert).
        rule_expert: settings of the scenario's rule-based expert (action perturbation
            included).
        expert_train: training budget of the RL expert (``expert="rl"``); without it, ``train``.
        recovery: skill recovery settings.
        recovery_batch: segments per recovery call.
        actor_pretrain: actor pretraining settings.
        dagger: DAgger rounds that refine the pretrained actor with rule-expert labels of the
            states it visits (0 rounds: behaviour cloning only, the paper's).
        critic_pretrain_updates: critic pretraining updates with the actor frozen (the
            original: 4000).
        critic_train: collection settings of critic pretraining (its ``num_chunks`` ×
            ``iterations_per_chunk`` × ``updates_per_iteration`` is set from the updates).
        sac: SAC settings of every skill-space learner.
        train: the ASAP-RL training budget (and of the RL expert without ``expert_train``).
        eval_episodes: held-out evaluation episodes per seed (fresh seeds).
        eval_max_decisions: decision budget per evaluation episode.
        gif_episodes: evaluation episodes drawn as GIFs.
        replay_scenes: SAC replay stores scenes (a few kB) instead of observations and
            re-renders each sampled batch (a 200 x 200 x 5 BEV is 200 kB); None: for BEV
            observations.
    """

    preset: PresetName = "cpu"
    seed: int = 0
    num_seeds: int = 1
    env: envs.HighwayConfig = envs.HighwayConfig()
    env_params: EnvParamsOverrides = EnvParamsOverrides()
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
    dagger: DaggerConfig = DaggerConfig()
    critic_pretrain_updates: int = 4000
    critic_train: TrainConfig = TrainConfig()
    sac: SACConfig = SACConfig()
    train: TrainConfig = TrainConfig()
    eval_episodes: int = 100
    eval_max_decisions: int = 300
    gif_episodes: int = 1
    replay_scenes: bool | None = None

    # The types of ``env`` and ``rule_expert`` (a subclass for other scenarios changes both).
    _scenario_types = (envs.HighwayConfig, RuleExpertConfig)

    def __post_init__(self):
        owner = "PipelineConfig"
        count = functools.partial(validation.check_int, owner)
        validation.check_choice(owner, "preset", self.preset, PRESETS)
        count("seed", self.seed, lo=0, hi=2**31 - 1)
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
        if self.replay_scenes is not None:
            validation.check_bool(owner, "replay_scenes", self.replay_scenes)
        env_type, expert_type = self._scenario_types
        for name, cls in (
            ("env", env_type),
            ("env_params", EnvParamsOverrides),
            ("rule_expert", expert_type),
            ("recovery", RecoveryConfig),
            ("actor_pretrain", ActorPretrainConfig),
            ("dagger", DaggerConfig),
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
        if self.dagger.rounds and self.expert != "rule":
            raise ValueError(
                f"{owner}.dagger.rounds={self.dagger.rounds} needs expert='rule' (the rule expert "
                f"labels the states the actor visits); got expert={self.expert!r}."
            )

    def replace(self, **changes: Any) -> PipelineConfig:
        """A copy with ``changes`` (validated again)."""
        return dataclasses.replace(self, **changes)

    @property
    def stores_scenes(self) -> bool:
        """Whether SAC replay holds scenes (``replay_scenes``, by default for the BEV)."""
        if self.replay_scenes is None:
            return self.env.observation == "bev"
        return self.replay_scenes

    @property
    def scenario(self) -> str:
        """``"highway"``, ``"roundabout"`` or ``"intersection"``."""
        return getattr(self.env, "scenario", "highway")

    def make_env(self) -> tuple[Any, envs.EnvParams]:
        """The control-space environment and its parameters."""
        return envs.make(self.scenario, config=self.env, **self.env_params.overrides())

    def env_overrides(self) -> dict[str, Any]:
        """The environment settings that differ from the scenario's defaults (``bev`` as a dict
        of its differing fields), then the traced parameters that are set."""
        default = envs.HighwayConfig()
        if self.scenario != "highway":
            default = JunctionConfig(scenario=self.scenario)
        out = _differences(self.env, default)
        out.pop("scenario", None)
        if "bev" in out:
            out["bev"] = _differences(self.env.bev, envs.BEVConfig())
        return out | self.env_params.overrides()


@dataclasses.dataclass(frozen=True)
class JunctionPipelineConfig(PipelineConfig):
    """The ASAP-RL pipeline on the roundabout or the intersection (``envs.junction``).

    Every setting is ``PipelineConfig``'s, but for these two.

    Attributes:
        env: static settings of the lane-graph scenario; ``env.scenario`` names it.
        rule_expert: settings of the junction expert (``envs.junction.expert``).
    """

    env: JunctionConfig = JunctionConfig()
    rule_expert: JunctionExpertConfig = JunctionExpertConfig()

    _scenario_types = (JunctionConfig, JunctionExpertConfig)


def config_class(scenario: str) -> type[PipelineConfig]:
    """``PipelineConfig`` for the highway, ``JunctionPipelineConfig`` for the junctions."""
    validation.check_choice("config_class", "scenario", scenario, SCENARIOS)
    return PipelineConfig if scenario == "highway" else JunctionPipelineConfig


def _differences(value: Any, default: Any) -> dict[str, Any]:
    return {
        f.name: getattr(value, f.name)
        for f in dataclasses.fields(value)
        if getattr(value, f.name) != getattr(default, f.name)
    }


def critic_train_like(train: TrainConfig, checkpoint_every_chunks: int = 1) -> TrainConfig:
    """Critic pretraining's collection settings: ``train``'s environments, batch and replay,
    no evaluation, a checkpoint every ``checkpoint_every_chunks`` chunks."""
    return TrainConfig(
        num_envs=train.num_envs,
        batch_size=train.batch_size,
        replay_capacity=train.replay_capacity,
        min_replay_size=train.min_replay_size,
        eval_every_chunks=0,
        checkpoint_every_chunks=checkpoint_every_chunks,
    )


def preset(name: str, scenario: str = "highway") -> PipelineConfig:
    """The named preset of ``scenario`` (``"highway"``, ``"roundabout"``, ``"intersection"``).

    The junction presets are the highway's with the scenario's road (``junction_preset``).

    ``paper``: the paper's setting, meant for a GPU: 200 × 200 × 5 BEV, the paper's networks, the
    original's 10-block highway, batch 128, 3 seeds. The other presets replace parts of it.
    ``cpu``: the whole pipeline on a 2-core CPU in well under an hour: vector observations and
    128-128 MLPs (SAC on the BEV is compute-bound on a CPU: about 1 update/s), a 3-block road
    (about 250 m, the first 200 m with dense traffic), the time limit as a terminal (as the
    original; the vector observation carries the remaining time) that costs a little less than
    a crash (−4 against −5; the original's costs nothing), 512 perturbed rule-expert episodes,
    60 RL chunks (60k updates per seed).
    ``cpu-bev``: the ``cpu`` preset learning from the paper's observation on a CPU: the 5-channel
    BEV of the same 100 m × 100 m at 64 × 64 (1.5625 m/px), the ``patch`` networks (one
    space-to-depth encoder shared by actor and critics, critic gradient only), scene replay,
    and 20 RL chunks (20k updates per seed) to stay within 90 minutes. The time limit stays a
    terminal, as in the original, although the image does not show the remaining time, and
    costs nothing (the original's reward).
    ``smoke``: seconds per stage, for tests and CI (tiny road, few vehicles, tiny budgets).
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {PRESETS}.")
    validation.check_choice("preset", "scenario", scenario, SCENARIOS)
    if scenario != "highway":
        return junction_preset(name, scenario)
    paper_train = TrainConfig(
        num_chunks=50,
        num_envs=12,
        rollout_steps=10,
        updates_per_iteration=10,
        eval_every_chunks=5,
        eval_max_steps=300,
        checkpoint_every_chunks=5,
    )
    paper = PipelineConfig(
        preset="paper",
        num_seeds=3,
        env=envs.HighwayConfig(observation="bev"),
        demo_episodes=256,
        demo_max_steps=2000,
        actor_pretrain=ActorPretrainConfig(epochs=300, batch_size=32),
        critic_train=critic_train_like(paper_train),
        sac=SACConfig(architecture="paper"),
        train=paper_train,
    )
    if name == "paper":
        return paper
    if name in ("cpu", "cpu-bev"):
        cpu_train = TrainConfig(
            num_chunks=60,
            iterations_per_chunk=250,
            num_envs=16,
            updates_per_iteration=4,
            min_replay_size=256,
            eval_every_chunks=2,
            eval_episodes=32,
            eval_max_steps=150,
            checkpoint_every_chunks=2,
        )
        cpu = paper.replace(
            preset="cpu",
            env=envs.HighwayConfig(num_blocks=3, timeout_is_terminal=True),
            # Under the original's rewards a timeout costs only the last few progress rewards
            # (road completion 0.97 at the time limit), so SAC settled for following slow
            # traffic and timed out in a quarter of the episodes. Here a timeout costs a little
            # less than a crash (-5): as much, and the agent crashed twice as often as at -3
            # to pass; -4 arrived most often of -3, -4, -5 (README: the pipeline). The vector
            # observation carries the remaining time, so it is a penalty the agent sees coming.
            env_params=EnvParamsOverrides(reward_timeout=-4.0),
            demo_episodes=512,
            demo_max_steps=1000,
            rule_expert=RuleExpertConfig(noise_std=0.2),
            actor_pretrain=ActorPretrainConfig(epochs=60),
            # 40 chunks of about a second each: a checkpoint every 5 instead of every one cut
            # the stage's time outside its chunks and compile from 14.7 s to 5.8 s.
            critic_train=critic_train_like(cpu_train, checkpoint_every_chunks=5),
            # 128-wide MLPs take half the update time of 256-wide ones; success was the same
            # and collisions within the seeds' spread (README: the pipeline's speed), and the
            # SAC updates are most of the RL stage on a CPU.
            sac=SACConfig(hidden_sizes=(128, 128)),
            train=cpu_train,
            eval_max_decisions=150,
        )
        if name == "cpu":
            return cpu
        # The road goes on past its end in the image: an agent that saw the dead end 50 m
        # ahead stopped in front of it (README: learning from the BEV).
        bev = envs.BEVConfig(size_px=64, meters_per_px=100.0 / 64, draw_past_end=True)
        # A BEV update costs ~2x an MLP one: 20 chunks keep the preset in 90 min. The image
        # does not show the remaining time; the timeout penalty is the cpu preset's all the
        # same (README: learning from the BEV).
        return cpu.replace(
            preset="cpu-bev",
            env=dataclasses.replace(cpu.env, observation="bev", bev=bev),
            sac=SACConfig(architecture="patch"),
            train=dataclasses.replace(cpu_train, num_chunks=20),
        )
    smoke_train = TrainConfig(
        num_chunks=2,
        iterations_per_chunk=8,
        num_envs=2,
        updates_per_iteration=2,
        batch_size=32,
        replay_capacity=512,
        min_replay_size=32,
        eval_episodes=2,
        eval_max_steps=40,
        checkpoint_every_chunks=1,
    )
    return paper.replace(
        preset="smoke",
        num_seeds=2,
        env=envs.HighwayConfig(
            num_blocks=0, first_block_m=80.0, spawn_range_m=60.0, max_vehicles=16
        ),
        demo_episodes=4,
        demo_max_steps=300,
        recovery_batch=256,
        actor_pretrain=dataclasses.replace(paper.actor_pretrain, epochs=3),
        critic_pretrain_updates=16,
        critic_train=critic_train_like(smoke_train, checkpoint_every_chunks=0),
        sac=SACConfig(hidden_sizes=(32, 32)),
        train=smoke_train,
        eval_episodes=4,
        eval_max_decisions=40,
    )


def junction_preset(name: str, scenario: str) -> JunctionPipelineConfig:
    """The highway's preset ``name`` on the roundabout or the intersection.

    The agents, budgets and stages are the highway preset's. What changes:

    * the road: the scenario's bank of five maps (``JunctionConfig``) with the preset's
      observation (BEV for ``paper``, 64 x 64 for ``cpu-bev``, vector otherwise) and, as on the
      highway's ``cpu`` presets, the time limit as a terminal;
    * the expert: the junction expert (``envs.junction.expert``), perturbed with σ = 0.1;
    * the episode budgets: routes are 300-640 m (the roundabout's are the longest) and the
      time limit is the route length at 4 m/s, up to 1,600 steps, so demonstrations run for
      1,700 steps and evaluations for 170 skills; evaluation during training runs every 5th
      chunk (a junction step costs about 15 highway steps);
    * ``smoke``: one map, light traffic (density 0.05) and short budgets.
    """
    highway = preset(name)
    base = {
        f.name: getattr(highway, f.name)
        for f in dataclasses.fields(PipelineConfig)
        if f.name not in ("env", "rule_expert")
    }
    env = JunctionConfig(
        scenario=scenario,
        observation=highway.env.observation,
        # The lane-graph road images have no continuation to draw past a road's end.
        bev=dataclasses.replace(highway.env.bev, draw_past_end=False),
        timeout_is_terminal=name in ("cpu", "cpu-bev"),
    )
    expert = JunctionExpertConfig(noise_std=0.1)
    if name == "smoke":
        env = dataclasses.replace(env, num_maps=1, traffic_density=0.05)
        return JunctionPipelineConfig(**base, env=env, rule_expert=expert)
    train = dataclasses.replace(
        highway.train, eval_max_steps=170, eval_every_chunks=5, eval_episodes=16
    )
    if name in ("cpu", "cpu-bev"):
        # The highway's timeout penalty did not help at the junctions (README: the pipeline on
        # the roundabout and the intersection): they keep the original's rewards.
        base["env_params"] = EnvParamsOverrides()
    if name == "cpu":
        # The highway cpu preset's 60 RL chunks were measured on the highway only; the
        # junctions keep 30 (twice as many did not teach the roundabout agent speed).
        train = dataclasses.replace(train, num_chunks=30)
    base.update(
        demo_max_steps=1700,
        eval_max_decisions=170,
        train=train,
    )
    return JunctionPipelineConfig(**base, env=env, rule_expert=expert)


def resolve(cfg: PipelineConfig, *, num_envs: int | None = None) -> PipelineConfig:
    """``cfg`` with the settings that follow from others (the command line applies this).

    1. ``num_envs``, when given, is the number of parallel environments of both SAC stages
       that collect experience: critic pretraining (``critic_train``) and ASAP-RL (``train``).
    2. The MLP is meant for vector observations: with ``env.observation == "bev"``, a
       ``sac.architecture`` of ``"mlp"`` becomes ``"patch"`` (the fast shared encoder); the
       image architectures are kept.

    Raises:
        ValueError: a resulting setting is invalid (e.g. ``num_envs`` < 1), named.
    """
    changes: dict[str, Any] = {}
    if num_envs is not None:
        changes["train"] = dataclasses.replace(cfg.train, num_envs=num_envs)
        changes["critic_train"] = dataclasses.replace(cfg.critic_train, num_envs=num_envs)
    if cfg.env.observation == "bev" and cfg.sac.architecture == "mlp":
        changes["sac"] = dataclasses.replace(cfg.sac, architecture="patch")
    return cfg.replace(**changes) if changes else cfg
