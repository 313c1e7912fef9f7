"""The paper's experiment suites, their methods and the budgets that make them comparable.

Suites (all in the same scenario (highway, roundabout or intersection), observation and
simulation-step budget, 3 seeds per method trained together in one ``vmap``):

    main          PPO, SAC (control space), Constant-SAC (one control held T steps), TaEc-RL and
                  SPiRL (SAC over a VAE's latent skills), ASAP-RL
    skill_length  ASAP-RL with T = 1, 5, 10, 20 (each with its own demonstrations and priors)
    priors        No Prior, BC only, Initiate Actor, KL + Initiate Actor, Initiate Actor + Critic

Budgets are equal in *simulation* steps: a skill decision is T steps, a control decision one,
so a method deciding every h steps takes T0/h times as many decisions as the T0-step skill
learner of the preset. The gradient updates per seed are kept equal too (a control-space
iteration collects T0/h decisions per env before its updates); see ``scaled_train_config``.
The latent skills of TaEc-RL cost no simulator frames (bicycle rollouts of the ego alone);
SPiRL's are learned from the same expert demonstrations as ASAP-RL's priors.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Literal

import envs
from asap_jax.agents.ppo import PPOConfig
from asap_jax.training import TrainConfig
from envs import validation
from experiments.latent_skills import LatentSkillsConfig
from experiments.presets import SCENARIOS, PipelineConfig, preset

BudgetName = Literal["smoke", "cpu", "paper"]
BUDGETS: tuple[str, ...] = typing.get_args(BudgetName)
ObservationName = Literal["vector", "bev"]
OBSERVATIONS: tuple[str, ...] = typing.get_args(ObservationName)
SuiteName = Literal["main", "skill_length", "priors"]


@dataclasses.dataclass(frozen=True)
class Method:
    """One learner of a suite.

    Attributes:
        name: folder and key in ``results.json``.
        label: legend label (the paper's name).
        algo: ``"ppo"``, ``"sac"`` or ``"none"`` (BC: the pretrained actor, no RL).
        action: ``"control"`` (one [steer, accel] per 0.1 s step), ``"constant"`` (one control
            held for ``horizon`` steps), ``"skill"`` (paper motion skills) or ``"latent"`` (a
            trajectory VAE's decoded latent, ``asap_jax.latent.LatentSkillEnv``).
        horizon: simulation steps per decision; None means the budget's T (the preset's).
        init: ``"scratch"``, ``"actor"`` (pretrained actor, fresh critic), ``"actor_kl"``
            (pretrained actor and the same actor as frozen KL prior), ``"double"`` (actor and
            critic pretrained: ASAP-RL), ``"bc"``, or ``"skill_prior"`` (SPiRL: the actor
            starts as the learned skill prior p(z|s), which is also the frozen KL prior, with
            α tuned toward ``Budget.spirl_target_divergence``).
        latent: the latent skills of an ``"latent"`` action: ``"taec"`` or ``"spirl"``.
    """

    name: str
    label: str
    algo: Literal["ppo", "sac", "none"]
    action: Literal["control", "constant", "skill", "latent"]
    horizon: int | None
    init: Literal["scratch", "actor", "actor_kl", "double", "bc", "skill_prior"]
    latent: Literal["taec", "spirl"] | None = None

    def __post_init__(self):
        if (self.action == "latent") != (self.latent is not None):
            raise ValueError(
                f"Method {self.name!r}: latent skills ({self.latent!r}) go with action "
                f"'latent' and only with it (action {self.action!r})."
            )
        if (self.init == "skill_prior") != (self.latent == "spirl"):
            raise ValueError(
                f"Method {self.name!r}: init 'skill_prior' is SPiRL's (latent 'spirl') and "
                f"needs its skill prior; got init {self.init!r} with latent {self.latent!r}."
            )

    @property
    def uses_priors(self) -> bool:
        """Whether the method reads the shared expert artifacts (demonstrations at least)."""
        return self.init != "scratch"


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("ppo", "PPO", "ppo", "control", 1, "scratch"),
        Method("sac", "SAC", "sac", "control", 1, "scratch"),
        Method("constant_sac", "Constant-SAC", "sac", "constant", None, "scratch"),
        Method("taec_rl", "TaEc-RL", "sac", "latent", None, "scratch", latent="taec"),
        Method("spirl", "SPiRL", "sac", "latent", None, "skill_prior", latent="spirl"),
        Method("asap_rl", "ASAP-RL (Initiate Actor + Critic)", "sac", "skill", None, "double"),
        Method("no_prior", "No Prior", "sac", "skill", None, "scratch"),
        Method("bc", "BC only", "none", "skill", None, "bc"),
        Method("init_actor", "Initiate Actor", "sac", "skill", None, "actor"),
        Method("kl_init_actor", "KL + Initiate Actor", "sac", "skill", None, "actor_kl"),
        Method("asap_rl_t1", "ASAP-RL T=1", "sac", "skill", 1, "double"),
        Method("asap_rl_t5", "ASAP-RL T=5", "sac", "skill", 5, "double"),
        Method("asap_rl_t10", "ASAP-RL T=10", "sac", "skill", 10, "double"),
        Method("asap_rl_t20", "ASAP-RL T=20", "sac", "skill", 20, "double"),
    )
}

SUITES: dict[str, tuple[str, ...]] = {
    "main": ("ppo", "sac", "constant_sac", "taec_rl", "spirl", "asap_rl"),
    "skill_length": ("asap_rl_t1", "asap_rl_t5", "asap_rl_t10", "asap_rl_t20"),
    "priors": ("no_prior", "bc", "init_actor", "kl_init_actor", "asap_rl"),
}
SUITE_TITLES = {
    "main": "ASAP-RL against control-space baselines (paper Fig. 5)",
    "skill_length": "Influence of the skill length T (paper Fig. 7)",
    "priors": "Influence of the expert prior (paper Fig. 8)",
}


def suite_title(suite: str, scenario: str = "highway") -> str:
    """The report title of ``suite`` run in ``scenario``."""
    return f"{SUITE_TITLES.get(suite, suite)}, {scenario}"


def suite_methods(suite: str) -> list[Method]:
    """The methods of ``suite``."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; choose one of {tuple(SUITES)}.")
    return [METHODS[m] for m in SUITES[suite]]


