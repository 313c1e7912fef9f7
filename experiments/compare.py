"""The paper's experiments: baselines, ablations and the three-stage comparison.

``python -m experiments.compare --suite main|skill_length|priors --budget smoke|cpu|paper``

Suites (all on the same highway, observation and simulation-step budget, 3 seeds per method
trained together in one ``vmap``):

    main          PPO, SAC (control space), Constant-SAC (one control held T steps), ASAP-RL
    skill_length  ASAP-RL with T = 1, 5, 10, 20 (each with its own demonstrations and priors)
    priors        No Prior, BC only, Initiate Actor, KL + Initiate Actor, Initiate Actor + Critic

Budgets are equal in *simulation* steps: a skill decision is T steps, a control decision one,
so a method deciding every h steps takes T0/h times as many decisions as the T0-step skill
learner of the preset. The gradient updates per seed are kept equal too (a control-space
iteration collects T0/h decisions per env before its updates); see ``scaled_train_config``.

Every method writes into ``<out-dir>/<method>/`` (metrics, tensorboard, checkpoints and
``final.json``); the methods with expert priors share one set of pipeline artifacts in
``<out-dir>/priors/`` (``priors-T<h>/`` for other skill lengths). A rerun with ``--resume``
skips methods whose ``final.json`` exists and resumes interrupted ones from their checkpoints.
The suite ends with ``curves.png``, ``results.json`` and ``report.md`` (``experiments.report``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

import envs
from asap_jax.agents.ppo import PPOConfig, make_ppo
from asap_jax.agents.sac import make_sac
from asap_jax.files import FileValidationError
from asap_jax.skill_env import SkillEnv
from asap_jax.train import TrainConfig, evaluate, run
from envs import validation
from experiments import report
from experiments.pipeline import (
    Context,
    RunDirError,
    StageInterrupted,
    build_context,
    double_init,
    stage_actor,
    stage_critic,
    stage_demos,
    stage_recovery,
    to_jsonable,
    write_json,
)
from experiments.presets import PipelineConfig, preset

BUDGETS = ("smoke", "cpu", "paper")
# About half the CPU compile time for slower programs: for compile-bound smoke runs.
FAST_COMPILE = {"xla_backend_optimization_level": 0}
FINAL_METRICS = ("return", "success", "road_completion", "collision", "passed_cars")


@dataclasses.dataclass(frozen=True)
class Method:
    """One learner of a suite.

    Attributes:
        name: folder and key in ``results.json``.
        label: legend label (the paper's name).
        algo: ``"ppo"``, ``"sac"`` or ``"none"`` (BC: the pretrained actor, no RL).
        action: ``"control"`` (one [steer, accel] per 0.1 s step), ``"constant"`` (one control
            held for ``horizon`` steps) or ``"skill"`` (paper motion skills).
        horizon: simulation steps per decision; None means the budget's T (the preset's).
        init: ``"scratch"``, ``"actor"`` (pretrained actor, fresh critic), ``"actor_kl"``
            (pretrained actor and the same actor as frozen KL prior), ``"double"`` (actor and
            critic pretrained: ASAP-RL) or ``"bc"``.
    """

    name: str
    label: str
    algo: Literal["ppo", "sac", "none"]
    action: Literal["control", "constant", "skill"]
    horizon: int | None
    init: Literal["scratch", "actor", "actor_kl", "double", "bc"]

    @property
    def uses_priors(self) -> bool:
        return self.init != "scratch"


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("ppo", "PPO", "ppo", "control", 1, "scratch"),
        Method("sac", "SAC", "sac", "control", 1, "scratch"),
        Method("constant_sac", "Constant-SAC", "sac", "constant", None, "scratch"),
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
    "main": ("ppo", "sac", "constant_sac", "asap_rl"),
    "skill_length": ("asap_rl_t1", "asap_rl_t5", "asap_rl_t10", "asap_rl_t20"),
    "priors": ("no_prior", "bc", "init_actor", "kl_init_actor", "asap_rl"),
}
SUITE_TITLES = {
    "main": "ASAP-RL against control-space baselines (paper Fig. 5, highway)",
    "skill_length": "Influence of the skill length T (paper Fig. 7)",
    "priors": "Influence of the expert prior (paper Fig. 8)",
}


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
    """

    name: str
    pipeline: PipelineConfig
    ppo: PPOConfig
    ppo_min_rollout: int = 256

    def __post_init__(self):
        validation.check_choice("Budget", "name", self.name, BUDGETS)
        validation.check_type("Budget", "pipeline", self.pipeline, PipelineConfig)
        validation.check_type("Budget", "ppo", self.ppo, PPOConfig)
        validation.check_int("Budget", "ppo_min_rollout", self.ppo_min_rollout, lo=1)

    @property
    def base_horizon(self) -> int:
        return self.pipeline.horizon

    @property
    def sim_steps_per_chunk(self) -> int:
        """Simulation steps per seed and chunk, summed over the parallel envs."""
        t = self.pipeline.train
        return t.iterations_per_chunk * t.rollout_steps * t.num_envs * self.base_horizon


