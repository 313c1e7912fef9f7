"""Stage 6 of the pipeline: held-out evaluation, ``summary.json``, learning curves and GIFs.

The evaluation is `asap_jax.acting.evaluate` on the non-resetting skill env with the
deterministic actor; ``summary.json`` reports its per-episode names (`SUMMARY_METRICS`) as mean
and std over all episodes of all seeds and as per-seed means.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from asap_jax import acting
from asap_jax.files import FileValidationError, fingerprint, read_json
from asap_jax.io import to_jsonable, write_json_atomic
from asap_jax.skill_env import SkillEnv
from envs.highway.env import METRIC_NAMES
from experiments import report
from experiments.stages import Context, policy, timed


def evaluator_of(ctx: Context) -> Callable[[Any, jax.Array], dict[str, np.ndarray]]:
    """The held-out evaluator of the pipeline's deterministic actor: ``(actor_params, key) ->
    per-episode host arrays`` of `asap_jax.acting.evaluate` on the (non-resetting) skill env,
    ``eval_episodes`` episodes of at most ``eval_max_decisions`` skills, compiled once."""
    cfg = ctx.config
    return acting.make_evaluator(
        ctx.skill_env,
        ctx.env_params,
        lambda params, obs, key: ctx.sac.act(params, obs, key, True),
        cfg.eval_episodes,
        cfg.eval_max_decisions,
    )


def record_episode(
    skill_env: SkillEnv, env_params: Any, policy_fn: Callable, key: jax.Array, max_decisions: int
) -> list[np.ndarray]:
    """RGB frames of one episode, one per skill, with the planned skill drawn (paper Fig. 6)."""

    @jax.jit
    def rollout(key):
        reset_key, run_key = jax.random.split(key)
        obs, state = skill_env.reset(reset_key, env_params)

        def body(carry, k):
            obs, state = carry
            act_key, step_key = jax.random.split(k)
            action = policy_fn(obs[None], act_key)[0]
            plan, _ = skill_env.plan(state, action)
            nxt_obs, nxt, *_ = skill_env.step(step_key, state, action, env_params)
            return (nxt_obs, nxt), (state, plan)

        _, (states, plans) = jax.lax.scan(
            body, (obs, state), jax.random.split(run_key, max_decisions)
        )
        return states, plans

    states, plans = rollout(key)
    draw = jax.jit(lambda s, p: skill_env.render_rgb(s, trajectory=p))
    frames = []
    done = np.asarray(states.done)
    for i in range(max_decisions):
        scene = jax.tree_util.tree_map(lambda x, i=i: x[i], states)
        frames.append(np.asarray(draw(scene, plans[i])))
        if done[i]:
            break
    return frames


def stage_evaluate(
    ctx: Context, actor_params: Any, records: list[dict] | None, name: str = "asap_rl"
) -> dict:
    """Stage 6: held-out evaluation, summary.json, learning curves and a GIF (cached)."""
    cfg = ctx.config
    summary_path = ctx.run_dir / "summary.json"
    ctx.enter("evaluation")
    config_fp = fingerprint(to_jsonable(cfg))
    if summary_path.exists():
        summary = read_json(summary_path, dict)
        if "metrics" not in summary:
            raise FileValidationError(
                f"{summary_path} holds no metrics: it is not a summary of this pipeline; "
                "delete it to evaluate again."
            )
        if summary.get("config_fingerprint") != config_fp:
            older = "config_fingerprint" not in summary
            raise FileValidationError(
                f"{summary_path} was "
                + ("written by an older version of asap-jax" if older else "made by another run")
                + f" (configuration fingerprint {summary.get('config_fingerprint')!r}, this run "
                f"{config_fp!r}); delete it to evaluate again."
            )
        ctx.log("[6/6] evaluation: cached summary.json")
        return summary
    per_seed = []
    key = jax.random.PRNGKey(cfg.seed + 10_000)  # seeds no training stage uses

    evaluator = evaluator_of(ctx)

    def evaluate_all():
        for s in range(cfg.num_seeds):
            params = jax.tree_util.tree_map(lambda x, s=s: x[s], actor_params)
            per_seed.append(evaluator(params, jax.random.fold_in(key, s)))

    timed(ctx, "evaluate", evaluate_all)
    summary = summarise(per_seed)
    summary.update(
        scenario=cfg.scenario,
        preset=cfg.preset,
        method=name,
        config_fingerprint=config_fp,
        eval_episodes_per_seed=cfg.eval_episodes,
        num_seeds=cfg.num_seeds,
        wall_clock_s={**ctx.timings, "total": sum(ctx.timings.values())},
    )
    for extra in ("recovery_stats.json",):
        p = ctx.run_dir / extra
        if p.exists():
            summary[extra.removesuffix(".json")] = read_json(p, dict)
    if records:
        report.plot_suite(
            {name: records}, ctx.run_dir / "learning_curves.png", horizon={name: cfg.horizon}
        )
    for g in range(cfg.gif_episodes):
        params = jax.tree_util.tree_map(lambda x: x[0], actor_params)
        frames = record_episode(
            ctx.skill_env,
            ctx.env_params,
            policy(ctx.sac, params, True),
            jax.random.fold_in(key, 1000 + g),
            cfg.eval_max_decisions,
        )
        from envs.render import write_episode_gif

        write_episode_gif(frames, ctx.run_dir / f"episode_{g}.gif", fps=4)
    # Written last: its presence marks the whole pipeline as finished.
    write_json_atomic(summary_path, summary)
    return summary


# What summary.json reports, in `asap_jax.acting`'s names (the one vocabulary of the training
# logs, the comparison and the reports).
SUMMARY_METRICS = ("return", *METRIC_NAMES, "length", "ended")


def summarise(per_seed: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """Mean and std over all evaluation episodes of all seeds, plus per-seed means.

    Every metric gets ``mean``, ``std`` (over episodes), ``sem`` (the standard error of the mean
    over episodes, std with one degree of freedom over √n; 0 for one episode) and
    ``std_over_seeds``. The standard error says how far another held-out set of as many
    episodes may land: for a success rate near 0.8 over 300 episodes it is about 0.023.

    Args:
        per_seed: one `asap_jax.acting.evaluate` result (per-episode arrays) per seed.
    """
    out: dict[str, Any] = {"metrics": {}, "per_seed": []}
    for name in SUMMARY_METRICS:
        values = np.concatenate([np.asarray(r[name], np.float64) for r in per_seed])
        seed_means = [float(np.mean(r[name])) for r in per_seed]
        n = values.size
        out["metrics"][name] = {
            "mean": float(values.mean()),
            "std": float(values.std()),
            "sem": float(values.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
            "std_over_seeds": float(np.std(seed_means)),
        }
    for r in per_seed:
        out["per_seed"].append({name: float(np.mean(r[name])) for name in SUMMARY_METRICS})
    return out
