"""Evaluate a trained ASAP-RL agent on fresh seeds: ``python -m experiments.evaluate --run DIR``.

Reads the run's ``config.json``, loads the actors of its final SAC stage (by default from the
newest checkpoint that loads; ``--source final`` takes the stage's final artifact, ``--policy``
an exported policy directory), runs ``--episodes`` held-out episodes per seed with the
deterministic policy (tanh of the mean) and prints the five metrics. ``--out`` writes them as
JSON, ``--gif`` draws one episode, ``--collisions`` writes where each collision happened,
``--profile`` where along the route the agent is slow against the run's demonstrations
(``experiments.profile``), and ``--export`` writes each seed's actor as a policy directory
(``asap_jax.policy.load_policy`` rebuilds it from disk alone). Only the actor is built and
read: no trainer, critic, optimiser or replay state.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any, Literal

import jax
import numpy as np
import tyro

from asap_jax import acting
from asap_jax import checkpoint as ckpt
from asap_jax.agents.sac import make_sac
from asap_jax.files import FileValidationError, fill_added_settings, read_json
from asap_jax.io import write_json_atomic
from asap_jax.policy import Policy, actor_template, load_policy, make_policy, save_policy
from asap_jax.skill_env import SkillEnv
from asap_jax.training import TrainConfig
from experiments.collisions import collision_records, summarise_collisions
from experiments.presets import PRESETS, SCENARIOS, PipelineConfig, preset
from experiments.summary import SUMMARY_METRICS, record_episode, summarise

# The final actors of a stage (``experiments.stages.stage_rl``): an orbax parameter directory
# (``asap_jax.checkpoint.save_params``).
FINAL_ARTIFACT = "final_params"


@dataclasses.dataclass(frozen=True)
class EvaluateArgs:
    """Evaluate a trained ASAP-RL agent on fresh seeds.

    Attributes:
        run: run directory of experiments.highway, .roundabout or .intersection (holds
            config.json).
        stage: training stage folder to evaluate.
        source: where the stage's actors come from: "checkpoint" (its newest checkpoint that
            loads) or "final" (the artifact of the finished stage).
        policy: evaluate this exported policy directory instead of the stage's actors.
        episodes: episodes per seed.
        seed: evaluation seed (fresh episodes).
        out: write the results as JSON here.
        gif: draw one episode into this GIF.
        export: write each evaluated actor as a policy directory ``<export>/seed_<i>``.
        collisions: write every collision's scene (``experiments.collisions``: the ego's speed,
            the step of its last skill, the nearest vehicle in its frame) as JSON here, and
            print their counts.
        profile: write the first seed's speed profile along the route (decisions per episode,
            mean speed and share of decisions started below 1 m/s, in 10 bins of road
            completion) beside the expert's from the run's ``demos.npz``, as JSON here, and
            print both.
    """

    run: Path
    stage: str = "asap_rl"
    source: Literal["checkpoint", "final"] = "checkpoint"
    policy: Path | None = None
    episodes: int = 100
    seed: int = 12345
    out: Path | None = None
    gif: Path | None = None
    export: Path | None = None
    collisions: Path | None = None
    profile: Path | None = None

    def __post_init__(self):
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise ValueError(f"--episodes must be an integer >= 1, got {self.episodes}.")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**31:
            raise ValueError(f"--seed must be an integer in [0, 2**31 - 1], got {self.seed}.")


def _rebuild(current: Any, value: Any) -> Any:
    """``value`` as read from JSON, rebuilt like ``current`` (nested dataclasses, tuples)."""
    if dataclasses.is_dataclass(current) and isinstance(value, dict):
        return type(current)(
            **{k: _rebuild(getattr(current, k, None), v) for k, v in value.items()}
        )
    if isinstance(value, list):
        return tuple(_rebuild(None, v) for v in value)
    return value


def load_config(run_dir: Path) -> PipelineConfig:
    """The pipeline configuration a run was made with (its ``config.json``); a junction setting
    added since the run was made takes the value the run had in effect.

    Raises:
        FileNotFoundError: ``run_dir`` has no ``config.json``.
        FileValidationError: it names no known preset.
        TypeError, ValueError: its settings do not build a ``PipelineConfig``.
    """
    path = run_dir / "config.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{run_dir} has no config.json: is it a run of experiments.highway, "
            ".roundabout or .intersection?"
        )
    saved = fill_added_settings(read_json(path, dict))
    if saved.get("preset") not in PRESETS:
        raise FileValidationError(f"{path} names no known preset ({saved.get('preset')!r}).")
    env = saved.get("env")
    scenario = env.get("scenario", "highway") if isinstance(env, dict) else "highway"
    if scenario not in SCENARIOS:
        raise FileValidationError(f"{path} names no known scenario ({scenario!r}).")
    base = preset(saved["preset"], scenario)
    changes = {}
    for f in dataclasses.fields(base):
        current = getattr(base, f.name)
        if f.name == "expert_train" and isinstance(saved.get(f.name), dict):
            current = TrainConfig()  # None in the preset
        changes[f.name] = _rebuild(current, saved[f.name]) if f.name in saved else current
    return base.replace(**changes)


def load_policies(args: EvaluateArgs, cfg: PipelineConfig, sac: Any) -> tuple[list[Policy], str]:
    """The policies to evaluate (one per seed, or the exported one) and where they came from.

    Raises:
        FileNotFoundError: the stage has no checkpoint or final artifact.
        FileValidationError: what is there does not load or does not fit this run's agent.
    """
    if args.policy is not None:
        policy = load_policy(args.policy)
        if (policy.obs_spec.shape, policy.obs_spec.dtype, policy.action_size) != (
            sac.obs_shape,
            np.dtype(sac.obs_dtype),
            sac.action_size,
        ):
            raise FileValidationError(
                f"{args.policy} acts on observations {policy.obs_spec} with "
                f"{policy.action_size} actions; the run's environment gives {sac.obs_shape} "
                f"{np.dtype(sac.obs_dtype)} and takes {sac.action_size}."
            )
        return [policy], str(args.policy)
    stage_dir = args.run / args.stage
    template = actor_template(sac, cfg.num_seeds)
    what = f"{args.stage} actor networks"
    if args.source == "checkpoint":
        if ckpt.latest_checkpoint(stage_dir / "checkpoints") is None:
            raise FileNotFoundError(f"{stage_dir} holds no checkpoint to evaluate.")
        # The newest checkpoint that loads (a corrupt newest one is reported and skipped).
        actors, _, path, _ = ckpt.restore_latest(
            stage_dir / "checkpoints", template, part=("agent", "actor_params")
        )
    else:
        path = stage_dir / FINAL_ARTIFACT
        if not path.exists():
            raise FileNotFoundError(f"{stage_dir} holds no final actors ({FINAL_ARTIFACT}/).")
        actors = ckpt.load_params(path, template, what=what)
    policies = [
        make_policy(sac, jax.tree.map(lambda x, s=s: np.asarray(x)[s], actors), {"seed": s})
        for s in range(cfg.num_seeds)
    ]
    return policies, str(path.relative_to(args.run))


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(
        EvaluateArgs, args=argv, prog="python -m experiments.evaluate", description=__doc__
    )
    try:
        return _evaluate(args)
    except KeyboardInterrupt:
        print(
            "interrupted: the outputs written so far are complete (each file is written "
            "atomically), the others were not written; rerun the command to make them",
            file=sys.stderr,
        )
        return 130


def _evaluate(args: EvaluateArgs) -> int:
    """``main`` after the command line is read."""
    try:
        cfg = load_config(args.run)
        env, env_params = cfg.make_env()
        skill_env = SkillEnv(env, skill=cfg.skill, horizon=cfg.horizon)
        sac = make_sac(
            cfg.sac, tuple(env.observation_shape), env.observation_dtype, skill_env.action_size
        )
        policies, source = load_policies(args, cfg, sac)
    except (FileNotFoundError, ValueError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    evaluator = acting.make_evaluator(
        skill_env,
        env_params,
        lambda params, obs, key: policies[0].apply(params, obs, key, True),
        args.episodes,
        cfg.eval_max_decisions,
        final_states=args.collisions is not None,
    )
    per_seed = [
        evaluator(policy.params, jax.random.fold_in(jax.random.PRNGKey(args.seed), s))
        for s, policy in enumerate(policies)
    ]
    records = [
        record
        for s, per_episode in enumerate(per_seed)
        if args.collisions is not None
        for record in collision_records(
            per_episode.pop("final_state"), per_episode, cfg.horizon, seed=s
        )
    ]
    summary = summarise(per_seed)
    summary.update(
        run=str(args.run), source=source, episodes_per_seed=args.episodes, seed=args.seed
    )
    for name in SUMMARY_METRICS:
        m = summary["metrics"][name]
        print(f"{name:>24}: {m['mean']:8.3f} ± {m['std']:.3f} (std. error {m['sem']:.3f})")
    if args.out:
        write_json_atomic(args.out, summary)
    if args.collisions is not None:
        counts = summarise_collisions(records, args.episodes * len(policies), cfg.horizon)
        write_json_atomic(args.collisions, {"summary": counts, "collisions": records})
        print(
            f"collisions: {counts['collisions']} of {counts['episodes']} episodes "
            f"({counts['crashes']} crashes, {counts['out_of_road']} off the road); nearest "
            f"vehicle at a crash ahead {counts['crash_other_ahead']}, behind "
            f"{counts['crash_other_behind']}, beside {counts['crash_other_beside']}; crashes "
            f"per step of the last skill {counts['crash_step_in_skill']} -> {args.collisions}"
        )
    if args.profile:
        write_profile(args, cfg, skill_env, env_params, policies[0])
    if args.export:
        for s, policy in enumerate(policies):
            save_policy(
                args.export / f"seed_{s}",
                policy.params,
                policy.config,
                policy.obs_spec,
                policy.action_size,
                {"run": str(args.run), "source": source, "seed": s},
            )
    if args.gif:
        from envs.render import write_episode_gif

        frames = record_episode(
            skill_env,
            env_params,
            lambda obs, key: policies[0].act(obs, key, True),
            jax.random.PRNGKey(args.seed + 1),
            cfg.eval_max_decisions,
        )
        write_episode_gif(frames, args.gif, fps=4)
    return 0


def write_profile(
    args: EvaluateArgs, cfg: PipelineConfig, skill_env: SkillEnv, env_params: Any, policy: Policy
) -> None:
    """``--profile``: the policy's speed profile and the demonstrations', printed and saved."""
    from asap_jax import demos as demos_lib
    from experiments import profile

    decisions = profile.agent_decisions(
        skill_env,
        env_params,
        lambda obs, key: policy.apply(policy.params, obs, key, True),
        jax.random.PRNGKey(args.seed),
        args.episodes,
        cfg.eval_max_decisions,
    )
    agent = profile.speed_profile(decisions)
    expert, source = None, args.run / "demos.npz"
    template = skill_env.env.reset_state(jax.random.PRNGKey(0), env_params)
    try:
        demos = demos_lib.load(source, template)
    except FileValidationError as err:  # missing, corrupt or another environment's
        print(f"profile: {err} The agent's profile only.", file=sys.stderr)
    else:
        expert = profile.speed_profile(profile.demo_decisions(skill_env.env, demos))
    print(profile.format_profiles(agent, expert))
    write_json_atomic(
        args.profile,
        {
            "run": str(args.run),
            "episodes": args.episodes,
            "seed": args.seed,
            "slow_mps": profile.SLOW_MPS,
            "agent": agent,
            "expert": expert,
            "expert_source": str(source) if expert is not None else None,
        },
    )


if __name__ == "__main__":
    sys.exit(main())
