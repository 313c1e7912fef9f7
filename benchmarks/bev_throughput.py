"""BEV observation throughput: full 200×200×5 observations per second against batch size.

    python -m benchmarks.bev_throughput [--scenario highway] [--batch-sizes 1 16 64 256] \
        [--repeats 5]

Measures, in one run on this machine:

* ``render_bev`` (jit + vmap) on states from ``envs.make("highway")`` resets, 64 vehicle slots ×
  3 frames, with the windowed scatter (the default) and the dense per-pixel method;
* ``env.step`` with the BEV observation (simulation + raster), vmapped;
* highway-env's image observation (``highway-v0``, ``GrayscaleObservation`` 200×200, stack 4,
  2 px/m so that the window spans the same 100 m, rendered by pygame with SDL's offscreen
  driver), each call rendering one new frame;

and prints a table and the ratio, and writes ``benchmarks/results/bev_throughput.json``.

With ``--scenario roundabout`` or ``intersection`` it times ``env.render_bev`` (jit + vmap, the
windowed scatter over the scenario's pre-rendered road images) on ``envs.make(scenario,
observation="bev")`` resets and ``env.step`` with the BEV observation, against highway-env's
``roundabout-v0`` / ``intersection-v0`` with the same image observation, and writes
``benchmarks/results/bev_throughput_<scenario>.json``. Compile time is reported apart; every
timing blocks until the result is ready and is repeated.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import envs
from benchmarks.common import run_times, time_jitted, write_result
from envs import raster

RESULTS = Path(__file__).resolve().parent / "results" / "bev_throughput.json"
RENDER_ROW = "render_bev (window)"  # the row the ratio to highway-env is taken from
DENSE_MAX_BATCH = 64  # the dense method needs N·S² work per observation; larger batches only wait


@dataclasses.dataclass(frozen=True)
class Args:
    """Options of the BEV throughput benchmark."""

    scenario: Literal["highway", "roundabout", "intersection"] = "highway"
    """which env (and highway-env peer) to measure"""
    batch_sizes: tuple[int, ...] = (1, 16, 64, 256)
    """observations per call, one row each"""
    repeats: int = 5
    """timing repeats per row"""
    min_seconds: float = 1.0
    """seconds per repeat"""
    skip_highway_env: bool = False
    """do not measure highway-env's image observation"""
    out: Path | None = None
    """JSON result file (default: benchmarks/results/bev_throughput.json for the highway,
    bev_throughput_<scenario>.json otherwise)"""

    def __post_init__(self) -> None:
        if not self.batch_sizes or min(self.batch_sizes) < 1:
            raise ValueError(f"--batch-sizes needs values >= 1, got {self.batch_sizes}")
        if self.repeats < 1 or self.min_seconds < 0:
            raise ValueError("--repeats must be >= 1 and --min-seconds >= 0")

    @property
    def out_path(self) -> Path:
        if self.out is not None:
            return self.out
        if self.scenario == "highway":
            return RESULTS
        return RESULTS.with_name(f"bev_throughput_{self.scenario}.json")


def _compile_and_time(fn, args, batch: int, repeats: int, min_seconds: float) -> dict[str, Any]:
    """Compile time and observations (or steps) per second of ``fn(*args)`` over a batch."""
    timing = time_jitted(fn, *args, repeats=repeats, min_seconds=min_seconds)
    return {
        "compile_s": timing.compile_s,
        "per_s_median": batch / timing.run_s_median,
        "per_s_min": batch / timing.run_s_max,
        "per_s_max": batch / timing.run_s_min,
    }


def bench_bev(
    batch_sizes: list[int], repeats: int, min_seconds: float, scenario: str = "highway"
) -> list[dict[str, Any]]:
    env, params = envs.make(scenario, observation="bev")
    if scenario != "highway":
        # Build the lazily made road images outside any trace: built inside the first jit (the
        # render), a later ``lower(...).compile()`` of the step fails with "Computation compiled
        # for N inputs but called with M".
        env.road_images  # noqa: B018
    rows = []
    for batch in batch_sizes:
        keys = jax.random.split(jax.random.PRNGKey(batch), batch)
        states = jax.jit(jax.vmap(env.reset_state, in_axes=(0, None)))(keys, params)
        if scenario != "highway":
            # The junction env renders its own road plane; the window method only.
            render = jax.jit(jax.vmap(env.render_bev))
            row = {"what": RENDER_ROW, "batch": batch}
            row.update(_compile_and_time(render, (states,), batch, repeats, min_seconds))
            rows.append(row)
            print(_format_row(row), flush=True)
        for method in ("window", "dense") if scenario == "highway" else ():
            if method == "dense" and batch > DENSE_MAX_BATCH:
                continue
            render = jax.jit(
                jax.vmap(functools.partial(raster.render_bev, env.config, method=method))
            )
            row = {"what": f"render_bev ({method})", "batch": batch}
            row.update(_compile_and_time(render, (states,), batch, repeats, min_seconds))
            rows.append(row)
            print(_format_row(row), flush=True)
        step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
        actions = jnp.tile(jnp.array([0.0, 0.5]), (batch, 1))
        row = {"what": "env.step + BEV obs", "batch": batch}
        row.update(
            _compile_and_time(step, (keys, states, actions, params), batch, repeats, min_seconds)
        )
        rows.append(row)
        print(_format_row(row), flush=True)
    return rows


