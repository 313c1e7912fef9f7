"""Simulation steps per second of a scenario's env against ``num_envs``, beside highway-env.

Both simulators step at 10 Hz with random actions. Ours runs ``--steps`` steps of ``num_envs``
auto-resetting environments (uniform ``[steer, accel]`` in [-1, 1]^2) in one jitted ``lax.scan``;
the compile time is reported apart. ``envs.AutoResetWrapper`` draws a reset state for every env
on every step; ``--reset-pool R ...`` also measures ``envs.PooledAutoResetWrapper``, which draws R
per step for the whole batch, and ``--plain`` the bare step (no reset: ended envs step on, the
simulator's own cost). Every variant is timed in turn with the per-env wrapper in the same
process (this machine's rates move between processes more than between these variants).
highway-env (if installed: ``pip install -e ".[bench]"``) runs in the same process with
``simulation_frequency = policy_frequency = 10`` and ``action_space.sample()`` actions,
resetting when an episode ends:

* ``--scenario highway`` (default): ``highway-v0`` with 50 vehicles, 4 lanes and
  ``ContinuousAction`` against ours with 4 lanes, ≥ 50 vehicles; results in
  ``benchmarks/results/env_throughput.json``;
* ``--scenario roundabout`` / ``intersection``: ``roundabout-v0`` / ``intersection-v0`` with their
  own traffic settings and ``DiscreteMetaAction`` (their reward code rejects
  ``ContinuousAction``) against ``envs.make(scenario)``; results in
  ``benchmarks/results/env_throughput_<scenario>.json``.

The vehicle counts are the mean over the timed steps (ours: valid vehicles per env; highway-env:
``len(env.unwrapped.road.vehicles)``, the ego included).

Usage:
    python -m benchmarks.env_throughput [--scenario highway] [--num-envs 1 64 1024 4096] \
        [--steps 200]
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import envs
from benchmarks.common import print_table, write_result

# 4 lanes, 400 m of spawn range at density 0.33: 51 vehicles per environment.
SCENE = dict(lane_counts=(4,), spawn_range_m=400.0, traffic_density=0.33, max_vehicles=64)
RESULTS = Path("benchmarks/results")
# highway-env's peer of each scenario: gymnasium id and config beyond the 10 Hz base. The
# junction peers keep their default DiscreteMetaAction: their reward code (``action in [0, 2]``)
# fails with ContinuousAction. Random actions are ``action_space.sample()`` either way.
CONTINUOUS = {"action": {"type": "ContinuousAction"}}
PEERS = {
    "highway": (
        "highway-v0",
        {**CONTINUOUS, "vehicles_count": 50, "lanes_count": 4, "duration": 10_000},
    ),
    "roundabout": ("roundabout-v0", {}),
    "intersection": ("intersection-v0", {}),
}


@dataclasses.dataclass(frozen=True)
class Args:
    """Options of the simulator throughput benchmark."""

    scenario: Literal["highway", "roundabout", "intersection"] = "highway"
    """which env (and highway-env peer) to measure"""
    num_envs: tuple[int, ...] = (1, 64, 1024, 4096)
    """numbers of parallel environments, one measurement each"""
    steps: int = 200
    """scan length per measurement"""
    peer_steps: int = 300
    """highway-env steps timed"""
    plain: bool = False
    """also time the bare step (``envs.VmapWrapper(env)``, no auto-reset: ended envs step on),
    the simulator's own cost"""
    bandwidth: bool = False
    """also report the bytes one batch step reads and writes (XLA's cost analysis of the
    compiled step) and the rate they reach at the measured speed, against this machine's
    memory copy rate"""
    reset_pool: tuple[int, ...] = ()
    """pool sizes R (reset states drawn per step for the whole batch, at most num_envs) of
    ``PooledAutoResetWrapper`` rows beside the per-env ``AutoResetWrapper`` rows"""
    repeats: int = 3
    """timed rounds; in each, every variant runs once (the best round counts)"""
    out: Path | None = None
    """JSON result file (default: benchmarks/results/env_throughput.json for the highway,
    env_throughput_<scenario>.json otherwise)"""

    def __post_init__(self) -> None:
        if not self.num_envs or min(self.num_envs) < 1:
            raise ValueError(f"--num-envs needs values >= 1, got {self.num_envs}")
        if self.steps < 1 or self.peer_steps < 1:
            raise ValueError("--steps and --peer-steps must be >= 1")
        if any(r < 1 for r in self.reset_pool) or self.repeats < 1:
            raise ValueError(
                f"--reset-pool values and --repeats must be >= 1, got {self.reset_pool} and "
                f"{self.repeats}"
            )

    @property
    def out_path(self) -> Path:
        if self.out is not None:
            return self.out
        suffix = "" if self.scenario == "highway" else f"_{self.scenario}"
        return RESULTS / f"env_throughput{suffix}.json"