# ------------------------------------------------------------------------------------ budgets


@dataclasses.dataclass(frozen=True)
class Budget:
    """The comparison budget: the preset's env and agents, a per-method training budget.

    Attributes:
        name: ``smoke``, ``cpu`` or ``paper``.
        pipeline: the ``PipelineConfig`` every method takes env, SAC, pretraining and the
            skill-space (T0-step) training budget from; ``pipeline.num_seeds`` seeds.
        ppo: PPO settings (the SAC network; ``minibatch_size`` is fitted to the rollout).
        ppo_min_rollout: PPO gathers at least this many decisions per update when the chunk
            allows it (the release gathers 1000).
        latent: how TaEc-RL's and SPiRL's latent skills are trained (their ``horizon`` is the
            pipeline's T).
        spirl_target_divergence: δ in nats: SPiRL tunes α so that KL(π(z|s) ‖ p(z|s)) stays
            near δ (Pertsch et al. use 5), the way SAC tunes it toward a target entropy.
    """

    name: BudgetName
    pipeline: PipelineConfig
    ppo: PPOConfig
    ppo_min_rollout: int = 256
    latent: LatentSkillsConfig = LatentSkillsConfig()
    spirl_target_divergence: float = 5.0

    def __post_init__(self):
        validation.check_choice("Budget", "name", self.name, BUDGETS)
        validation.check_type("Budget", "pipeline", self.pipeline, PipelineConfig)
        validation.check_type("Budget", "ppo", self.ppo, PPOConfig)
        validation.check_int("Budget", "ppo_min_rollout", self.ppo_min_rollout, lo=1)
        validation.check_type("Budget", "latent", self.latent, LatentSkillsConfig)
        if self.latent.horizon != self.pipeline.horizon:
            raise ValueError(
                f"Budget.latent.horizon ({self.latent.horizon}) must be the pipeline's T "
                f"({self.pipeline.horizon}): latent skills replace T-step motion skills."
            )
        validation.check_number(
            "Budget", "spirl_target_divergence", self.spirl_target_divergence, lo=0.0, unit="nats"
        )

    @property
    def base_horizon(self) -> int:
        return self.pipeline.horizon

    @property
    def sim_steps_per_chunk(self) -> int:
        """Simulation steps per seed and chunk, summed over the parallel envs."""
        t = self.pipeline.train
        return t.iterations_per_chunk * t.rollout_steps * t.num_envs * self.base_horizon