def bench_highway_env(
    repeats: int, min_seconds: float, env_id: str = "highway-v0"
) -> dict[str, Any]:
    # SDL's "offscreen" driver renders without a display. highway-env's EnvViewer turns drawing
    # off altogether under the "dummy" driver, which would time black frames.
    os.environ["SDL_VIDEODRIVER"] = "offscreen"
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import gymnasium
    import highway_env  # noqa: F401  (registers highway-v0)

    config = {
        "observation": {
            "type": "GrayscaleObservation",
            "observation_shape": (200, 200),
            "stack_size": 4,
            "weights": [0.2989, 0.5870, 0.1140],
            "scaling": 2.0,  # px/m: 200 px span 100 m, the BEV's window
        },
        "offscreen_rendering": True,
    }
    env = gymnasium.make(env_id, config=config)
    start = time.perf_counter()
    obs, _ = env.reset(seed=0)
    reset_s = time.perf_counter() - start
    observation_type = env.unwrapped.observation_type
    observe_times, _ = run_times(observation_type.observe, repeats=repeats, min_seconds=min_seconds)
    observe_rates = [1.0 / t for t in observe_times]
    step_rates = []
    for _ in range(repeats):
        calls, start = 0, time.perf_counter()
        while time.perf_counter() - start < min_seconds:
            _, _, terminated, truncated, _ = env.step(1)  # IDLE (DiscreteMetaAction)
            calls += 1
            if terminated or truncated:
                env.reset()
        step_rates.append(calls / (time.perf_counter() - start))
    env.close()
    mean_pixel = float(observation_type.obs[-1].mean())
    if mean_pixel == 0.0:
        raise RuntimeError("highway-env rendered black frames; its timing would be meaningless.")
    return {
        "what": f"highway-env {env_id} GrayscaleObservation 200x200x4",
        "observation_shape": list(obs.shape),
        "bytes_per_observation": int(obs.nbytes),
        "first_reset_s": reset_s,
        "observe_per_s_median": statistics.median(observe_rates),
        "observe_per_s_min": min(observe_rates),
        "observe_per_s_max": max(observe_rates),
        "step_per_s_median": statistics.median(step_rates),
        # A black frame would mean the offscreen renderer drew nothing (a known headless issue).
        "mean_pixel_of_last_frame": mean_pixel,
    }


def _format_row(row: dict[str, Any]) -> str:
    return (
        f"{row['what']:<24} {row['batch']:>6} {row['compile_s']:>10.2f} "
        f"{row['per_s_median']:>12,.0f} {row['per_s_min']:>10,.0f} {row['per_s_max']:>10,.0f}"
    )


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(
        Args,
        args=argv,
        prog="python -m benchmarks.bev_throughput",
        description=__doc__.splitlines()[0],
    )

    env, params = envs.make(args.scenario, observation="bev")
    obs_shape = env.observation_shape
    bytes_per_obs = int(np.prod(obs_shape)) * np.dtype(np.uint8).itemsize
    state = env.reset_state(jax.random.PRNGKey(0), params)
    bytes_per_state = sum(int(x.nbytes) for x in jax.tree_util.tree_leaves(state))
    max_vehicles = getattr(env, "max_vehicles", None) or env.config.max_vehicles
    print(f"scenario {args.scenario}: {env!r}")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPU cores")
    print(
        f"BEV {obs_shape} uint8: {bytes_per_obs:,} bytes per observation "
        f"(float32 as in the original: {4 * bytes_per_obs:,}); "
        f"{max_vehicles} vehicle slots x 3 frames; the state it is rendered "
        f"from: {bytes_per_state:,} bytes"
    )
    header = (
        f"{'what':<24} {'batch':>6} {'compile s':>10} {'per s (med)':>12} {'min':>10} {'max':>10}"
    )
    print(header)
    print("-" * len(header))
    rows = bench_bev(list(args.batch_sizes), args.repeats, args.min_seconds, args.scenario)

    result: dict[str, Any] = {
        "command": " ".join(
            ["python", "-m", "benchmarks.bev_throughput", *(sys.argv[1:] if argv is None else argv)]
        ),
        "scenario": args.scenario,
        "vehicle_slots": max_vehicles,
        "observation_shape": list(obs_shape),
        "bytes_per_observation": bytes_per_obs,
        "bytes_per_env_state": bytes_per_state,
        "rows": rows,
    }
    best = max(r["per_s_median"] for r in rows if r["what"] == RENDER_ROW)
    single = (
        next(r["per_s_median"] for r in rows if r["what"] == RENDER_ROW and r["batch"] == 1)
        if 1 in args.batch_sizes
        else None
    )
    result["best_render_bev_per_s"] = best
    if not args.skip_highway_env:
        peer = bench_highway_env(args.repeats, args.min_seconds, f"{args.scenario}-v0")
        result["highway_env"] = peer
        result["ratio_best_vs_highway_env_observe"] = best / peer["observe_per_s_median"]
        print(
            f"{peer['what']:<42} observe(): {peer['observe_per_s_median']:,.1f}/s "
            f"(min {peer['observe_per_s_min']:,.1f}, max {peer['observe_per_s_max']:,.1f}); "
            f"env.step: {peer['step_per_s_median']:,.1f}/s; mean pixel "
            f"{peer['mean_pixel_of_last_frame']:.0f}"
        )
        ratio = result["ratio_best_vs_highway_env_observe"]
        print(f"ratio, best render_bev batch vs highway-env observe(): {ratio:,.1f}x")
        if single is not None:
            result["ratio_batch1_vs_highway_env_observe"] = single / peer["observe_per_s_median"]
            print(f"ratio at batch 1: {result['ratio_batch1_vs_highway_env_observe']:,.1f}x")
    write_result(args.out_path, result)


if __name__ == "__main__":
    main()
