"""What the counted scene sort buys: ``envs.sorting.stable_argsort`` against ``jnp.argsort``.

Two measurements, each timed in turn in one process (best of ``--repeats``):

* the sort alone: ``--scenes`` vmapped keys of each ``--sizes`` length (random positions with
  ties and absent vehicles), 100 sorts in one ``fori_loop``;
* the highway step (``benchmarks.env_throughput``'s scene, ``--step-envs`` environments, 100
  bare steps) with the neighbour search's sort as it is and with ``jnp.argsort`` put back; the
  two give the same rewards, which is checked.

Usage:
    python -m benchmarks.sorting [--scenes 48 1024] [--sizes 33 65 129 257] [--step-envs 1024]
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import tyro

import envs
import envs.neighbours
from benchmarks.common import print_table, write_result
from benchmarks.env_throughput import SCENE, make_rollout
from envs.sorting import PAIRWISE_MAX_SIZE, stable_argsort

RESULTS = Path("benchmarks/results/sorting.json")


@dataclasses.dataclass(frozen=True)
class Args:
    """Options of the sort benchmark."""

    scenes: tuple[int, ...] = (48, 1024)
    """vmapped scenes per sort measurement"""
    sizes: tuple[int, ...] = (33, 65, 129, 257)
    """entries per scene"""
    step_envs: int = 1024
    """highway environments of the step measurement (0: skip it)"""
    repeats: int = 3
    """timed rounds (the best counts)"""
    out: Path = RESULTS
    """JSON result file"""

    def __post_init__(self) -> None:
        if not self.scenes or min(self.scenes) < 1 or not self.sizes or min(self.sizes) < 1:
            raise ValueError(
                f"--scenes and --sizes need values >= 1, got {self.scenes}, {self.sizes}"
            )
        if self.step_envs < 0 or self.repeats < 1:
            raise ValueError("--step-envs must be >= 0 and --repeats >= 1")


def argsort_with_rank(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(order, rank)`` from ``jnp.argsort``: the sort the traffic step used before."""
    m = key.shape[0]
    order = jnp.argsort(key, stable=True).astype(jnp.int32)
    return order, jnp.zeros((m,), jnp.int32).at[order].set(jnp.arange(m, dtype=jnp.int32))


SORTS = {"counting": stable_argsort, "argsort": argsort_with_rank}


def best_time(programs: dict, args, repeats: int) -> dict[str, float]:
    """Best wall time of each compiled program, timed in turn."""
    best = dict.fromkeys(programs, float("inf"))
    for _ in range(repeats):
        for name, program in programs.items():
            start = time.perf_counter()
            jax.block_until_ready(program(*args))
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def sort_rows(args: Args) -> list[dict]:
    rows = []
    for scenes in args.scenes:
        for size in args.sizes:
            s = jax.random.uniform(jax.random.PRNGKey(0), (scenes, size)) * 200.0
            s = jnp.round(s)  # ties
            present = jax.random.uniform(jax.random.PRNGKey(1), (scenes, size)) < 0.7
            key = jnp.where(present, s, jnp.inf)

            def loop(key, sort):
                def body(i, acc):
                    return acc + jax.vmap(sort)(key + i.astype(key.dtype) * 1e-3)[1]

                return jax.lax.fori_loop(0, 100, body, jnp.zeros(key.shape, jnp.int32))

            programs = {
                name: jax.jit(lambda k, sort=sort: loop(k, sort)).lower(key).compile()
                for name, sort in SORTS.items()
            }
            best = best_time(programs, (key,), args.repeats)
            rows.append(
                dict(
                    scenes=scenes,
                    size=size,
                    counting_path=size <= PAIRWISE_MAX_SIZE,
                    counting_us=best["counting"] / 100 * 1e6,
                    argsort_us=best["argsort"] / 100 * 1e6,
                )
            )
    return rows


def step_rows(args: Args) -> list[dict]:
    if not args.step_envs:
        return []
    env, params = envs.make("highway", **SCENE)
    key = jax.random.PRNGKey(1)
    steps, rows = 100, []
    for reset in ("plain", "per_env"):
        programs, rewards = {}, {}
        for name, sort in SORTS.items():
            envs.neighbours.stable_argsort = sort  # the neighbour search reads it when traced
            try:
                programs[name] = make_rollout(env, params, args.step_envs, steps, reset)
                programs[name] = programs[name].lower(key).compile()
            finally:
                envs.neighbours.stable_argsort = stable_argsort
            rewards[name] = float(programs[name](key)[0])
        if rewards["counting"] != rewards["argsort"]:
            raise AssertionError(f"the two sorts gave different rewards: {rewards}")
        best = best_time(programs, (key,), args.repeats)
        rate = {name: args.step_envs * steps / t for name, t in best.items()}
        rows.append(
            dict(
                num_envs=args.step_envs,
                reset=reset,
                counting_steps_per_s=rate["counting"],
                argsort_steps_per_s=rate["argsort"],
                reward_sum=rewards["counting"],
            )
        )
    return rows


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(
        Args, args=argv, prog="python -m benchmarks.sorting", description=__doc__.split("\n")[0]
    )
    sorts, steps = sort_rows(args), step_rows(args)
    print_table(
        "Sort of one scene's entries (µs per vmapped batch of scenes)",
        ["scenes", "entries", "stable_argsort", "jnp.argsort", "speed-up", "path"],
        [
            [
                r["scenes"],
                r["size"],
                f"{r['counting_us']:,.1f}",
                f"{r['argsort_us']:,.1f}",
                f"{r['argsort_us'] / r['counting_us']:.2f}x",
                "counting" if r["counting_path"] else "argsort",
            ]
            for r in sorts
        ],
    )
    if steps:
        print_table(
            "Highway step with each sort (simulation steps/s, same rewards)",
            ["num_envs", "reset", "stable_argsort", "jnp.argsort", "speed-up"],
            [
                [
                    r["num_envs"],
                    r["reset"],
                    r["counting_steps_per_s"],
                    r["argsort_steps_per_s"],
                    f"{r['counting_steps_per_s'] / r['argsort_steps_per_s']:.2f}x",
                ]
                for r in steps
            ],
        )
    write_result(
        args.out,
        dict(
            benchmark="sorting",
            args=dataclasses.asdict(args),
            pairwise_max_size=PAIRWISE_MAX_SIZE,
            sorts=sorts,
            steps=steps,
        ),
    )


if __name__ == "__main__":
    main()