def budget(name: str) -> Budget:
    """The named comparison budget, derived from ``preset(name)``.

    ``smoke``: the smoke preset with 3 seeds (seconds per method, for tests).
    ``cpu``: the cpu preset (vector observation, 3-block road, 256×256 MLPs) with a shorter RL
    stage (8 chunks of 40k simulation steps per seed), evaluation every chunk, 64 expert
    episodes and 1000 critic pretraining updates, so a suite fits ~20 minutes on 2 CPU cores.
    ``paper``: the paper preset unchanged (BEV, paper networks, 50 chunks), for a GPU.
    """
    if name not in BUDGETS:
        raise ValueError(f"unknown budget {name!r}; choose one of {BUDGETS}.")
    base = preset(name)
    if name == "smoke":
        pipeline = base.replace(
            num_seeds=3,
            train=dataclasses.replace(base.train, num_chunks=2, checkpoint_every_chunks=1),
            eval_episodes=4,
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
    ppo = PPOConfig(architecture=pipeline.sac.architecture, hidden_sizes=pipeline.sac.hidden_sizes)
    return Budget(name=name, pipeline=pipeline, ppo=ppo)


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
        f"{b.pipeline.critic_pretrain_updates} critic pretraining updates. Environment "
        f"overrides {b.pipeline.env or '{}'} (observation "
        f"{b.pipeline.env.get('observation', 'vector')}), SAC {b.pipeline.sac.architecture} "
        f"{list(b.pipeline.sac.hidden_sizes)}."
    )


# ------------------------------------------------------------------------------------ running


@dataclasses.dataclass
class Priors:
    """The shared pipeline artifacts of one skill length.

    Attributes:
        ctx: the pipeline context (its skill env, env params and SAC are every skill-space
            method's at this length).
        train_env: ``ctx.train_env``, built once so that every method trains on the same object.
        actor, critic, target: pretrained actor, twin critics and their targets.
    """

    ctx: Context
    train_env: Any
    actor: Any
    critic: Any
    target: Any


def priors_dirname(b: Budget, horizon: int) -> str:
    return "priors" if horizon == b.base_horizon else f"priors-T{horizon}"


def build_priors(
    b: Budget, out_dir: Path, horizon: int, *, progress: bool, log: Callable[[str], None]
) -> Priors:
    """Stages 1–4 of the pipeline (cached on disk) for skill length ``horizon``."""
    cfg = b.pipeline.replace(horizon=horizon)
    ctx = build_context(
        cfg, out_dir / priors_dirname(b, horizon), resume=True, progress=progress, log=log
    )
    demos = stage_demos(ctx)
    data = stage_recovery(ctx, demos)
    actor = stage_actor(ctx, demos, data)
    critic, target = stage_critic(ctx, actor)
    return Priors(ctx, ctx.train_env, actor, critic, target)


def seeds_of(b: Budget) -> list[int]:
    """Training seeds, shared by every method (the pipeline's RL-stage seeds)."""
    return [b.pipeline.seed + 100 + i for i in range(b.pipeline.num_seeds)]


def eval_points(train: TrainConfig) -> list[int]:
    """Chunks after which ``asap_jax.train.run`` evaluates."""
    every = train.eval_every_chunks
    if not every:
        return []
    return [c for c in range(1, train.num_chunks + 1) if c % every == 0 or c == train.num_chunks]


def _stack(tree: Any, n: int) -> Any:
    return jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), tree)


