"""ASAP-RL on the highway, end to end (paper Algorithm 1): ``python -m experiments.highway``.

Stages: (1) expert demonstrations in control space, (2) skill recovery of every segment,
(3) actor pretraining, (4) critic pretraining with the actor frozen, (5) SAC over skills from
both pretrained networks, (6) held-out evaluation with ``summary.json``, learning curves and a
GIF. Every stage caches its artifact in ``--run-dir``; a rerun with ``--resume`` skips finished
stages and continues an interrupted one (Ctrl-C saves a checkpoint first and exits with 130).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax

from asap_jax.files import FileValidationError
from envs.validation import NonFiniteLossError
from experiments.pipeline import (
    SUMMARY_NAMES,
    RunDirError,
    build_context,
    interruption_message,
    run_pipeline,
)
from experiments.presets import PRESETS, preset


def default_preset() -> str:
    """``paper`` on an accelerator, ``cpu`` otherwise."""
    return "cpu" if jax.default_backend() == "cpu" else "paper"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.highway",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default=None,
        help="settings bundle: smoke (seconds, for tests), cpu (default without an "
        "accelerator), paper (200x200x5 BEV and paper networks, for a GPU)",
    )
    p.add_argument("--run-dir", default=None, help="output folder (default: runs/highway-<preset>)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --run-dir: finished stages are skipped",
    )
    p.add_argument("--seed", type=int, default=None, help="base seed")
    p.add_argument(
        "--num-seeds",
        type=int,
        default=None,
        help="seeds of the final SAC stage, trained together in one vmap",
    )
    p.add_argument(
        "--expert",
        choices=("rule", "rl"),
        default=None,
        help="rule: rule-based driver; rl: skill SAC without priors (paper)",
    )
    p.add_argument(
        "--skill",
        choices=("paper", "reference"),
        default=None,
        help="skill semantics: paper (4 parameters) or the released code's (3)",
    )
    p.add_argument("--horizon", type=int, default=None, help="simulation steps per skill")
    p.add_argument("--demo-episodes", type=int, default=None, help="expert episodes")
    p.add_argument(
        "--critic-updates",
        type=int,
        default=None,
        help="critic pretraining updates with the actor frozen",
    )
    p.add_argument("--pretrain-epochs", type=int, default=None, help="actor pretraining epochs")
    p.add_argument(
        "--entropy-weight",
        type=float,
        default=None,
        help="beta of the actor pretraining objective (paper Eq. 2)",
    )
    p.add_argument(
        "--rl-chunks",
        type=int,
        default=None,
        help="chunks of the final SAC stage (each: iterations_per_chunk iterations)",
    )
    p.add_argument("--num-envs", type=int, default=None, help="parallel environments (SAC)")
    p.add_argument(
        "--eval-episodes", type=int, default=None, help="held-out evaluation episodes per seed"
    )
    p.add_argument(
        "--observation",
        choices=("vector", "bev"),
        default=None,
        help="observation of the agents (bev: the paper's 5-channel raster)",
    )
    p.add_argument("--bev-size", type=int, default=None, help="BEV side in pixels")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def config_from_args(args: argparse.Namespace):
    cfg = preset(args.preset or default_preset())
    changes = {}
    for arg, field in (
        ("seed", "seed"),
        ("num_seeds", "num_seeds"),
        ("expert", "expert"),
        ("skill", "skill"),
        ("horizon", "horizon"),
        ("demo_episodes", "demo_episodes"),
        ("eval_episodes", "eval_episodes"),
        ("critic_updates", "critic_pretrain_updates"),
    ):
        if getattr(args, arg) is not None:
            changes[field] = getattr(args, arg)
    if args.pretrain_epochs is not None or args.entropy_weight is not None:
        pre = cfg.actor_pretrain
        if args.pretrain_epochs is not None:
            pre = dataclasses.replace(pre, epochs=args.pretrain_epochs)
        if args.entropy_weight is not None:
            pre = dataclasses.replace(pre, entropy_weight=args.entropy_weight)
        changes["actor_pretrain"] = pre
    train = cfg.train
    if args.rl_chunks is not None:
        train = dataclasses.replace(train, num_chunks=args.rl_chunks)
    if args.num_envs is not None:
        train = dataclasses.replace(train, num_envs=args.num_envs)
        changes["critic_train"] = dataclasses.replace(cfg.critic_train, num_envs=args.num_envs)
    changes["train"] = train
    env = dict(cfg.env)
    if args.observation is not None:
        env["observation"] = args.observation
    if args.bev_size is not None:
        env["bev"] = {"size_px": args.bev_size}
    if env.get("observation") == "bev" and cfg.sac.architecture == "mlp":
        changes["sac"] = dataclasses.replace(cfg.sac, architecture="light")
    changes["env"] = env
    return cfg.replace(**changes)


def print_table(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(
        title=f"ASAP-RL, {summary['preset']} preset: {summary['num_seeds']} seed(s) x "
        f"{summary['eval_episodes_per_seed']} held-out episodes"
    )
    table.add_column("metric")
    table.add_column("mean", justify="right")
    table.add_column("std", justify="right")
    for name in SUMMARY_NAMES.values():
        m = summary["metrics"][name]
        table.add_row(name, f"{m['mean']:.3f}", f"{m['std']:.3f}")
    Console().print(table)
    wall = summary["wall_clock_s"]
    print("wall clock per stage (s): " + ", ".join(f"{k} {v:.0f}" for k, v in wall.items()))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    run_dir = args.run_dir or f"runs/highway-{cfg.preset}"
    start = time.perf_counter()
    print(f"asap-jax: {cfg.preset} preset on {jax.default_backend()}, run dir {run_dir}")
    ctx = None
    try:
        # Every start-up check (run dir, settings, memory) comes before config.json is written,
        # so a refused command leaves nothing that blocks the corrected one.
        ctx = build_context(cfg, run_dir, resume=args.resume, progress=not args.no_progress)
    except (RunDirError, ValueError, MemoryError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        print(interruption_message(ctx, err), file=sys.stderr)
        return 130
    try:
        summary = run_pipeline(ctx)
    except KeyboardInterrupt as err:
        print(interruption_message(ctx, err), file=sys.stderr)
        return 130
    except FileValidationError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except NonFiniteLossError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print_table(summary)
    print(f"done in {time.perf_counter() - start:.0f} s; summary in {run_dir}/summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
