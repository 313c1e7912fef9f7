"""Skill recovery benchmark: batched JAX recovery against SciPy SLSQP, plus skill throughput.

Usage::

    python -m benchmarks.recovery [--num-segments 10000 --slsqp-subset 100 \\
        --out benchmarks/results/recovery.json]

Segments come from three sources, so that not everything lies on the skill manifold:

* ``generator``: random skills from the generator itself (exact round trips);
* ``lane_change``: synthetic lane changes (a logistic lateral profile over a speed profile that
  varies smoothly in time, with 2 cm position noise; heading and speed are derived from the
  noisy positions), cut with :func:`asap_jax.skills.segment_demonstration`;
* ``traffic``: tracks of the rule-driven traffic of ``envs.make("highway")`` with a zero ego
  action (skipped with a note when the environment is not importable).

For both semantics the same segments are solved by the batched JAX recovery (all of them, in
one call) and, on a random subset, by SciPy SLSQP as the paper and the released code do: two
starts (0, ±15°, 5 m/s), the original bounds, ``tol=1e-5``, finite-difference gradients, on the
reference semantics with a NumPy transcription of the original generator. The paper-semantics
SLSQP minimises the same loss as the JAX recovery (through the jitted JAX loss and its exact
gradient, which only helps SLSQP), from the analogous two starts. Compile time is reported
apart from the run time; every timing blocks until the results are ready and is the best of
``--repeats`` runs. Absolute numbers on a shared machine are noise: the ratios measured in the
same run are the result.
"""

from __future__ import annotations

import os

# XLA's CPU backend runs one vmapped program on one thread; exposing every core as a device and
# sharding the batch over them is how one jitted program uses the whole machine. Must happen
# before JAX is imported; an explicit XLA_FLAGS setting wins.
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + f" --xla_force_host_platform_device_count={os.cpu_count() or 1}"
    ).strip()

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from scipy import optimize

from asap_jax import skills
from asap_jax.skills import reference
from asap_jax.skills.reference import REFERENCE_CONFIG, REFERENCE_HIGH, REFERENCE_LOW
from asap_jax.testing import numpy_reference
from benchmarks.common import time_jitted, write_result
from benchmarks.recovery_data import (
    DT,
    HORIZON,
    generator_segments,
    lane_change_segments,
    to_reference_windows,
    traffic_segments,
)


@dataclasses.dataclass(frozen=True)
class Args:
    """Options of the skill recovery benchmark."""

    num_segments: int = 10000
    """segments solved by the JAX recovery (40% generator, 30% lane changes, 30% traffic)"""
    slsqp_subset: int = 100
    """random segments also solved by SciPy SLSQP, per semantics"""
    repeats: int = 3
    """timed repeats of each JAX call (the best counts)"""
    traffic_episodes: int = 16
    """highway episodes whose traffic tracks are cut into segments"""
    skill_batches: tuple[int, ...] = (1024, 16384)
    """batch sizes of the skill generation throughput rows"""
    seed: int = 0
    """seed of the data and the random starts"""
    out: Path = Path("benchmarks/results/recovery.json")
    """JSON result file"""

    def __post_init__(self) -> None:
        if self.num_segments < 10:
            raise ValueError("--num-segments must be >= 10 so that every source gets segments")
        if self.slsqp_subset < 1 or self.repeats < 1:
            raise ValueError("--slsqp-subset and --repeats must be >= 1")
        if self.traffic_episodes < 1 or not self.skill_batches or min(self.skill_batches) < 1:
            raise ValueError("need --traffic-episodes >= 1 and --skill-batches values >= 1")


# --------------------------------------------------------------------------------------------
# SciPy SLSQP baselines.


