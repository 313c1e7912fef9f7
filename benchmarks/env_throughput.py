"""Simulation steps per second of the highway env against ``num_envs``, beside highway-env.

Both simulators step at 10 Hz with ≥ 50 traffic vehicles and random continuous actions. Ours runs
``--steps`` steps of ``num_envs`` auto-resetting environments in one jitted ``lax.scan``; the
compile time is reported apart. highway-env (if installed: ``pip install -e ".[bench]"``) runs in
the same process with ``simulation_frequency = policy_frequency = 10``, 50 vehicles, 4 lanes and
``ContinuousAction``.

Usage:
    python -m benchmarks.env_throughput [--num-envs 1 64 1024 4096] [--steps 200]
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np
import tyro

import envs
from benchmarks.common import print_table, time_jitted, write_result

# 4 lanes, 400 m of spawn range at density 0.33: 51 vehicles per environment.
SCENE = dict(lane_counts=(4,), spawn_range_m=400.0, traffic_density=0.33, max_vehicles=64)


@dataclasses.dataclass(frozen=True)
class Args:
    """Options of the simulator throughput benchmark."""

    num_envs: tuple[int, ...] = (1, 64, 1024, 4096)
    """numbers of parallel environments, one measurement each"""
    steps: int = 200
    """scan length per measurement"""
    peer_steps: int = 300
    """highway-env steps timed"""
    out: Path = Path("benchmarks/results/env_throughput.json")
    """JSON result file"""

    def __post_init__(self) -> None:
        if not self.num_envs or min(self.num_envs) < 1:
            raise ValueError(f"--num-envs needs values >= 1, got {self.num_envs}")
        if self.steps < 1 or self.peer_steps < 1:
            raise ValueError("--steps and --peer-steps must be >= 1")


def make_rollout(env, params, num_envs: int, steps: int):
    wrapped = envs.AutoResetWrapper(env)

    @jax.jit
    def rollout(key):
        reset_key, run_key = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(reset_key, num_envs), params
        )

        def body(state, k):
            a_key, s_key = jax.random.split(k)
            actions = jax.random.uniform(a_key, (num_envs, 2), minval=-1.0, maxval=1.0)
            _, state, reward, *_ = jax.vmap(wrapped.step, in_axes=(0, 0, 0, None))(
                jax.random.split(s_key, num_envs), state, actions, params
            )
            return state, reward.sum()

        state, rewards = jax.lax.scan(body, state, jax.random.split(run_key, steps))
        return rewards.sum(), state.traffic.valid.sum()

    return rollout


def highway_env_steps_per_s(steps: int) -> float | None:
    try:
        import gymnasium as gym
        import highway_env  # noqa: F401
    except ImportError:
        print("highway-env is not installed; pip install -e '.[bench]' to compare.")
        return None
    env = gym.make(
        "highway-v0",
        config={
            "simulation_frequency": 10,
            "policy_frequency": 10,
            "vehicles_count": 50,
            "lanes_count": 4,
            "action": {"type": "ContinuousAction"},
            "duration": 10_000,
            "offscreen_rendering": True,
        },
    )
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    done_steps, start = 0, time.perf_counter()
    while done_steps < steps:
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        done_steps += 1
        if term or trunc:
            env.reset()
    return done_steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(
        Args,
        args=argv,
        prog="python -m benchmarks.env_throughput",
        description=__doc__.split("\n")[0],
    )

    env, params = envs.make("highway", **SCENE)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    vehicles = int(state.traffic.valid.sum())
    peer = highway_env_steps_per_s(args.peer_steps)
    rows, results = [], []
    for n in args.num_envs:
        rollout = make_rollout(env, params, n, args.steps)
        timing = time_jitted(rollout, jax.random.PRNGKey(1), repeats=3)
        compile_s = timing.compile_s
        sps = n * args.steps / timing.run_s_min
        ratio = sps / peer if peer else None
        rows.append([n, vehicles, f"{compile_s:.1f}", sps, f"{ratio:,.0f}x" if ratio else "n/a"])
        results.append(
            dict(num_envs=n, steps_per_s=sps, compile_s=compile_s, ratio_to_highway_env=ratio)
        )
    if peer:
        rows.append(["highway-env (1 process)", 50, "-", peer, "1x"])
    print_table(
        "Highway simulation steps/s (10 Hz, random continuous actions)",
        ["num_envs", "vehicles/env", "compile s", "sim steps/s", "vs highway-env"],
        rows,
    )
    write_result(
        args.out,
        dict(
            benchmark="env_throughput",
            scene=SCENE,
            vehicles_per_env=vehicles,
            steps=args.steps,
            highway_env_steps_per_s=peer,
            results=results,
        ),
    )


if __name__ == "__main__":
    main()
