"""SAC throughput: gradient updates/s and env steps/s for vector and BEV observations.

For each case (observation, architecture) it measures, with compile time reported apart:

- **updates/s**: the AOT-compiled `sac.update` on a batch of `--batch-size` transitions, called
  repeatedly (`block_until_ready` after each timed run), and its FLOP count from XLA's
  `cost_analysis()`, giving achieved FLOP/s against the machine's measured float32 matmul rate.
- **env steps/s**: one jitted training chunk that only collects (actor sampling, vmapped env
  step, replay insert; updates gated off), on a synthetic env that emits random uint8 images of
  the case's shape, so the number measures the agent side rather than a simulator. When
  `envs.make("highway", observation="bev")` is importable, the real highway BEV env is measured
  as an extra row.

Usage:
    python -m benchmarks.sac_throughput                 # all cases (200×200 paper: 1 update,
                                                        # minutes on a 2-core CPU)
    python -m benchmarks.sac_throughput --quick         # skip the 200×200 cases
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from asap_jax.agents import networks
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.io import machine_info
from asap_jax.training import TrainConfig, make_train
from asap_jax.types import Transition
from benchmarks.common import print_table, time_jitted, write_result

RESULTS = Path("benchmarks/results/sac_throughput.json")


@dataclasses.dataclass(frozen=True)
class Args:
    """Options of the SAC throughput benchmark."""

    batch_size: int = 128
    """transitions per gradient update"""
    quick: bool = False
    """skip the 200×200 cases"""
    real_env: bool = True
    """also measure collection on the real highway BEV env (--no-real-env skips it)"""
    out: Path = RESULTS
    """JSON result file"""

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"--batch-size must be >= 1, got {self.batch_size}")


class SyntheticImageEnv:
    """Random observations of a given shape; 100-step episodes; zero reward.

    Follows `asap_jax.types.Environment`; the observation is a fresh random draw each step, so
    its cost is one RNG call per pixel block, small against a conv encoder.
    """

    action_size = 2

    def __init__(self, observation_shape: tuple[int, ...], dtype: Any):
        self.observation_shape = tuple(observation_shape)
        self.observation_dtype = dtype

    def _obs(self, key):
        if np.dtype(self.observation_dtype) == np.uint8:
            return jax.random.randint(key, self.observation_shape, 0, 256).astype(jnp.uint8)
        return jax.random.normal(key, self.observation_shape)

    def reset(self, key, params):
        return self._obs(key), jnp.zeros((), jnp.int32)

    def step(self, key, state, action, params):
        t = state + 1
        truncated = t >= 100
        obs = self._obs(key)
        info = {"final_observation": obs}
        return obs, jnp.where(truncated, 0, t), jnp.float32(0.0), jnp.bool_(False), truncated, info


def matmul_flops_per_s(n: int = 2048, repeats: int = 5) -> float:
    """Best float32 matmul rate (FLOP/s) of an n×n @ n×n product on the default device."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    timing = time_jitted(jax.jit(jnp.dot), a, b, repeats=repeats)
    return 2 * n**3 / timing.run_s_min


def _flops(compiled) -> float | None:
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return None
    return float(cost["flops"])


def bench_updates(sac, batch_size: int, num_updates: int) -> dict[str, Any]:
    obs_shape, dtype = sac.obs_shape, sac.obs_dtype
    key = jax.random.key(0)
    state = jax.jit(sac.init)(key)
    if np.dtype(dtype) == np.uint8:
        obs = jax.random.randint(key, (2, batch_size, *obs_shape), 0, 256).astype(jnp.uint8)
    else:
        obs = jax.random.normal(key, (2, batch_size, *obs_shape))
    batch = Transition(
        obs=obs[0],
        action=jax.random.uniform(key, (batch_size, sac.action_size), minval=-1, maxval=1),
        reward=jnp.zeros((batch_size,)),
        next_obs=obs[1],
        terminated=jnp.zeros((batch_size,)),
    )
    t0 = time.perf_counter()
    compiled = jax.jit(sac.update, donate_argnums=0).lower(state, batch, key).compile()
    compile_s = time.perf_counter() - t0
    flops = _flops(compiled)
    keys = jax.random.split(key, num_updates + 1)
    if num_updates > 1:  # a warm-up execution, except where one update takes minutes
        state, _ = compiled(state, batch, keys[0])
        jax.block_until_ready(state)
    t0 = time.perf_counter()
    for k in keys[1:]:
        state, metrics = compiled(state, batch, k)
    jax.block_until_ready((state, metrics))
    seconds = (time.perf_counter() - t0) / num_updates
    return {
        "update_compile_s": compile_s,
        "updates_per_s": 1.0 / seconds,
        "flops_per_update": flops,
        "achieved_flops_per_s": None if flops is None else flops / seconds,
        "timed_updates": num_updates,
    }