def batch_env(env, num_envs: int, reset: str | int):
    """``env`` batched: ``"plain"`` (the bare step, ended envs step on), ``"per_env"``
    (``AutoResetWrapper``) or a pool size R (``PooledAutoResetWrapper``)."""
    if reset == "plain":
        return envs.VmapWrapper(env)
    if reset == "per_env":
        return envs.VmapWrapper(envs.AutoResetWrapper(env))
    return envs.PooledAutoResetWrapper(env, min(reset, num_envs))


def step_bytes(env, params, num_envs: int, reset: str | int) -> tuple[float, int]:
    """(bytes one compiled batch step reads and writes by XLA's cost analysis, bytes of the
    batch's state). The cost analysis adds up every operation's operands and results, so it
    counts intermediates that stay in cache too: an upper bound on the memory traffic."""
    wrapped = batch_env(env, num_envs, reset)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(jax.random.PRNGKey(0), num_envs), params
    )
    keys = jax.random.split(jax.random.PRNGKey(1), num_envs)
    actions = jnp.zeros((num_envs, 2), jnp.float32)
    step = jax.jit(lambda k, s, a: wrapped.step(k, s, a, params))
    cost = step.lower(keys, state, actions).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost["bytes accessed"]), sum(x.nbytes for x in jax.tree.leaves(state))


def copy_rate_bytes_per_s(num_bytes: int = 256 * 2**20, repeats: int = 10) -> float:
    """Bytes read plus written per second by a NumPy copy of ``num_bytes`` (best of repeats)."""
    src = np.ones(num_bytes // 8)
    dst = np.empty_like(src)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - start)
    return 2 * src.nbytes / best


def make_rollout(env, params, num_envs: int, steps: int, reset: str | int = "per_env"):
    """A jitted rollout of ``steps`` batch steps of ``batch_env(env, num_envs, reset)``."""
    wrapped = batch_env(env, num_envs, reset)

    @jax.jit
    def rollout(key):
        reset_key, run_key = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(reset_key, num_envs), params
        )

        def body(state, k):
            a_key, s_key = jax.random.split(k)
            actions = jax.random.uniform(a_key, (num_envs, 2), minval=-1.0, maxval=1.0)
            _, state, reward, *_ = wrapped.step(
                jax.random.split(s_key, num_envs), state, actions, params
            )
            return state, (reward.sum(), state.traffic.valid.sum())

        state, (rewards, valid) = jax.lax.scan(body, state, jax.random.split(run_key, steps))
        return rewards.sum(), valid.mean() / num_envs

    return rollout


def highway_env_steps_per_s(scenario: str, steps: int) -> tuple[float | None, float | None]:
    """highway-env's ``env.step`` per s and mean vehicle count (ego included), or Nones."""
    try:
        import gymnasium as gym
        import highway_env  # noqa: F401
    except ImportError:
        print("highway-env is not installed; pip install -e '.[bench]' to compare.")
        return None, None
    env_id = PEERS[scenario][0]
    env = gym.make(env_id, config=peer_config(scenario))
    env.reset(seed=0)
    env.action_space.seed(0)
    done_steps, vehicles, elapsed = 0, 0, 0.0
    while done_steps < steps:
        start = time.perf_counter()
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
        elapsed += time.perf_counter() - start
        done_steps += 1
        vehicles += len(env.unwrapped.road.vehicles)
    env.close()
    return done_steps / elapsed, vehicles / done_steps