@dataclasses.dataclass(frozen=True)
class Setting:
    """What one method trains and is evaluated on.

    Attributes:
        horizon: simulation steps per decision.
        train_env: the auto-resetting environment (control space or skill space).
        env_params: its parameters.
        agent: the learner (PPO or SAC); for BC, the skill SAC whose actor is pretrained.
        act: ``(params, obs, key, deterministic) -> actions`` used for evaluation.
        priors: the pipeline artifacts at this horizon, for methods that use them.
    """

    horizon: int
    train_env: Any
    env_params: Any
    agent: Any
    act: Callable
    priors: Priors | None


class Arena:
    """The environments, agents and evaluators of one suite, each built once.

    ``asap_jax.train.run`` reuses compiled programs for the same (config, env, params, agent)
    objects, so methods that differ only in their initial state (No Prior, Initiate Actor,
    ASAP-RL) compile their training chunk once; evaluators are cached the same way.
    """

    def __init__(
        self,
        b: Budget,
        out_dir: Path,
        *,
        progress: bool,
        log: Callable[[str], None],
        compiler_options: dict[str, Any] | None = None,
    ) -> None:
        self.budget, self.out_dir, self.progress, self.log = b, out_dir, progress, log
        self.compiler_options = compiler_options
        self.env, self.env_params = envs.make("highway", **b.pipeline.env)
        self._cache: dict[Any, Any] = {}

    def _get(self, key: Any, build: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = build()
        return self._cache[key]

    def priors(self, horizon: int) -> Priors:
        """The pipeline artifacts at ``horizon`` (built or loaded on first use)."""

        def build():
            self.log(
                f"priors for T={horizon} in {self.out_dir / priors_dirname(self.budget, horizon)}"
            )
            return build_priors(
                self.budget, self.out_dir, horizon, progress=self.progress, log=self.log
            )

        return self._get(("priors", horizon), build)

    def setting(self, method: Method) -> Setting:
        """Environment, agent and evaluation policy of ``method``."""
        b, env = self.budget, self.env
        horizon = method_horizon(b, method)
        obs = (tuple(env.observation_shape), env.observation_dtype)
        if method.action == "skill":
            p = self.priors(horizon)
            agent = p.ctx.sac
            if method.init == "actor_kl":
                kl = dataclasses.replace(b.pipeline.sac, prior_kl=True)
                agent = self._get(
                    ("kl", horizon), lambda: make_sac(kl, *obs, p.ctx.skill_env.action_size)
                )
            return Setting(horizon, p.train_env, p.ctx.env_params, agent, p.ctx.sac.act, p)
        if method.action == "constant":
            train_env = self._get(
                ("constant", horizon),
                lambda: envs.AutoResetWrapper(SkillEnv(env, "constant", horizon=horizon)),
            )
        else:
            train_env = self._get("control", lambda: envs.AutoResetWrapper(env))
        if method.algo == "ppo":
            agent = self._get("ppo", lambda: make_ppo(ppo_setup(b)[1], *obs, env.action_size))
        else:
            agent = self._get("sac", lambda: make_sac(b.pipeline.sac, *obs, env.action_size))
        return Setting(horizon, train_env, self.env_params, agent, agent.act, None)

    def evaluator(
        self, setting: Setting, num_episodes: int, max_steps: int
    ) -> Callable[[Any, jax.Array], dict[str, jax.Array]]:
        """``(stacked params, keys (S,)) -> per-seed results`` of ``asap_jax.train.evaluate``
        (deterministic policy; each env's first episode), jitted once per setting and size."""
        env, params, act = setting.train_env, setting.env_params, setting.act

        def one(policy_params, key):
            policy = lambda obs, k: act(policy_params, obs, k, True)
            return evaluate(env, params, policy, key, num_episodes, max_steps)

        return self._get(
            ("eval", id(env), id(act), num_episodes, max_steps),
            lambda: jax.jit(jax.vmap(one), compiler_options=self.compiler_options),
        )


def bc_records(
    arena: Arena, setting: Setting, train: TrainConfig, seeds: Sequence[int]
) -> list[dict[str, Any]]:
    """History-style records of the pretrained actor at the eval points of ``train``.

    The BC actor does not learn, so it is evaluated once per seed (``train.eval_episodes``
    episodes, as a learner's evaluation) and that result stands at every eval point: the flat
    line of the paper's Fig. 8. Its "seeds" differ only in the evaluation episodes.
    """
    per_chunk = train.iterations_per_chunk * train.rollout_steps * train.num_envs
    evaluate_all = arena.evaluator(setting, train.eval_episodes, train.eval_max_steps)
    keys = jnp.stack([jax.random.fold_in(jax.random.key(s), 0x5EED) for s in seeds])
    results = jax.device_get(evaluate_all(_stack(setting.priors.actor, len(seeds)), keys))
    evals = {f"eval/{k}": [float(x) for x in np.asarray(v)] for k, v in results.items()}
    return [
        {"chunk": c, "env_steps": c * per_chunk, "train/updates": 0.0, **evals}
        for c in eval_points(train)
    ]


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text()) if path.exists() else None