def bench_collection(env, env_params, sac, num_envs: int, steps: int) -> dict[str, Any]:
    # Room for the warm-up chunk and the timed one, so the replay never reaches
    # min_replay_size and no update ever runs.
    capacity = 2 * num_envs * steps + 1
    config = TrainConfig(
        num_chunks=1,
        iterations_per_chunk=steps,
        num_envs=num_envs,
        rollout_steps=1,
        replay_capacity=capacity,
        min_replay_size=capacity,  # never reached: collection only
        batch_size=1,
    )
    trainer = make_train(config, env, env_params, sac)
    state = jax.jit(trainer.init)(jax.random.key(0))
    t0 = time.perf_counter()
    compiled = jax.jit(trainer.chunk, donate_argnums=0).lower(state).compile()
    compile_s = time.perf_counter() - t0
    state, _ = compiled(state)  # warm-up run
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    state, metrics = compiled(state)
    jax.block_until_ready((state, metrics))
    seconds = time.perf_counter() - t0
    assert float(metrics["train/updates"]) == 0, "collection benchmark ran gradient updates"
    return {
        "collect_compile_s": compile_s,
        "env_steps_per_s": num_envs * steps / seconds,
        "num_envs": num_envs,
        "replay_bytes_per_transition": trainer.replay.bytes_per_item,
    }


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    obs_shape: tuple[int, ...]
    dtype: Any
    architecture: str
    num_updates: int
    num_envs: int
    collect_steps: int


CASES = (
    Case("vector 32", (32,), jnp.float32, "mlp", 200, 64, 50),
    Case("BEV 64×64×5", (64, 64, 5), jnp.uint8, "patch", 100, 16, 10),
    Case("BEV 64×64×5", (64, 64, 5), jnp.uint8, "light", 20, 16, 10),
    Case("BEV 64×64×5", (64, 64, 5), jnp.uint8, "paper", 5, 16, 5),
    Case("BEV 200×200×5", (200, 200, 5), jnp.uint8, "patch", 10, 8, 3),
    Case("BEV 200×200×5", (200, 200, 5), jnp.uint8, "light", 3, 8, 3),
    Case("BEV 200×200×5", (200, 200, 5), jnp.uint8, "paper", 1, 4, 2),
)


def _real_highway_env(size_px: int):
    """The real highway BEV env, auto-reset, or None when it is not available."""
    try:
        import envs
        from envs.wrappers import AutoResetWrapper

        env, params = envs.make("highway", observation="bev", bev={"size_px": size_px})
        return AutoResetWrapper(env), params
    except Exception as e:  # the env is another engineer's work in progress; never fail here
        print(f"real highway env unavailable ({type(e).__name__}: {e}); synthetic env only")
        return None


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(
        Args,
        args=argv,
        prog="python -m benchmarks.sac_throughput",
        description=__doc__.split("\n\n")[0],
    )

    peak = matmul_flops_per_s()
    print(f"float32 matmul (2048³): {peak / 1e9:.1f} GFLOP/s on {jax.devices()[0]}")
    rows, results = [], []
    cases = [c for c in CASES if not (args.quick and c.obs_shape[0] == 200)]
    real = _real_highway_env(64) if args.real_env else None
    extra = []
    if real is not None:
        extra.append(("highway BEV 64×64×5 (real env)", real, "patch"))
    for case in cases:
        sac = make_sac(SACConfig(architecture=case.architecture), case.obs_shape, case.dtype, 2)
        params = jax.eval_shape(sac.init, jax.random.key(0))
        n_params = networks.count_params((params.actor_params, params.critic_params))
        print(f"{case.name} / {case.architecture}: {n_params:,} parameters ...", flush=True)
        upd = bench_updates(sac, args.batch_size, case.num_updates)
        env = SyntheticImageEnv(case.obs_shape, case.dtype)
        col = bench_collection(env, None, sac, case.num_envs, case.collect_steps)
        result = {
            "case": case.name,
            "architecture": case.architecture,
            "obs_shape": list(case.obs_shape),
            "params": n_params,
            "batch_size": args.batch_size,
            "env": "synthetic",
            **upd,
            **col,
        }
        results.append(result)
        rows.append(_row(result, peak))
    for name, (env, env_params), arch in extra:
        sac = make_sac(
            SACConfig(architecture=arch),
            env.observation_shape,
            env.observation_dtype,
            env.action_size,
        )
        col = bench_collection(env, env_params, sac, 16, 10)
        result = {
            "case": name,
            "architecture": arch,
            "obs_shape": list(env.observation_shape),
            "env": "highway",
            **col,
        }
        results.append(result)
        rows.append(_row(result, peak))
    header = (
        "case",
        "arch",
        "params",
        "upd compile s",
        "updates/s",
        "GFLOP/update",
        "GFLOP/s",
        "% of matmul",
        "collect compile s",
        "env steps/s",
        "replay B/transition",
    )
    print_table(f"SAC throughput, batch {args.batch_size}, {machine_info()['cpu']}", header, rows)
    write_result(args.out, {"matmul_flops_per_s": peak, "results": results})


def _row(r: dict[str, Any], peak: float) -> list[Any]:
    def get(k, scale=1.0):
        v = r.get(k)
        return "–" if v is None else v / scale

    pct = "–" if r.get("achieved_flops_per_s") is None else 100 * r["achieved_flops_per_s"] / peak
    return [
        r["case"],
        r["architecture"],
        r.get("params", "–"),
        get("update_compile_s"),
        get("updates_per_s"),
        get("flops_per_update", 1e9),
        get("achieved_flops_per_s", 1e9),
        pct,
        get("collect_compile_s"),
        get("env_steps_per_s"),
        r.get("replay_bytes_per_transition", "–"),
    ]


if __name__ == "__main__":
    main()
