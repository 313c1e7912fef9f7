"""Scaling of skill-space SAC training with devices and parallel environments.

For every device count, a fresh process (on a CPU host, with
``XLA_FLAGS=--xla_force_host_platform_device_count=N``, since the flag must be set before JAX
starts; on a GPU machine, the first N real devices) trains the ``--preset``'s highway skill
environment with its SAC for ``--chunks`` chunks at every ``--num-envs``, with ``--num-seeds``
seeds placed by `asap_jax.training.sharding` (seeds first, then environments), and reports
decisions/s, simulation steps/s and gradient updates/s over the chunks after the first (the
first one's time includes nothing but it warms caches; compile time is reported apart).

Forced host devices share the machine's cores: on a 2-core CPU two devices split the same two
cores, so this measures the partitioning's overhead rather than added compute; the numbers
that show scaling come from a machine with several accelerators.

Usage:
    python -m benchmarks.scaling                          # 1 and 2 devices, 16/64/256 envs
    python -m benchmarks.scaling --devices 1 2 4 --num-envs 64 256
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import tyro

from benchmarks.common import print_table, write_result

RESULTS = Path("benchmarks/results/scaling.json")


@dataclasses.dataclass(frozen=True)
class Args:
    """Options of the scaling benchmark."""

    devices: tuple[int, ...] = (1, 2)
    """device counts to measure"""
    num_envs: tuple[int, ...] = (16, 64, 256)
    """parallel environments per seed"""
    num_seeds: int = 2
    """seeds trained together (placed on the devices first)"""
    preset: str = "cpu"
    """pipeline preset whose environment, skill and SAC settings are used"""
    chunks: int = 3
    """chunks per measurement (the first is not timed)"""
    iterations_per_chunk: int = 20
    """collect-and-update iterations per chunk"""
    updates_per_iteration: int = 4
    """SAC updates per iteration"""
    out: Path = RESULTS
    """JSON result file"""
    worker: int = 0
    """internal: measure in this process on this many devices"""

    def __post_init__(self) -> None:
        for name in ("num_seeds", "chunks", "iterations_per_chunk", "updates_per_iteration"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
        if self.chunks < 2:
            raise ValueError("--chunks must be >= 2 (the first chunk is not timed)")
        if not self.devices or min(self.devices) < 1:
            raise ValueError(f"--devices must list positive counts, got {self.devices}")
        if not self.num_envs or min(self.num_envs) < 1:
            raise ValueError(f"--num-envs must list positive counts, got {self.num_envs}")


def measure(args: Args) -> list[dict]:
    """Rows of one device count (this process)."""
    import envs
    from asap_jax.agents.sac import make_sac
    from asap_jax.skill_env import SkillEnv
    from asap_jax.training import TrainConfig, run
    from experiments.presets import preset

    cfg = preset(args.preset)
    env, params = cfg.make_env()
    skill_env = envs.AutoResetWrapper(SkillEnv(env, skill=cfg.skill, horizon=cfg.horizon))
    sac = make_sac(cfg.sac, env.observation_shape, env.observation_dtype, skill_env.action_size)
    rows = []
    for num_envs in args.num_envs:
        train = TrainConfig(
            num_chunks=args.chunks,
            iterations_per_chunk=args.iterations_per_chunk,
            num_envs=num_envs,
            updates_per_iteration=args.updates_per_iteration,
            batch_size=cfg.train.batch_size,
            replay_capacity=max(cfg.train.replay_capacity, num_envs),
            min_replay_size=cfg.train.batch_size,
            eval_every_chunks=0,
            checkpoint_every_chunks=0,
        )
        state, history = run(
            train,
            skill_env,
            params,
            sac,
            seeds=list(range(args.num_seeds)),
            devices=args.worker,
            progress=False,
            tensorboard=False,
        )
        timed = history.records[1:]
        seconds = sum(r["time/chunk_s"] for r in timed)
        decisions = len(timed) * train.iterations_per_chunk * num_envs * args.num_seeds
        updates = len(timed) * train.iterations_per_chunk * train.updates_per_iteration
        rows.append(
            {
                "devices": args.worker,
                "num_envs": num_envs,
                "num_seeds": args.num_seeds,
                "compile_s": history.compile_time_s,
                "decisions_per_s": decisions / seconds,
                "sim_steps_per_s": decisions * cfg.horizon / seconds,
                "updates_per_s": updates * args.num_seeds / seconds,
            }
        )
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def main(args: Args) -> None:
    if args.worker:
        print(json.dumps(measure(args)))
        return
    import jax

    on_cpu = jax.default_backend() == "cpu"
    rows, skipped = [], []
    for n in args.devices:
        env = dict(os.environ)
        if on_cpu:
            env["XLA_FLAGS"] = (
                env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}"
            ).strip()
        elif n > len(jax.devices()):
            skipped.append(n)
            continue
        cmd = [sys.executable, "-m", "benchmarks.scaling", "--worker", str(n)]
        for name in ("num_seeds", "preset", "chunks", "iterations_per_chunk"):
            cmd += [f"--{name.replace('_', '-')}", str(getattr(args, name))]
        cmd += ["--updates-per-iteration", str(args.updates_per_iteration)]
        cmd += ["--num-envs", *map(str, args.num_envs)]
        done = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True)
        if done.returncode:
            raise SystemExit(f"the {n}-device measurement failed (exit {done.returncode})")
        rows += json.loads(done.stdout.strip().splitlines()[-1])
    device = "forced host CPU devices" if on_cpu else jax.devices()[0].device_kind
    print_table(
        f"Skill-space SAC, {args.preset} preset, {args.num_seeds} seeds, {device}",
        ["devices", "envs per seed", "compile s", "decisions/s", "sim steps/s", "updates/s"],
        [
            [
                r["devices"],
                r["num_envs"],
                r["compile_s"],
                r["decisions_per_s"],
                r["sim_steps_per_s"],
                r["updates_per_s"],
            ]
            for r in rows
        ],
    )
    if skipped:
        print(f"skipped device counts above the {len(jax.devices())} there are: {skipped}")
    write_result(args.out, {"args": dataclasses.asdict(args), "device": device, "rows": rows})


if __name__ == "__main__":
    main(tyro.cli(Args))
