"""Training and evaluating one method of a suite: shared priors, environments and agents.

The methods with expert priors share one set of pipeline artifacts (stages 1–4 of
``experiments.pipeline``) per skill length, in ``<out-dir>/priors/`` (``priors-T<h>/`` for other
skill lengths). Every method writes into ``<out-dir>/<method>/`` (metrics, tensorboard,
checkpoints and ``final.json``); ``run_method`` skips a method whose ``final.json`` exists and
resumes an interrupted one from its checkpoints. The latent skills of TaEc-RL and SPiRL are
cached in ``<out-dir>/latent-taec/`` and ``<out-dir>/latent-spirl/``
(``experiments.latent_skills.latent_stage``); SPiRL's come from the shared demonstrations.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs
from asap_jax import acting
from asap_jax.agents.ppo import make_ppo
from asap_jax.agents.sac import SAC, make_sac
from asap_jax.io import to_jsonable, write_json_atomic
from asap_jax.latent import LatentSkillEnv
from asap_jax.skill_env import SkillEnv
from asap_jax.training import CompactReplay, Programs, TrainConfig, compile_run, run
from asap_jax.training.runner import EVAL_KEY_SALT
from experiments import report
from experiments.latent_skills import LatentSkills, latent_stage
from experiments.pipeline import build_context
from experiments.stages import (
    Context,
    double_init,
    rl_seeds,
    scene_replay,
    stage_actor,
    stage_critic,
    stage_demos,
    stage_recovery,
)
from experiments.suites import Budget, Method, method_horizon, method_train_config, ppo_setup

# The ranked metrics of the paper's three stages, in `asap_jax.acting`'s names.
FINAL_METRICS = report.METRICS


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


def latent_dirname(kind: str) -> str:
    return f"latent-{kind}"


def build_priors(ctx: Context) -> Priors:
    """Stages 1–4 of the pipeline (cached on disk) in the context of one skill length."""
    demos = stage_demos(ctx)
    data = stage_recovery(ctx, demos)
    actor = stage_actor(ctx, demos, data)
    critic, target = stage_critic(ctx, actor)
    return Priors(ctx, ctx.train_env, actor, critic, target)


def seeds_of(b: Budget) -> list[int]:
    """Training seeds, shared by every method (the pipeline's RL-stage seeds)."""
    return rl_seeds(b.pipeline)


def eval_points(train: TrainConfig) -> list[int]:
    """Chunks after which ``asap_jax.training.run`` evaluates."""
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
        latent: the latent skills of a latent-skill method.
    """

    horizon: int
    train_env: Any
    env_params: Any
    agent: Any
    act: Callable
    priors: Priors | None
    latent: LatentSkills | None = None


class Arena:
    """The environments, agents, training programs and evaluators of one suite, each built once.

    Methods that differ only in their initial state (No Prior, Initiate Actor, ASAP-RL) share
    one setting and one training config, so they share the `Programs` of `programs()` and
    compile their training chunk once; evaluators are held the same way. The arena builds and
    holds every object it keys by, so the keys stay valid for its lifetime.
    """

    def __init__(
        self,
        b: Budget,
        out_dir: Path,
        *,
        progress: bool,
        log: Callable[[str], None],
        compiler_options: dict[str, Any] | None = None,
        devices: int | None = None,
    ) -> None:
        self.budget, self.out_dir, self.progress, self.log = b, out_dir, progress, log
        self.compiler_options = compiler_options
        self.devices = devices
        self.env, self.env_params = b.pipeline.make_env()
        self._cache: dict[Any, Any] = {}

    def _get(self, key: Any, build: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = build()
        return self._cache[key]

    def context(self, horizon: int) -> Context:
        """The pipeline context of the shared artifacts at ``horizon`` (opened once)."""

        def build():
            run_dir = self.out_dir / priors_dirname(self.budget, horizon)
            self.log(f"priors for T={horizon} in {run_dir}")
            cfg = self.budget.pipeline.replace(horizon=horizon)
            return build_context(
                cfg,
                run_dir,
                resume=True,
                progress=self.progress,
                log=self.log,
                devices=self.devices,
            )

        return self._get(("context", horizon), build)

    def priors(self, horizon: int) -> Priors:
        """The pipeline artifacts at ``horizon`` (built or loaded on first use)."""
        return self._get(("priors", horizon), lambda: build_priors(self.context(horizon)))

    def latent(self, kind: str) -> LatentSkills:
        """TaEc-RL's (``"taec"``) or SPiRL's (``"spirl"``) latent skills, trained or loaded
        on first use; SPiRL's from the demonstrations of the shared priors at T."""
        b = self.budget
        sac = b.pipeline.sac

        def build():
            return latent_stage(
                self.out_dir / latent_dirname(kind),
                kind,
                b.latent,
                self.env,
                self.env_params,
                jax.random.PRNGKey(b.pipeline.seed + 20 + ("taec", "spirl").index(kind)),
                demos=lambda: stage_demos(self.context(b.base_horizon)),
                prior_network=(sac.architecture, tuple(sac.hidden_sizes)),
                log=self.log,
            )

        return self._get(("latent", kind), build)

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
        if method.action == "latent":
            skills = self.latent(method.latent)
            train_env = self._get(
                ("latent_env", method.latent),
                lambda: envs.AutoResetWrapper(LatentSkillEnv(env, skills.vae)),
            )
            sac_config = b.pipeline.sac
            if method.init == "skill_prior":
                # SPiRL: log π becomes the log-ratio to p(z|s), and the α loss
                # −log α (KL − δ) holds the divergence near δ (SAC's with H_target = −δ).
                sac_config = dataclasses.replace(
                    sac_config, prior_kl=True, target_entropy=-b.spirl_target_divergence
                )
            agent = self._get(
                ("latent_sac", method.latent),
                lambda: make_sac(sac_config, *obs, train_env.action_size),
            )
            return Setting(horizon, train_env, self.env_params, agent, agent.act, None, skills)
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

    def programs(self, setting: Setting, train: TrainConfig, num_seeds: int) -> Programs:
        """The compiled training programs of ``setting`` under ``train`` for ``num_seeds``
        vmapped seeds (built on first use, then shared by every method with the same ones)."""
        return self._get(
            ("programs", id(setting.train_env), id(setting.agent), train, num_seeds),
            lambda: compile_run(
                train,
                setting.train_env,
                setting.env_params,
                setting.agent,
                num_seeds=num_seeds,
                compact=self.compact(setting),
                compiler_options=self.compiler_options,
                devices=self.devices,
            ),
        )

    def compact(self, setting: Setting) -> CompactReplay | None:
        """The scene replay of ``setting``'s SAC when the budget stores scenes (PPO keeps no
        replay), one object per training env."""
        if not self.budget.pipeline.stores_scenes or not isinstance(setting.agent, SAC):
            return None
        env = setting.train_env
        return self._get(("compact", id(env)), lambda: scene_replay(self.env, self.env_params, env))

    def evaluator(
        self, setting: Setting, num_episodes: int, max_steps: int
    ) -> Callable[[Any, jax.Array], dict[str, jax.Array]]:
        """``(stacked params, keys (S,)) -> per-seed means`` of `asap_jax.acting.evaluate`
        (deterministic policy; each env's first episode; `acting.summarise_episodes` names),
        jitted once per setting and size."""
        env, params, act = setting.train_env, setting.env_params, setting.act

        def one(policy_params, key):
            policy = lambda obs, k: act(policy_params, obs, k, True)
            per_episode = acting.evaluate(env, params, policy, key, num_episodes, max_steps)
            return acting.summarise_episodes(per_episode)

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
    keys = jnp.stack([jax.random.fold_in(jax.random.key(s), EVAL_KEY_SALT) for s in seeds])
    results = jax.device_get(evaluate_all(_stack(setting.priors.actor, len(seeds)), keys))
    evals = {f"eval/{k}": [float(x) for x in np.asarray(v)] for k, v in results.items()}
    return [
        {"chunk": c, "env_steps": c * per_chunk, "train/updates": 0.0, **evals}
        for c in eval_points(train)
    ]


def read_json_if_exists(path: Path) -> Any:
    """The JSON in ``path``, or None if there is no such file."""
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
    wall = read_json_if_exists(wall_path) or {"train": 0.0, "evaluate": 0.0}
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
            "skill_prior": lambda: agent.init_from(
                key, actor_params=setting.latent.prior, prior_actor_params=setting.latent.prior
            ),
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
            programs=arena.programs(setting, train, len(seeds)),
        )
        records, interrupted = history.records, history.interrupted
        stacked = agent.policy_params(state.agent)
    wall["train"] += time.perf_counter() - start
    write_json_atomic(wall_path, wall)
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
    write_json_atomic(wall_path, wall)
    decisions = records[-1]["env_steps"] if records else 0
    updates = sum(float(np.atleast_1d(r.get("train/updates") or 0.0)[0]) for r in records)
    payload = {
        "method": method.name,
        "label": method.label,
        "horizon": horizon,
        "decisions_per_seed": int(decisions),
        "sim_steps_per_seed": int(decisions * horizon),
        "updates_per_seed": int(updates),
        "final_per_seed": {m: final[m] for m in FINAL_METRICS},
        "final_other": {k: v for k, v in final.items() if k not in FINAL_METRICS},
        "final_eval": {"episodes_per_seed": cfg.eval_episodes, "max_decisions": max_decisions},
        "wall_clock_s": wall,
        "train_config": to_jsonable(train),
        "records": records,
    }
    write_json_atomic(final_path, payload)
    log(
        f"{method.name}: final reward "
        + ", ".join(f"{x:.2f}" for x in payload["final_per_seed"]["return"])
        + f" ({wall['train'] + wall['evaluate']:.0f} s)"
    )
    return payload