def peer_config(scenario: str) -> dict:
    """The highway-env config of ``scenario``'s peer (10 Hz physics and decisions)."""
    return {
        "simulation_frequency": 10,
        "policy_frequency": 10,
        "offscreen_rendering": True,
        **PEERS[scenario][1],
    }


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(
        Args,
        args=argv,
        prog="python -m benchmarks.env_throughput",
        description=__doc__.split("\n")[0],
    )

    scene = SCENE if args.scenario == "highway" else {}
    env, params = envs.make(args.scenario, **scene)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    vehicles = int(state.traffic.valid.sum())
    peer, peer_vehicles = highway_env_steps_per_s(args.scenario, args.peer_steps)
    copy_rate = copy_rate_bytes_per_s() if args.bandwidth else None
    rows, results = [], []
    for n in args.num_envs:
        variants = {"plain": "plain"} if args.plain else {}
        variants |= {"per env": "per_env", **{f"pool {r}": min(r, n) for r in args.reset_pool}}
        key = jax.random.PRNGKey(1)
        compiled, compile_s, best, mean_vehicles = {}, {}, {}, {}
        for label, reset in variants.items():
            start = time.perf_counter()
            compiled[label] = make_rollout(env, params, n, args.steps, reset).lower(key).compile()
            compile_s[label] = time.perf_counter() - start
            mean_vehicles[label] = float(jax.block_until_ready(compiled[label](key))[1])
            best[label] = float("inf")
        for _ in range(args.repeats):
            for label, program in compiled.items():
                start = time.perf_counter()
                jax.block_until_ready(program(key))
                best[label] = min(best[label], time.perf_counter() - start)
        for label, reset in variants.items():
            sps = n * args.steps / best[label]
            ratio = sps / peer if peer else None
            ratio_s = (f"{ratio:,.0f}x" if ratio >= 10 else f"{ratio:,.2f}x") if ratio else "n/a"
            row = [n, label, mean_vehicles[label], f"{compile_s[label]:.1f}", sps, ratio_s]
            traffic = {}
            if args.bandwidth:
                accessed, state_size = step_bytes(env, params, n, reset)
                rate = accessed * sps / n
                row += [f"{accessed / 1e6:.1f}", f"{rate / 1e9:.1f}", f"{rate / copy_rate:.0%}"]
                traffic = dict(
                    bytes_accessed_per_batch_step=accessed,
                    state_bytes=state_size,
                    bytes_accessed_per_s=rate,
                )
            rows.append(row)
            results.append(
                dict(
                    **traffic,
                    num_envs=n,
                    reset=reset if isinstance(reset, str) else "pool",
                    reset_pool=None if isinstance(reset, str) else reset,
                    steps_per_s=sps,
                    compile_s=compile_s[label],
                    mean_vehicles_per_env=mean_vehicles[label],
                    ratio_to_highway_env=ratio,
                )
            )
    if peer:
        rows.append(
            [
                f"highway-env {PEERS[args.scenario][0]} (1 process)",
                "on end",
                peer_vehicles,
                "-",
                peer,
                "1x",
            ]
            + ["-"] * (3 if args.bandwidth else 0)
        )
    print_table(
        f"{args.scenario.capitalize()} simulation steps/s (10 Hz, random actions)",
        ["num_envs", "reset", "vehicles/env", "compile s", "sim steps/s", "vs highway-env"]
        + (["MB/step (XLA)", "GB/s", "of copy rate"] if args.bandwidth else []),
        rows,
    )
    if args.bandwidth:
        print(f"NumPy copy of 256 MiB: {copy_rate / 1e9:.1f} GB/s read + written")
    write_result(
        args.out_path,
        dict(
            benchmark="env_throughput",
            scenario=args.scenario,
            scene=scene,
            max_vehicles=int(state.traffic.valid.shape[-1]),
            vehicles_per_env=vehicles,
            steps=args.steps,
            plain=args.plain,
            copy_bytes_per_s=copy_rate,
            reset_pool=list(args.reset_pool),
            repeats=args.repeats,
            highway_env_id=PEERS[args.scenario][0],
            highway_env_config=peer_config(args.scenario),
            highway_env_steps_per_s=peer,
            highway_env_mean_vehicles=peer_vehicles,
            results=results,
        ),
    )


if __name__ == "__main__":
    main()