def budget(name: str, observation: str | None = None, scenario: str = "highway") -> Budget:
    """The named comparison budget in ``scenario``, derived from ``preset(name, scenario)``.

    ``observation`` (``"vector"`` or ``"bev"``; None keeps the budget's own) sets what every
    method sees. ``"bev"`` gives every method the 5-channel BEV of 100 m × 100 m and the same
    image networks: under ``cpu`` the ``cpu-bev`` preset's 64 × 64 raster and ``patch``
    encoder, under ``smoke`` a 16 × 16 raster and ``patch``, under
    ``paper`` the paper's own BEV and ConvQAC. ``"vector"`` gives the vector observation and
    the MLPs.

    ``smoke``: the smoke preset with 3 seeds (seconds per method, for tests).
    ``cpu``: the cpu preset (vector observation, 3-block road, 256×256 MLPs) with a shorter RL
    stage (8 chunks of 40k simulation steps per seed), evaluation every chunk, 64 expert
    episodes and 1000 critic pretraining updates, so a suite fits ~20 minutes on 2 CPU cores.
    ``paper``: the paper preset unchanged (BEV, paper networks, 50 chunks), for a GPU.
    On the roundabout and the intersection the budgets are the same but for the scenario's
    road, expert and episode lengths (``presets.junction_preset``).
    The latent skills take ``LatentSkillsConfig``'s defaults (3000 VAE and 2000 prior updates),
    20 of each under ``smoke``.
    """
    if name not in BUDGETS:
        raise ValueError(f"unknown budget {name!r}; choose one of {BUDGETS}.")
    validation.check_choice("budget", "scenario", scenario, SCENARIOS)
    base = preset(name, scenario)
    latent = LatentSkillsConfig(horizon=base.horizon)
    if name == "smoke":
        pipeline = base.replace(
            num_seeds=3,
            train=dataclasses.replace(base.train, num_chunks=2, checkpoint_every_chunks=1),
            eval_episodes=4,
        )
        latent = LatentSkillsConfig(
            horizon=base.horizon, num_steps=20, batch_size=32, num_trajectories=256, prior_steps=20
        )
    elif name == "cpu":
        pipeline = base.replace(
            num_seeds=3,
            demo_episodes=64,
            critic_pretrain_updates=1000,
            train=dataclasses.replace(
                base.train,
                num_chunks=8,
                eval_every_chunks=1,
                eval_episodes=16,
                checkpoint_every_chunks=1,
            ),
            eval_episodes=50,
        )
    else:
        pipeline = base.replace(num_seeds=3)
        # One 200 × 200 × 5 BEV is 200 kB: the prior sees 8192 of the ~50k windows (1.6 GB).
        latent = LatentSkillsConfig(horizon=base.horizon, prior_max_pairs=8192)
    if observation is not None:
        pipeline = _with_observation(pipeline, name, observation)
    ppo = PPOConfig(architecture=pipeline.sac.architecture, hidden_sizes=pipeline.sac.hidden_sizes)
    return Budget(name=name, pipeline=pipeline, ppo=ppo, latent=latent)


def _with_observation(pipeline: PipelineConfig, name: str, observation: str) -> PipelineConfig:
    """``pipeline`` with every learner seeing ``observation`` (see ``budget``)."""
    validation.check_choice("budget", "observation", observation, OBSERVATIONS)
    if observation == pipeline.env.observation:
        return pipeline
    if observation == "vector":
        env = dataclasses.replace(pipeline.env, observation="vector")
        return pipeline.replace(env=env, sac=dataclasses.replace(pipeline.sac, architecture="mlp"))
    if name == "cpu":
        bev = preset("cpu-bev", pipeline.scenario)
        return pipeline.replace(env=bev.env, env_params=bev.env_params, sac=bev.sac)
    size = 16 if name == "smoke" else pipeline.env.bev.size_px
    raster = envs.BEVConfig(size_px=size, meters_per_px=100.0 / size)
    env = dataclasses.replace(pipeline.env, observation="bev", bev=raster)
    return pipeline.replace(env=env, sac=dataclasses.replace(pipeline.sac, architecture="patch"))


def method_horizon(b: Budget, method: Method) -> int:
    """Simulation steps per decision of ``method`` under ``b``."""
    return b.base_horizon if method.horizon is None else method.horizon


