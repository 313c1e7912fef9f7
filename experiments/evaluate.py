"""Evaluate a trained ASAP-RL agent on fresh seeds: ``python -m experiments.evaluate --run DIR``.

Reads the run's ``config.json`` and the newest checkpoint of its final SAC stage, runs
``--episodes`` held-out episodes per seed with the deterministic policy (tanh of the mean) and
prints the five metrics; ``--out`` writes them as JSON and ``--gif`` draws one episode.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np

from asap_jax import checkpoint as ckpt
from asap_jax.files import FileValidationError, read_json
from asap_jax.train import TrainConfig, make_train
from experiments.pipeline import (
    SUMMARY_NAMES,
    build_context,
    evaluate_episodes,
    policy,
    record_episode,
    summarise,
    write_json,
)
from experiments.presets import PRESETS, PipelineConfig, preset


def load_config(run_dir: Path) -> PipelineConfig:
    """The pipeline configuration a run was made with."""
    path = run_dir / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} has no config.json: is it an experiments.highway run?")
    saved = read_json(path, dict)
    if saved.get("preset") not in PRESETS:
        raise FileValidationError(f"{path} names no known preset ({saved.get('preset')!r}).")
    base = preset(saved["preset"])
    changes = {}
    for f in dataclasses.fields(base):
        value = saved.get(f.name, getattr(base, f.name))
        current = getattr(base, f.name)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}
            value = type(current)(**kwargs)
        elif f.name == "expert_train" and isinstance(value, dict):
            value = TrainConfig(**value)
        changes[f.name] = value
    return base.replace(**changes)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__)
    p.add_argument("--run", required=True, help="run directory of experiments.highway")
    p.add_argument("--stage", default="asap_rl", help="training stage folder to evaluate")
    p.add_argument("--episodes", type=int, default=100, help="episodes per seed")
    p.add_argument("--seed", type=int, default=12345, help="evaluation seed (fresh episodes)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--gif", default=None, help="draw one episode into this GIF")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be an integer >= 1, got {args.episodes}.")
    if not 0 <= args.seed < 2**31:
        p.error(f"--seed must be an integer in [0, 2**31 - 1], got {args.seed}.")
    run_dir = Path(args.run)
    try:
        cfg = load_config(run_dir)
        latest = ckpt.latest_checkpoint(run_dir / args.stage / "checkpoints")
        if latest is None:
            raise FileNotFoundError(f"{run_dir / args.stage} holds no checkpoint to evaluate.")
        ctx = build_context(
            cfg,
            run_dir / ".evaluate",
            resume=True,
            progress=False,
            log=lambda *_: None,
            check_memory=False,  # no training stage runs here
        )
    except (FileNotFoundError, ValueError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    trainer = make_train(cfg.train, ctx.train_env, ctx.env_params, ctx.sac, num_seeds=cfg.num_seeds)
    keys = jax.numpy.stack([jax.random.key(i) for i in range(cfg.num_seeds)])
    template = jax.vmap(trainer.init)(keys)
    try:
        # The newest checkpoint that loads (a corrupt newest one is reported and skipped).
        state, _, latest, _ = ckpt.restore_latest(latest.parent, template)
    except ckpt.CheckpointError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    actor = state.agent.actor_params
    per_seed = []
    for s in range(cfg.num_seeds):
        params = jax.tree_util.tree_map(lambda x, s=s: np.asarray(x)[s], actor)
        per_seed.append(
            evaluate_episodes(
                ctx.skill_env,
                ctx.env_params,
                ctx.sac.act,
                params,
                jax.random.fold_in(jax.random.PRNGKey(args.seed), s),
                args.episodes,
                cfg.eval_max_decisions,
            )
        )
    summary = summarise(per_seed)
    summary.update(
        run=str(run_dir), checkpoint=latest.name, episodes_per_seed=args.episodes, seed=args.seed
    )
    for name in SUMMARY_NAMES.values():
        m = summary["metrics"][name]
        print(f"{name:>24}: {m['mean']:8.3f} ± {m['std']:.3f}")
    if args.out:
        write_json(Path(args.out), summary)
    if args.gif:
        from envs.render import write_episode_gif

        params = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], actor)
        frames = record_episode(
            ctx.skill_env,
            ctx.env_params,
            policy(ctx.sac, params, True),
            jax.random.PRNGKey(args.seed + 1),
            cfg.eval_max_decisions,
        )
        write_episode_gif(frames, args.gif, fps=4)
    return 0


if __name__ == "__main__":
    sys.exit(main())