def slsqp_reference(windows: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The original recovery: SLSQP, 2 starts, original bounds, tol 1e-5, v0 re-derived."""
    bounds = list(zip(REFERENCE_LOW, REFERENCE_HIGH, strict=True))
    params, costs = [], []
    start = time.perf_counter()
    for ref in windows.astype(np.float64):
        v0 = float(np.clip(np.sqrt(ref[0, 2] ** 2 + ref[0, 3] ** 2), 0.1, 9.9))

        def cost(u, ref=ref, v0=v0):
            return numpy_reference.l1_cost(numpy_reference.generate(u[0], u[1], v0, u[2]), ref)

        best = None
        for yaw0 in (15.0, -15.0):
            res = optimize.minimize(
                cost, np.array([0.0, yaw0, 5.0]), method="SLSQP", bounds=bounds, tol=1e-5
            )
            if best is None or res.fun < best.fun:
                best = res
        p = best.x.copy()
        p[2] = np.clip(p[2], v0 - 2 * HORIZON, v0 + 2 * HORIZON)
        params.append(p)
        costs.append(best.fun)
    return np.array(params), np.array(costs), time.perf_counter() - start


def slsqp_paper(
    space: skills.SkillSpace, config: skills.RecoveryConfig, data: dict
) -> tuple[np.ndarray, float]:
    """SLSQP on the paper semantics with the JAX recovery's loss; returns (theta, seconds)."""
    segments, v0s, a0s = data["segments"], data["v0"], data["a0"]

    def loss(theta, segment, v0, a0):
        traj = skills.generate(space, theta, v0, a0)
        dh = traj[:, 2] - segment[:, 2]
        dh = jnp.arctan2(jnp.sin(dh), jnp.cos(dh))
        err = (
            jnp.sum((traj[:, :2] - segment[:, :2]) ** 2)
            + jnp.sum((config.heading_weight_m_per_rad * dh) ** 2)
            + jnp.sum((config.speed_weight_s * (traj[:, 3] - segment[:, 3])) ** 2)
        )
        return err

    value_and_grad = jax.jit(jax.value_and_grad(loss))
    value_and_grad(jnp.zeros(4), segments[0], v0s[0], a0s[0])  # compile outside the timing
    bounds = list(zip(space.low, space.high, strict=True))
    thetas = []
    start = time.perf_counter()
    for segment, v0, a0 in zip(segments, v0s, a0s, strict=True):

        def fun(theta, segment=segment, v0=v0, a0=a0):
            value, grad = value_and_grad(jnp.asarray(theta, jnp.float32), segment, v0, a0)
            return float(value), np.asarray(grad, np.float64)

        best = None
        for phi0 in (math.radians(15.0), -math.radians(15.0)):
            # ftol is absolute: the squared-metre loss is ~1e-4 near the optimum, so the
            # original tol=1e-5 would stop SLSQP early; 1e-10 lets it reach its floor.
            res = optimize.minimize(
                fun,
                np.array([0.0, phi0, 5.0, 0.0]),
                jac=True,
                method="SLSQP",
                bounds=bounds,
                tol=1e-10,
            )
            if best is None or res.fun < best.fun:
                best = res
        thetas.append(np.clip(best.x, space.low, space.high))
    return np.array(thetas), time.perf_counter() - start


# --------------------------------------------------------------------------------------------
# Measurement helpers.


def _shard_batch(*arrays: np.ndarray) -> tuple[int, list[jax.Array]]:
    """Pads the leading axis to a multiple of the device count and shards it over devices."""
    devices = jax.devices()
    n = arrays[0].shape[0]
    padded = -(-n // len(devices)) * len(devices)
    sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
    out = []
    for a in arrays:
        a = np.concatenate([a, np.repeat(a[-1:], padded - n, axis=0)]) if padded > n else a
        out.append(jax.device_put(jnp.asarray(a), sharding))
    return n, out


def _stats(values: np.ndarray) -> dict[str, float]:
    values = np.asarray(values, np.float64)
    return {
        "mean": float(values.mean()),
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
        "max": float(values.max()),
    }


def _paper_position_error(space, theta, data) -> np.ndarray:
    gen = jax.jit(jax.vmap(lambda t, v, a: skills.generate(space, t, v, a)))
    traj = np.asarray(gen(jnp.asarray(theta, jnp.float32), data["v0"], data["a0"]))
    return np.linalg.norm(traj[..., :2] - data["segments"][..., :2], axis=-1).mean(-1)


def _reference_errors(params: np.ndarray, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v0 = np.clip(np.hypot(windows[:, 0, 2], windows[:, 0, 3]), 0.1, 9.9)
    p = jnp.asarray(params, jnp.float32)
    gen = jax.jit(jax.vmap(reference.generate))(p[:, 0], p[:, 1], jnp.asarray(v0), p[:, 2])
    gen = np.asarray(gen)
    pos = np.linalg.norm(gen[..., :2] - windows[..., :2], axis=-1).mean(-1)
    diff = gen - windows
    l1 = (
        np.linalg.norm(diff[..., :2], axis=-1).sum(-1)
        + np.abs(diff[..., 2]).sum(-1)
        + np.abs(diff[..., 3]).sum(-1)
    )
    return pos, l1


def skill_throughput(space: skills.SkillSpace, batches: list[int], repeats: int) -> list[dict]:
    rows = []
    paper_fn = jax.jit(jax.vmap(lambda t, v, a: skills.generate(space, t, v, a)))
    ref_fn = jax.jit(jax.vmap(reference.generate))
    for batch in batches:
        key = jax.random.key(batch)
        action = jax.random.uniform(key, (batch, 4), minval=-1.0, maxval=1.0)
        theta = jax.vmap(lambda a: skills.to_physical(space, a))(action)
        v0 = 5.0 * (action[:, 0] + 1.0)
        timing = time_jitted(paper_fn, theta, v0, action[:, 1], repeats=repeats)
        compile_s, run_s = timing.compile_s, timing.run_s_min
        rows.append(
            {
                "semantics": "paper",
                "batch": batch,
                "compile_s": compile_s,
                "run_s": run_s,
                "skills_per_s": batch / run_s,
            }
        )
        lat, yaw, v1 = 5.0 * action[:, 0], 30.0 * action[:, 1], 5.0 * (action[:, 2] + 1.0)
        timing = time_jitted(ref_fn, lat, yaw, v0, v1, repeats=repeats)
        compile_s, run_s = timing.compile_s, timing.run_s_min
        rows.append(
            {
                "semantics": "reference",
                "batch": batch,
                "compile_s": compile_s,
                "run_s": run_s,
                "skills_per_s": batch / run_s,
            }
        )
    return rows


# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(
        Args,
        args=argv,
        prog="python -m benchmarks.recovery",
        description=__doc__.split("\n\n")[0],
    )

    space = skills.SkillSpace(horizon=HORIZON, dt=DT)
    config = skills.RecoveryConfig()
    rng = np.random.default_rng(args.seed)
    key = jax.random.key(args.seed)
    gen_key, traffic_key, rec_key = jax.random.split(key, 3)

    # 1. Segments: 40% generator, 30% lane changes, 30% traffic (lane changes if no env).
    n = args.num_segments
    n_gen = int(0.4 * n)
    n_traffic = int(0.3 * n)
    traffic, traffic_note = traffic_segments(traffic_key, n_traffic, args.traffic_episodes)
    n_traffic = 0 if traffic is None else len(traffic["segments"])
    parts = {
        "generator": generator_segments(gen_key, space, n_gen),
        "lane_change": lane_change_segments(rng, n - n_gen - n_traffic),
    }
    if traffic is not None:
        parts["traffic"] = traffic
    names = list(parts)
    source = np.concatenate([np.full(len(parts[k]["segments"]), i) for i, k in enumerate(names)])
    data = {
        f: np.concatenate([parts[k][f] for k in names]).astype(np.float32)
        for f in ("segments", "v0", "a0")
    }
    counts = ", ".join(f"{k}={len(parts[k]['segments'])}" for k in names)
    print(f"segments: {len(source)} ({counts})")
    print(f"traffic: {traffic_note}")
    subset = np.sort(
        rng.choice(len(source), size=min(args.slsqp_subset, len(source)), replace=False)
    )

    results: dict[str, Any] = {
        "num_segments": len(source),
        "sources": {k: len(parts[k]["segments"]) for k in names},
        "traffic_note": traffic_note,
        "slsqp_subset": len(subset),
        "config": {k: getattr(config, k) for k in config.__dataclass_fields__},
        "reference_config": {k: getattr(REFERENCE_CONFIG, k) for k in config.__dataclass_fields__},
    }

    # 2. Paper semantics: JAX on everything, SLSQP on the subset.
    results["paper"] = bench_paper(
        space, config, data, source, names, subset, rec_key, args.repeats
    )

    # 3. Reference semantics: windows [x, y, speed, yaw_deg]; generator part re-made with the
    # reference generator so it lies on that manifold; v0 re-derived as in the original.
    results["reference"] = bench_reference(
        jax.random.fold_in(gen_key, 1), n_gen, data, source, names, rng, args, rec_key
    )

    # 4. Skill generation throughput.
    results["skill_throughput"] = skill_throughput(space, list(args.skill_batches), args.repeats)

    _print_tables(results)
    write_result(args.out, results)
    return results


def bench_paper(
    space: skills.SkillSpace,
    config: skills.RecoveryConfig,
    data: dict[str, np.ndarray],
    source: np.ndarray,
    names: list[str],
    subset: np.ndarray,
    key: jax.Array,
    repeats: int,
) -> dict[str, Any]:
    """Paper semantics: the JAX recovery on every segment, SLSQP on ``subset``."""
    sub = {f: v[subset] for f, v in data.items()}
    recover_batch = skills.make_recovery(space, config)
    _, sharded = _shard_batch(data["segments"], data["v0"], data["a0"])
    timing = time_jitted(recover_batch, *sharded, key, repeats=repeats)
    compile_s, run_s = timing.compile_s, timing.run_s_min
    jax_err = np.asarray(timing.result.error)[: len(source)]
    slsqp_theta, slsqp_s = slsqp_paper(space, config, sub)
    slsqp_err = _paper_position_error(space, slsqp_theta, sub)
    paper_res = {
        "jax": {
            "compile_s": compile_s,
            "run_s": run_s,
            "segments_per_s": len(source) / run_s,
            "position_error_m": _stats(jax_err),
            "position_error_m_by_source": {
                k: _stats(jax_err[source == i]) for i, k in enumerate(names)
            },
            "position_error_m_subset": _stats(jax_err[subset]),
        },
        "slsqp": {
            "run_s": slsqp_s,
            "segments_per_s": len(subset) / slsqp_s,
            "position_error_m_subset": _stats(slsqp_err),
        },
    }
    paper_res["speed_ratio"] = (
        paper_res["jax"]["segments_per_s"] / paper_res["slsqp"]["segments_per_s"]
    )
    return paper_res


def bench_reference(
    gen_key: jax.Array,
    n_gen: int,
    data: dict[str, np.ndarray],
    source: np.ndarray,
    names: list[str],
    rng: np.random.Generator,
    args: Args,
    key: jax.Array,
) -> dict[str, Any]:
    """Reference semantics: ``n_gen`` fresh reference skills plus the other sources' segments
    as windows, the JAX recovery on all of them, SLSQP on a random ``args.slsqp_subset``."""
    kp = jax.random.uniform(gen_key, (n_gen, 4))
    lo, hi = jnp.asarray(REFERENCE_LOW), jnp.asarray(REFERENCE_HIGH)
    p = lo + kp[:, :3] * (hi - lo)
    v0_ref = 0.1 + 9.8 * kp[:, 3]
    ref_gen = np.asarray(jax.jit(jax.vmap(reference.generate))(p[:, 0], p[:, 1], v0_ref, p[:, 2]))
    off = source != names.index("generator")
    windows = np.concatenate(
        [ref_gen, to_reference_windows(data["segments"][off], data["v0"][off])]
    ).astype(np.float32)
    ref_source = np.concatenate([source[~off], source[off]])
    ref_recover = skills.make_reference_recovery()
    _, (windows_sh,) = _shard_batch(windows)
    # v0=None: re-derived from each window as in the original.
    timing = time_jitted(ref_recover, windows_sh, None, key, repeats=args.repeats)
    compile_s, run_s = timing.compile_s, timing.run_s_min
    ref_params = np.asarray(timing.result[0])[: len(windows)]
    ref_pos, ref_l1 = _reference_errors(ref_params, windows)
    sub_ref = np.sort(
        rng.choice(len(windows), size=min(args.slsqp_subset, len(windows)), replace=False)
    )
    slsqp_params, slsqp_cost, slsqp_s = slsqp_reference(windows[sub_ref])
    slsqp_pos, slsqp_l1 = _reference_errors(slsqp_params, windows[sub_ref])
    ref_res = {
        "jax": {
            "compile_s": compile_s,
            "run_s": run_s,
            "segments_per_s": len(windows) / run_s,
            "position_error_m": _stats(ref_pos),
            "l1_cost": _stats(ref_l1),
            "l1_cost_by_source": {k: _stats(ref_l1[ref_source == i]) for i, k in enumerate(names)},
            "position_error_m_subset": _stats(ref_pos[sub_ref]),
            "l1_cost_subset": _stats(ref_l1[sub_ref]),
        },
        "slsqp": {
            "run_s": slsqp_s,
            "segments_per_s": len(sub_ref) / slsqp_s,
            "position_error_m_subset": _stats(slsqp_pos),
            "l1_cost_subset": _stats(slsqp_l1),
        },
    }
    ref_res["speed_ratio"] = ref_res["jax"]["segments_per_s"] / ref_res["slsqp"]["segments_per_s"]
    return ref_res


def _print_tables(results: dict) -> None:
    print()
    print(
        f"{'semantics':<10} {'method':<7} {'segments':>8} {'compile s':>9} {'seg/s':>10} "
        f"{'ratio':>8}  {'pos err mean/median/p95 (cm) on SLSQP subset':<44} {'L1 mean':>8}"
    )
    for sem in ("paper", "reference"):
        r = results[sem]
        for method in ("jax", "slsqp"):
            m = r[method]
            e = m["position_error_m_subset"]
            l1 = m.get("l1_cost_subset", {}).get("mean", float("nan"))
            count = results["num_segments"] if method == "jax" else results["slsqp_subset"]
            compile_s = f"{m['compile_s']:.1f}" if "compile_s" in m else "-"
            ratio = f"{r['speed_ratio']:.0f}x" if method == "jax" else "1x"
            err = f"{100 * e['mean']:.2f} / {100 * e['median']:.2f} / {100 * e['p95']:.2f}"
            print(
                f"{sem:<10} {method:<7} {count:>8} {compile_s:>9} {m['segments_per_s']:>10.1f} "
                f"{ratio:>8}  {err:<44} {l1:>8.4f}"
            )
    print()
    print("JAX error on all segments by source, mean / median / p95 position error (cm):")
    for src, e in results["paper"]["jax"]["position_error_m_by_source"].items():
        print(
            f"  paper     {src:<12} {100 * e['mean']:.3f} / {100 * e['median']:.3f} / "
            f"{100 * e['p95']:.3f}"
        )
    for src, e in results["reference"]["jax"]["l1_cost_by_source"].items():
        print(f"  reference {src:<12} L1 cost {e['mean']:.4f} / {e['median']:.4f} / {e['p95']:.4f}")
    print()
    print(f"{'semantics':<10} {'batch':>6} {'compile s':>9} {'skills/s':>12}")
    for row in results["skill_throughput"]:
        print(
            f"{row['semantics']:<10} {row['batch']:>6} {row['compile_s']:>9.2f} "
            f"{row['skills_per_s']:>12.0f}"
        )


if __name__ == "__main__":
    main()