def scaled_train_config(base: TrainConfig, base_horizon: int, horizon: int) -> TrainConfig:
    """``base`` (decisions of ``base_horizon`` steps) for decisions of ``horizon`` steps.

    Each chunk keeps its simulation steps per seed and its gradient updates: a shorter
    horizon collects ``base_horizon / horizon`` times the decisions per iteration (more
    ``rollout_steps``); a longer one runs proportionally fewer iterations (or rollout steps)
    with more updates each. Replay capacity stays (in transitions); the per-episode
    evaluation budget keeps its simulated time.

    Raises:
        ValueError: when one horizon is not a multiple of the other, or the chunk cannot be
            split evenly.
    """
    if horizon == base_horizon:
        return base
    if base_horizon % horizon == 0:
        factor = base_horizon // horizon
        return dataclasses.replace(
            base,
            rollout_steps=base.rollout_steps * factor,
            eval_max_steps=base.eval_max_steps * factor,
        )
    if horizon % base_horizon:
        raise ValueError(
            f"horizon {horizon} and the budget's T={base_horizon} must divide one another."
        )
    factor = horizon // base_horizon
    eval_steps = -(-base.eval_max_steps // factor)
    if base.rollout_steps % factor == 0:
        return dataclasses.replace(
            base, rollout_steps=base.rollout_steps // factor, eval_max_steps=eval_steps
        )
    if base.iterations_per_chunk % factor == 0:
        return dataclasses.replace(
            base,
            iterations_per_chunk=base.iterations_per_chunk // factor,
            updates_per_iteration=base.updates_per_iteration * factor,
            eval_max_steps=eval_steps,
        )
    raise ValueError(
        f"a chunk of {base.iterations_per_chunk} iterations x {base.rollout_steps} rollout "
        f"steps cannot be split into decisions of {horizon} steps."
    )


def ppo_setup(b: Budget) -> tuple[TrainConfig, PPOConfig]:
    """PPO's training loop and config at the control horizon (1 step), same sim steps per chunk.

    The chunk's control decisions are grouped into the fewest PPO iterations whose rollout
    (num_envs × rollout_steps) reaches ``ppo_min_rollout``; the minibatch is the largest
    divisor of the rollout not above ``ppo.minibatch_size``.
    """
    control = scaled_train_config(b.pipeline.train, b.base_horizon, 1)
    per_iteration = control.num_envs * control.rollout_steps
    iterations = control.iterations_per_chunk
    group = next(
        (
            g
            for g in range(1, iterations + 1)
            if iterations % g == 0 and per_iteration * g >= b.ppo_min_rollout
        ),
        iterations,
    )
    rollout = per_iteration * group
    minibatch = max(d for d in range(1, b.ppo.minibatch_size + 1) if rollout % d == 0)
    train = dataclasses.replace(
        control,
        iterations_per_chunk=iterations // group,
        rollout_steps=control.rollout_steps * group,
    )
    return train, dataclasses.replace(b.ppo, minibatch_size=minibatch)


def method_train_config(b: Budget, method: Method) -> TrainConfig:
    """The training loop of ``method`` (equal simulation steps and updates per chunk)."""
    if method.algo == "ppo":
        return ppo_setup(b)[0]
    return scaled_train_config(b.pipeline.train, b.base_horizon, method_horizon(b, method))


def describe_budget(b: Budget) -> str:
    """The budget in words for the report."""
    t = b.pipeline.train
    ppo_train, ppo_cfg = ppo_setup(b)
    control = scaled_train_config(t, b.base_horizon, 1)
    return (
        f"{t.num_chunks} chunks of {b.sim_steps_per_chunk:,} simulation steps per seed "
        f"({t.num_envs} parallel envs), {t.num_chunks * b.sim_steps_per_chunk:,} simulation "
        f"steps per seed in all. T-step skill learners (T={b.base_horizon}): "
        f"{t.iterations_per_chunk} iterations × {t.rollout_steps} decision(s) per env × "
        f"{t.updates_per_iteration} SAC updates (batch {t.batch_size}) per chunk. Control-space "
        f"SAC takes {b.base_horizon}× the decisions at the same number of updates "
        f"({control.rollout_steps} decisions per env per iteration), so its update-to-data "
        f"ratio is {b.base_horizon}× lower; PPO collects {ppo_train.num_envs}×"
        f"{ppo_train.rollout_steps} decisions per iteration ({ppo_train.iterations_per_chunk} "
        f"per chunk; {ppo_cfg.num_epochs} epochs of minibatch {ppo_cfg.minibatch_size}). Other "
        f"skill lengths h scale the decisions by {b.base_horizon}/h at equal updates. "
        f"Evaluation during training: every {t.eval_every_chunks} chunk(s), {t.eval_episodes} "
        f"episodes per seed, at most {t.eval_max_steps * b.base_horizon} simulation steps each. "
        f"Priors: {b.pipeline.demo_episodes} {b.pipeline.expert}-expert episodes, "
        f"{b.pipeline.actor_pretrain.epochs} actor pretraining epochs, "
        f"{b.pipeline.critic_pretrain_updates} critic pretraining updates. Scenario "
        f"{b.pipeline.scenario}, environment overrides {b.pipeline.env_overrides()} (observation "
        f"{b.pipeline.env.observation}), SAC {b.pipeline.sac.architecture} "
        f"{list(b.pipeline.sac.hidden_sizes)}. Latent skills: a {b.base_horizon}-step "
        f"trajectory VAE ({b.latent.num_steps} updates) on {b.latent.num_trajectories:,} "
        "task-agnostic bicycle roll-outs for TaEc-RL (no simulator frames) and on the expert "
        f"demonstrations' windows for SPiRL, whose skill prior takes {b.latent.prior_steps} "
        f"updates and whose α holds KL(π ‖ prior) near {b.spirl_target_divergence:g} nats."
    )
