"""Fuzz the highway simulator and count violations of its physical invariants.

Every environment steps with auto-reset under adversarial ego actions: a third uniform in
[-1, 1]^2, a third extreme (±1 to ±1e30 per component), a third non-finite (NaN, ±inf mixed with
finite values). After every step ``envs.invariants.scene_violations`` measures the scene:
traffic–traffic overlaps, traffic bodies beyond a road edge, traffic headings off the lane and
non-finite values anywhere in the state, reward or observation.

    python -m benchmarks.fuzz_traffic --num-envs 1024 --steps 1000   # 1.02 M steps

Targets: zero overlaps, zero bodies more than 0.1 m beyond an edge, zero non-finite values.
The script exits 1 when a target is missed.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import envs
from benchmarks.common import print_table, write_result
from envs.invariants import scene_violations

OFF_ROAD_TOLERANCE_M = 0.1


@dataclasses.dataclass(frozen=True)
class Args:
    """Options of the simulator fuzz."""

    num_envs: int = 1024
    """parallel auto-resetting environments"""
    steps: int = 1000
    """steps per environment (rounded up to a multiple of --chunk)"""
    chunk: int = 100
    """steps per compiled program"""
    seed: int = 0
    """seed of the resets and the adversarial actions"""
    out: Path = Path("benchmarks/results/fuzz_traffic.json")
    """JSON result file"""

    def __post_init__(self) -> None:
        if self.num_envs < 1 or self.steps < 1 or self.chunk < 1:
            raise ValueError("--num-envs, --steps and --chunk must be >= 1")


def adversarial_actions(key: jax.Array, num_envs: int) -> jax.Array:
    """(num_envs, 2) ego actions: uniform, extreme or non-finite, a third of the envs each."""
    kind_key, uni_key, mag_key, sign_key, bad_key = jax.random.split(key, 5)
    kind = jax.random.randint(kind_key, (num_envs, 1), 0, 3)
    uniform = jax.random.uniform(uni_key, (num_envs, 2), minval=-1.0, maxval=1.0)
    sign = jnp.where(jax.random.bernoulli(sign_key, 0.5, (num_envs, 2)), 1.0, -1.0)
    extreme = sign * 10.0 ** jax.random.uniform(mag_key, (num_envs, 2), maxval=30.0)
    choice = jax.random.randint(bad_key, (num_envs, 2), 0, 4)
    bad = jnp.select([choice == 0, choice == 1, choice == 2], [jnp.nan, jnp.inf, -jnp.inf], uniform)
    return jnp.where(kind == 0, uniform, jnp.where(kind == 1, extreme, bad))


def make_chunk(env, params, num_envs: int, chunk: int, compiler_options: dict | None = None):
    """A jitted program that advances ``chunk`` steps and sums the violations.

    ``compiler_options`` go to ``jax.jit`` (tests pass a fast-compile option).
    """
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    check = jax.vmap(scene_violations)

    def body(carry, key):
        state, totals = carry
        act_key, step_key = jax.random.split(key)
        action = adversarial_actions(act_key, num_envs)
        obs, state, reward, term, trunc, _ = step(
            jax.random.split(step_key, num_envs), state, action, params
        )
        v = check(state)
        non_finite = v["non_finite"] + jnp.sum(~jnp.isfinite(obs), axis=-1)
        non_finite = non_finite + (~jnp.isfinite(reward)).astype(jnp.int32)
        totals = {
            "traffic_overlaps": totals["traffic_overlaps"] + jnp.sum(v["traffic_overlaps"]),
            "off_road_steps": totals["off_road_steps"]
            + jnp.sum(v["off_road_m"] > OFF_ROAD_TOLERANCE_M),
            "max_off_road_m": jnp.maximum(totals["max_off_road_m"], jnp.max(v["off_road_m"])),
            "max_rel_heading_rad": jnp.maximum(
                totals["max_rel_heading_rad"], jnp.max(v["max_rel_heading_rad"])
            ),
            "non_finite": totals["non_finite"] + jnp.sum(non_finite),
            "incomplete_windows": totals["incomplete_windows"] + jnp.sum(~v["window_complete"]),
            "episodes_ended": totals["episodes_ended"] + jnp.sum(term | trunc),
        }
        return (state, totals), None

    @functools.partial(jax.jit, compiler_options=compiler_options)
    def run(state, totals, key):
        (state, totals), _ = jax.lax.scan(body, (state, totals), jax.random.split(key, chunk))
        return state, totals

    return run


def zero_totals() -> dict[str, jax.Array]:
    """Initial accumulators of ``make_chunk``."""
    i0, f0 = jnp.zeros((), jnp.int32), jnp.float32(-jnp.inf)
    return {
        "traffic_overlaps": i0,
        "off_road_steps": i0,
        "max_off_road_m": f0,
        "max_rel_heading_rad": jnp.float32(0.0),
        "non_finite": i0,
        "incomplete_windows": i0,
        "episodes_ended": i0,
    }


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(
        Args,
        args=argv,
        prog="python -m benchmarks.fuzz_traffic",
        description=__doc__.split("\n")[0],
    )

    env, params = envs.make("highway")
    env = envs.AutoResetWrapper(env)
    key = jax.random.PRNGKey(args.seed)
    reset_key, key = jax.random.split(key)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(reset_key, args.num_envs), params
    )
    run = make_chunk(env, params, args.num_envs, args.chunk)
    totals = zero_totals()
    chunks = -(-args.steps // args.chunk)
    start = time.perf_counter()
    for i in range(chunks):
        state, totals = run(state, totals, jax.random.fold_in(key, i))
    totals = {k: float(np.asarray(v)) for k, v in jax.block_until_ready(totals).items()}
    seconds = time.perf_counter() - start
    total_steps = chunks * args.chunk * args.num_envs
    passed = (
        totals["traffic_overlaps"] == 0
        and totals["off_road_steps"] == 0
        and totals["non_finite"] == 0
        and totals["incomplete_windows"] == 0
    )
    rows = [
        ["simulation steps", f"{total_steps:,}"],
        ["episodes ended (auto-reset)", f"{int(totals['episodes_ended']):,}"],
        ["traffic–traffic overlapping pairs (target 0)", int(totals["traffic_overlaps"])],
        [
            f"env-steps with a traffic body > {OFF_ROAD_TOLERANCE_M} m beyond an edge (target 0)",
            int(totals["off_road_steps"]),
        ],
        ["largest reach beyond an edge (m; < 0 is inside)", round(totals["max_off_road_m"], 3)],
        [
            "largest traffic heading off the lane (deg)",
            round(np.degrees(totals["max_rel_heading_rad"]), 2),
        ],
        ["non-finite values (target 0)", int(totals["non_finite"])],
        ["overlap windows not provably complete", int(totals["incomplete_windows"])],
        ["wall clock (s, incl. compile)", round(seconds, 1)],
    ]
    print_table("Simulator fuzz (adversarial ego actions, auto-reset)", ["measure", "value"], rows)
    write_result(
        args.out,
        {
            "num_envs": args.num_envs,
            "steps_per_env": chunks * args.chunk,
            "total_steps": total_steps,
            "seed": args.seed,
            "off_road_tolerance_m": OFF_ROAD_TOLERANCE_M,
            "totals": totals,
            "seconds": seconds,
            "passed": passed,
        },
    )
    print("PASS" if passed else "FAIL: an invariant was violated")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
