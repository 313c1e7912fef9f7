"""How well the junction expert drives: outcomes of scripted roll-outs to the time limit.

    python -m benchmarks.junction_expert [--scenarios roundabout intersection]
        [--episodes 128] [--noise-std 0.1] [--seed 7]

Runs ``envs.junction.expert.expert_step`` in control space for ``--episodes`` vmapped episodes
per scenario at the default traffic density, each until it ends (at the latest its time limit,
route length / 4 m/s), with the demonstrations' action perturbation ``--noise-std``. Reports
success (arrived without a crash or leaving the road), collision, out of road and timeout
rates, and for the timed-out episodes the share of their time the ego stood still, waited
before a junction cluster, or followed a leader less than 10 m ahead (what kept it), and the
outcomes on each map of the bank. The overall outcomes are the issue's expert target (success
≥ 0.9, collision ≤ 0.05 over ≥ 200 episodes).
Results go to ``benchmarks/results/junction_expert.json``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import envs
from benchmarks.common import print_table, write_result
from envs.junction import expert as expert_lib

FOLLOW_M = 10.0  # a leader closer than this (bumper gap) counts as following


@dataclasses.dataclass(frozen=True)
class Args:
    """Roll the junction expert out in both lane-graph scenarios."""

    scenarios: tuple[str, ...] = ("roundabout", "intersection")
    """Scenarios to drive."""
    episodes: int = 128
    """Episodes per scenario (vmapped)."""
    noise_std: float = 0.1
    """Standard deviation of the expert's action perturbation (the demonstrations' 0.1)."""
    seed: int = 7
    """Seed of the episodes."""
    out: Path = Path("benchmarks/results/junction_expert.json")
    """JSON results."""


def roll_out(scenario: str, episodes: int, noise_std: float, seed: int) -> dict[str, float]:
    """Outcome rates and, for the timeouts, where the time went (shares of the episode)."""
    env, params = envs.make(scenario)
    expert = expert_lib.JunctionExpertConfig(noise_std=noise_std)
    keys = jax.random.split(jax.random.key(seed), episodes)
    reset_keys, run_keys = jax.vmap(jax.random.split, out_axes=1)(keys)
    states = jax.jit(jax.vmap(env.reset_state, (0, None)))(reset_keys, params)
    num_steps = int(np.max(np.asarray(states.time_limit)))  # every episode ends by then

    def episode(state, key):
        final, trace = expert_lib.drive(env, params, expert, state, key, num_steps)
        live, waiting = trace.live, trace.live & trace.info.waiting
        following = live & ~trace.info.waiting & (trace.info.leader_gap < FOLLOW_M)
        kept = jnp.stack([live, live & (trace.speed < 0.5), waiting, following], axis=1)
        return final, kept.sum(axis=0)

    start = time.perf_counter()
    final, kept = jax.block_until_ready(jax.jit(jax.vmap(episode))(states, run_keys))
    seconds = time.perf_counter() - start
    crashed, oor = np.asarray(final.crashed), np.asarray(final.out_of_road)
    arrived = np.asarray(final.arrived) & ~crashed & ~oor
    timeout = ~arrived & ~crashed & ~oor
    share = np.asarray(kept[:, 1:], np.float64) / np.maximum(np.asarray(kept[:, :1]), 1)
    stuck = share[timeout].mean(axis=0) if timeout.any() else np.full(3, np.nan)
    map_id = np.asarray(states.map_id)
    by_map = {
        str(m): {
            "episodes": int(np.sum(map_id == m)),
            "success": float(arrived[map_id == m].mean()),
            "collision": float(crashed[map_id == m].mean()),
            "out_of_road": float((oor & ~crashed)[map_id == m].mean()),
            "timeout": float(timeout[map_id == m].mean()),
        }
        for m in np.unique(map_id)
    }
    return {
        "episodes": episodes,
        "noise_std": noise_std,
        "success": float(arrived.mean()),
        "collision": float(crashed.mean()),
        "out_of_road": float((oor & ~crashed).mean()),
        "timeout": float(timeout.mean()),
        "timeout_stopped": float(stuck[0]),
        "timeout_waiting": float(stuck[1]),
        "timeout_following": float(stuck[2]),
        "seconds": seconds,
        "by_map": by_map,
    }


def main(argv: Sequence[str] | None = None) -> dict:
    args = tyro.cli(Args, args=argv)
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}.")
    results = {s: roll_out(s, args.episodes, args.noise_std, args.seed) for s in args.scenarios}
    rows = [
        [
            s,
            r["episodes"],
            r["noise_std"],
            r["success"],
            r["collision"],
            r["out_of_road"],
            r["timeout"],
            f"{r['timeout_stopped']:.2f} / {r['timeout_waiting']:.2f} / "
            f"{r['timeout_following']:.2f}",
        ]
        for s, r in results.items()
    ]
    print_table(
        "Junction expert (scripted roll-outs to the time limit)",
        [
            "scenario",
            "episodes",
            "noise σ",
            "success",
            "collision",
            "out of road",
            "timeout",
            "timeouts: stopped / waiting / following",
        ],
        rows,
    )
    print_table(
        "By map (bank map id)",
        ["scenario", "map", "episodes", "success", "collision", "out of road", "timeout"],
        [
            [s, m, b["episodes"], b["success"], b["collision"], b["out_of_road"], b["timeout"]]
            for s, r in results.items()
            for m, b in r["by_map"].items()
        ],
    )
    write_result(args.out, {"args": dataclasses.asdict(args), "results": results})
    return results


if __name__ == "__main__":
    main()
