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

import argparse
import time

import jax
import numpy as np

import envs
from benchmarks.common import print_table, time_call, write_json

# 4 lanes, 400 m of spawn range at density 0.33: 51 vehicles per environment.
SCENE = dict(lane_counts=(4,), spawn_range_m=400.0, traffic_density=0.33, max_vehicles=64)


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=200, help="scan length per measurement")
    parser.add_argument("--peer-steps", type=int, default=300, help="highway-env steps timed")
    parser.add_argument("--out", default="benchmarks/results/env_throughput.json")
    args = parser.parse_args()

    env, params = envs.make("highway", **SCENE)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    vehicles = int(state.traffic.valid.sum())
    peer = highway_env_steps_per_s(args.peer_steps)
    rows, results = [], []
    for n in args.num_envs:
        rollout = make_rollout(env, params, n, args.steps)
        compile_s, best = time_call(lambda r=rollout: r(jax.random.PRNGKey(1)), repeats=3)
        sps = n * args.steps / best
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
    write_json(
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