def run_method(b: Budget, method: Method, arena: Arena) -> dict[str, Any] | None:
    """Train (or resume) and evaluate one method; returns its ``final.json`` payload.

    Returns None when training was interrupted (a checkpoint is on disk; resume later).
    """
    log = arena.log
    method_dir = arena.out_dir / method.name
    final_path = method_dir / "final.json"
    if final_path.exists():
        log(f"{method.name}: finished earlier, {final_path} kept")
        return json.loads(final_path.read_text())
    method_dir.mkdir(parents=True, exist_ok=True)
    wall_path = method_dir / "wall_clock.json"
    wall = _read_json(wall_path) or {"train": 0.0, "evaluate": 0.0}
    cfg = b.pipeline
    train = method_train_config(b, method)
    seeds = seeds_of(b)
    setting = arena.setting(method)
    horizon, agent, p = setting.horizon, setting.agent, setting.priors

    log(f"{method.name}: {method.label}, {horizon} sim step(s) per decision")
    start = time.perf_counter()
    if method.algo == "none":
        records = bc_records(arena, setting, train, seeds)
        stacked = _stack(p.actor, len(seeds))
        interrupted = False
    else:
        key = jax.random.PRNGKey(cfg.seed + 5)
        init_state = {
            "scratch": lambda: None,
            "actor": lambda: agent.init_from(key, actor_params=p.actor),
            "actor_kl": lambda: agent.init_from(
                key, actor_params=p.actor, prior_actor_params=p.actor
            ),
            "double": lambda: double_init(p.ctx, p.actor, p.critic, p.target),
        }[method.init]()
        state, history = run(
            train,
            setting.train_env,
            setting.env_params,
            agent,
            seeds=seeds,
            run_dir=method_dir,
            resume=True,
            init_state=init_state,
            progress=arena.progress,
            compiler_options=arena.compiler_options,
        )
        records, interrupted = history.records, history.interrupted
        stacked = agent.policy_params(state.agent)
    wall["train"] += time.perf_counter() - start
    write_json(wall_path, wall)
    if interrupted:
        return None

    start = time.perf_counter()
    max_decisions = cfg.eval_max_decisions * b.base_horizon // horizon
    evaluate_all = arena.evaluator(setting, cfg.eval_episodes, max_decisions)
    # Episode seeds no training stage uses.
    keys = jax.random.split(jax.random.key(cfg.seed + 10_000), len(seeds))
    final = {
        k: [float(x) for x in np.asarray(v)]
        for k, v in jax.device_get(evaluate_all(stacked, keys)).items()
    }
    wall["evaluate"] += time.perf_counter() - start
    write_json(wall_path, wall)
    decisions = records[-1]["env_steps"] if records else 0
    updates = sum(float(np.atleast_1d(r.get("train/updates") or 0.0)[0]) for r in records)
    payload = {
        "method": method.name,
        "label": method.label,
        "horizon": horizon,
        "decisions_per_seed": int(decisions),
        "sim_steps_per_seed": int(decisions * horizon),
        "updates_per_seed": int(updates),
        "final_per_seed": {m: final["return_mean" if m == "return" else m] for m in FINAL_METRICS},
        "final_other": {k: v for k, v in final.items() if k not in FINAL_METRICS},
        "final_eval": {"episodes_per_seed": cfg.eval_episodes, "max_decisions": max_decisions},
        "wall_clock_s": wall,
        "train_config": to_jsonable(train),
        "records": records,
    }
    write_json(final_path, payload)
    log(
        f"{method.name}: final reward "
        + ", ".join(f"{x:.2f}" for x in payload["final_per_seed"]["return"])
        + f" ({wall['train'] + wall['evaluate']:.0f} s)"
    )
    return payload


# ------------------------------------------------------------------------------------ claims


def _stat(results: dict, method: str, metric: str) -> report.Stat:
    return report.Stat.of(results[method]["final_per_seed"][metric])


def _gap(results: dict, a: str, b: str, metric: str) -> str:
    sa, sb = _stat(results, a, metric), _stat(results, b, metric)
    la, lb = results[a]["label"], results[b]["label"]
    return f"{la} {sa.mean:.2f} ± {sa.std:.2f} vs {lb} {sb.mean:.2f} ± {sb.std:.2f}"


def _beats(results: dict, a: str, b: str, metric: str = "return") -> bool:
    direction = dict(m for stage in report.STAGES for m in stage)[metric]
    return report.clearly_better(_stat(results, a, metric), _stat(results, b, metric), direction)


def _early_drop(results: dict, method: str, reference: str) -> tuple[bool, str]:
    """Whether ``method``'s mean eval reward dips, in the first half of training, below the
    starting level ``reference`` (a fixed policy) by more than the reference's std."""

    def curve(name):
        rows = [r for r in results[name]["records"] if r.get("eval/return_mean") is not None]
        return [float(np.mean(r["eval/return_mean"])) for r in rows]

    ours, ref = curve(method), curve(reference)
    if not ours or not ref:
        return False, "no evaluation points"
    head = ours[: max(1, len(ours) // 2)]
    level, spread = float(np.mean(ref)), float(np.std(ref))
    low = min(head)
    return (
        low < level - spread,
        f"lowest early eval reward {low:.2f} vs BC {level:.2f} ± {spread:.2f}",
    )


def paper_claims(suite: str, results: dict, ranking: report.Ranking) -> list[dict[str, Any]]:
    """The paper's claims for ``suite``, checked against this run's final metrics."""
    n = len(results)
    out = []

    def claim(text: str, holds: bool, evidence: str) -> None:
        out.append({"claim": text, "holds": bool(holds), "evidence": evidence})

    def rank_text(m):
        return f"{results[m]['label']} rank {ranking.rank_of(m)} of {n}"

    at = ranking.first_round.eliminated_at
    if suite == "main":
        claim("ASAP-RL ranks first", ranking.rank_of("asap_rl") == 1, rank_text("asap_rl"))
        for base in ("ppo", "sac"):
            claim(
                f"{results[base]['label']} is clearly below ASAP-RL in reward (stage 1)",
                _beats(results, "asap_rl", base),
                _gap(results, "asap_rl", base, "return"),
            )
        claim(
            "Constant-SAC is close to ASAP-RL in reward but loses at stage 2 or 3",
            not _beats(results, "asap_rl", "constant_sac")
            and not _beats(results, "constant_sac", "asap_rl")
            and at["constant_sac"] in (2, 3),
            _gap(results, "asap_rl", "constant_sac", "return")
            + "; Constant-SAC "
            + (
                "not eliminated"
                if at["constant_sac"] is None
                else f"eliminated at stage {at['constant_sac']}"
            ),
        )
        claim(
            "Constant-SAC passes fewer cars than ASAP-RL",
            _beats(results, "asap_rl", "constant_sac", "passed_cars"),
            _gap(results, "asap_rl", "constant_sac", "passed_cars"),
        )
    elif suite == "skill_length":
        last = max(r for r, _ in ranking.order)
        claim("T=10 ranks first", ranking.rank_of("asap_rl_t10") == 1, rank_text("asap_rl_t10"))
        claim("T=1 performs worst", ranking.rank_of("asap_rl_t1") == last, rank_text("asap_rl_t1"))
        for t in ("asap_rl_t5", "asap_rl_t10"):
            claim(
                f"{results[t]['label']} is clearly above T=1 in reward",
                _beats(results, t, "asap_rl_t1"),
                _gap(results, t, "asap_rl_t1", "return"),
            )
        claim(
            "T=20 ranks below T=10",
            ranking.rank_of("asap_rl_t20") > ranking.rank_of("asap_rl_t10"),
            f"{rank_text('asap_rl_t20')}, {rank_text('asap_rl_t10')}",
        )
    elif suite == "priors":
        claim(
            "Initiate Actor + Critic (double initialisation) ranks first",
            ranking.rank_of("asap_rl") == 1,
            rank_text("asap_rl"),
        )
        for other in ("no_prior", "bc", "kl_init_actor"):
            claim(
                f"{results[other]['label']} is clearly below double initialisation in reward",
                _beats(results, "asap_rl", other),
                _gap(results, "asap_rl", other, "return"),
            )
        drop_actor, ev_actor = _early_drop(results, "init_actor", "bc")
        drop_double, ev_double = _early_drop(results, "asap_rl", "bc")
        claim(
            "Initiate Actor drops below the BC level early in RL, double initialisation does not",
            drop_actor and not drop_double,
            f"Initiate Actor: {ev_actor}; double init: {ev_double}",
        )
    return out


# ------------------------------------------------------------------------------------ suite


def machine_info() -> dict[str, Any]:
    """CPU model, core count and JAX build of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "python": platform.python_version(),
    }


class OutDirError(RuntimeError):
    """The output folder holds another comparison, or a finished one without --resume."""


def open_out_dir(out_dir: Path, suite: str, b: Budget, *, resume: bool) -> None:
    """Create ``out_dir`` or check that it holds this suite and budget."""
    path = out_dir / "compare.json"
    spec = {"suite": suite, "budget": b.name, "config": to_jsonable(b)}
    spec = json.loads(json.dumps(spec))
    if path.exists():
        saved = json.loads(path.read_text())
        if not resume:
            raise OutDirError(
                f"{out_dir} already holds a comparison; pass --resume to continue it or choose "
                "another --out-dir."
            )
        if saved != spec:
            raise OutDirError(
                f"{out_dir} holds the comparison {saved['suite']}/{saved['budget']} with other "
                "settings; use another --out-dir."
            )
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(path, spec)


def run_suite(
    suite: str,
    b: Budget,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    methods: Sequence[Method] | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    commands: Sequence[str] = (),
    analysis: str | None = None,
    compiler_options: dict[str, Any] | None = None,
) -> dict[str, Any] | None:
    """Run every method of ``suite`` (or ``methods``) and write plots, results and report.

    Args:
        suite: suite name (report title and the paper claims checked).
        b: the budget.
        out_dir: output folder.
        resume: continue the comparison in ``out_dir``.
        methods: run these instead of the suite's methods (no paper claims are checked).
        progress: progress bars.
        log: where progress lines go.
        commands: command lines recorded in the report.
        analysis: markdown for the report's "Analysis" section.
        compiler_options: XLA options of the RL stages and evaluators (the smoke budget uses
            ``FAST_COMPILE``: its runs are compile-bound).

    Returns:
        The ``results.json`` payload, or None if a method was interrupted.
    """
    out_dir = Path(out_dir)
    chosen = list(methods) if methods is not None else suite_methods(suite)
    open_out_dir(out_dir, suite, b, resume=resume)
    suite_start = time.perf_counter()
    arena = Arena(b, out_dir, progress=progress, log=log, compiler_options=compiler_options)
    results = {}
    # The load average shows whether other jobs shared the cores (wall clocks then overstate
    # the budget's cost); sampled after each method this session trains.
    loads = []
    for method in chosen:
        trained = not (out_dir / method.name / "final.json").exists()
        payload = run_method(b, method, arena)
        if payload is None:
            log(f"{method.name} interrupted; rerun with --resume to continue.")
            return None
        results[method.name] = payload
        if trained:
            loads.append(os.getloadavg()[0])

    shared = {}
    for h in sorted({method_horizon(b, m) for m in chosen if m.uses_priors}):
        timings = _read_json(out_dir / priors_dirname(b, h) / "timings.json")
        if timings:
            shared[priors_dirname(b, h)] = timings
    per_seed = {m: r["final_per_seed"] for m, r in results.items()}
    ranking = report.rank(per_seed)
    report.plot_suite(
        {m: r["records"] for m, r in results.items()},
        out_dir / "curves.png",
        horizon={m: r["horizon"] for m, r in results.items()},
        labels={m: r["label"] for m, r in results.items()},
        eliminated_at=ranking.first_round.eliminated_at,
        title=f"{SUITE_TITLES.get(suite, suite)}: {b.name} budget, mean ± std over seeds",
    )
    previous = _read_json(out_dir / "results.json") or {}
    # A resumed suite adds this session's time to the earlier sessions' (methods it skips
    # cost nothing now).
    elapsed = time.perf_counter() - suite_start
    suite_wall = sum(
        r["wall_clock_s"]["train"] + r["wall_clock_s"]["evaluate"] for r in results.values()
    ) + sum(sum(t.values()) for t in shared.values())
    payload = {
        "title": SUITE_TITLES.get(suite, suite),
        "suite": suite,
        "figure": "curves.png",
        "budget": {
            "name": b.name,
            "num_seeds": b.pipeline.num_seeds,
            "final_eval_episodes": b.pipeline.eval_episodes,
            "sim_steps_per_seed": b.pipeline.train.num_chunks * b.sim_steps_per_chunk,
            "description": describe_budget(b),
        },
        "machine": machine_info(),
        "commands": list(dict.fromkeys([*previous.get("commands", []), *commands])),
        "suite_wall_clock_s": suite_wall,
        "session_wall_clock_s": elapsed,
        "max_load_average_1min": max(
            [*loads, previous.get("max_load_average_1min") or 0.0], default=None
        )
        or None,
        "shared_wall_clock_s": shared,
        "ranking": [{"rank": r, "method": m} for r, m in ranking.order],
        "eliminated_at": ranking.first_round.eliminated_at,
        "claims": paper_claims(suite, results, ranking) if methods is None else [],
        "methods": {
            m: {k: v for k, v in r.items() if k not in ("records", "train_config")}
            | {"records": [_eval_record(x) for x in r["records"]]}
            for m, r in results.items()
        },
    }
    write_json(out_dir / "results.json", payload)
    (out_dir / "report.md").write_text(report.render_report(payload, analysis))
    log(f"report: {out_dir / 'report.md'}")
    return payload


def _eval_record(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k in ("chunk", "env_steps") or k.startswith("eval/")}


# ------------------------------------------------------------------------------------ CLI


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.compare",
        description=__doc__.split("\n\n")[0],
        epilog="Suites: " + "; ".join(f"{s}: {', '.join(m)}" for s, m in SUITES.items()),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--suite",
        required=True,
        choices=tuple(SUITES),
        help="main: PPO, SAC, Constant-SAC, ASAP-RL; skill_length: ASAP-RL with T = 1, 5, 10, "
        "20; priors: No Prior, BC only, Initiate Actor, KL + Initiate Actor, ASAP-RL",
    )
    p.add_argument(
        "--budget",
        required=True,
        choices=BUDGETS,
        help="smoke: ~2 min per suite (tests); cpu: ~20 min per suite on 2 CPU cores "
        "(vector observation); paper: the paper preset (BEV, paper networks), for a GPU",
    )
    p.add_argument(
        "--out-dir",
        default=None,
        help="output folder: one subfolder per method, shared priors, curves.png, "
        "results.json, report.md (default: runs/compare-<suite>-<budget>)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the comparison in --out-dir: finished methods are skipped, "
        "interrupted ones resume from their checkpoints, the report is rewritten",
    )
    p.add_argument(
        "--analysis",
        default=None,
        help="markdown file whose text becomes the report's 'Analysis' section",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out_dir = Path(args.out_dir or f"runs/compare-{args.suite}-{args.budget}")
    analysis = None
    if args.analysis is not None:
        try:
            analysis = Path(args.analysis).read_text()
        except OSError as err:
            print(f"error: cannot read --analysis: {err}", file=sys.stderr)
            return 2
    command = "python -m experiments.compare " + shlex.join(sys.argv[1:] if argv is None else argv)
    b = budget(args.budget)
    print(
        f"asap-jax compare: suite {args.suite}, budget {args.budget} on "
        f"{jax.default_backend()}, out dir {out_dir}"
    )
    try:
        payload = run_suite(
            args.suite,
            b,
            out_dir,
            resume=args.resume,
            progress=not args.no_progress,
            commands=[command],
            analysis=analysis,
            compiler_options=FAST_COMPILE if args.budget == "smoke" else None,
        )
    except OutDirError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (RunDirError, FileValidationError, MemoryError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        # A prior stage (e.g. critic pretraining) stopped: its checkpoint is saved, its
        # artifact not written.
        if isinstance(err, StageInterrupted):
            print(err, file=sys.stderr)
        else:
            print(
                "interrupted; finished methods and stages are kept; rerun with --resume to "
                "continue",
                file=sys.stderr,
            )
        return 130
    if payload is None:
        return 130
    print(
        "ranking: "
        + ", ".join(
            f"{r['rank']}. {payload['methods'][r['method']]['label']}" for r in payload["ranking"]
        )
    )
    print(f"suite wall clock {payload['suite_wall_clock_s']:.0f} s; report in {out_dir}/report.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
