"""Safety and step cost of the lane-graph traffic of the roundabout and intersection scenarios.

    python -m benchmarks.graph_traffic [--num-envs 64] [--steps 3000] [--bench --bench-envs 1024]

Spawns traffic (``spawn_graph_traffic``) on the maps of each scenario's bank (env e uses map
e mod num_maps and its own key), with no ego, and runs ``step_graph_traffic`` for ``--steps``
steps with each junction rule (``"yield"`` and ``"none"``). Per scenario and rule it reports:
traffic–traffic oriented-box overlaps (vehicle pairs summed over steps, steps with any, and the
rate per valid vehicle-step), the longest standstill of any vehicle, how many vehicles stood
still longer than 30 s, and the mean valid vehicles at the start and at the end. Each vehicle is
tested against its ``NEIGHBOURS`` nearest others (farther ones cannot touch).

``--bench`` adds the jitted step cost in µs per env-step at ``--bench-envs`` envs, against the
highway's ``envs.traffic.step_traffic`` with the same vehicle count, in the same process. Results
go to ``benchmarks/results/graph_traffic.json``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks.common import print_table, time_jitted, write_result
from envs.geometry import boxes_overlap
from envs.highway.config import default_params
from envs.lanegraph.bank import BankConfig, generate_maps, pack_bank
from envs.lanegraph.traffic import GraphTrafficConfig, spawn_graph_traffic
from envs.lanegraph.traffic_step import step_graph_traffic
from envs.lanegraph.traffic_tables import build_traffic_tables

DEADLOCK_S = 30.0
NEIGHBOURS = 6  # nearest vehicles per vehicle tested for overlap (the rest are farther apart)
RESULTS = Path("benchmarks/results/graph_traffic.json")
Scenario = Literal["roundabout", "intersection"]
Rule = Literal["yield", "none"]


@dataclasses.dataclass(frozen=True)
class Args:
    """Options of the graph-traffic benchmark."""

    num_envs: int = 64
    """parallel environments per scenario and rule"""
    steps: int = 3000
    """simulation steps (0.1 s each)"""
    seed: int = 0
    """PRNG seed of the spawns"""
    scenarios: tuple[Scenario, ...] = ("roundabout", "intersection")
    """scenarios to run"""
    rules: tuple[Rule, ...] = ("yield", "none")
    """junction rules to run"""
    bench: bool = False
    """also time the step against the highway's step_traffic"""
    bench_envs: int = 1024
    """environments of the timing"""
    repeats: int = 5
    """timing repeats"""
    out: Path = RESULTS
    """JSON result file"""

    def __post_init__(self) -> None:
        if self.num_envs < 1 or self.steps < 1 or self.bench_envs < 1 or self.repeats < 1:
            raise ValueError("--num-envs, --steps, --bench-envs and --repeats must be >= 1")
        if not self.scenarios or not self.rules:
            raise ValueError("--scenarios and --rules need at least one value")


def overlap_pairs(t) -> jax.Array:
    """() int32 overlapping valid pairs, testing each vehicle's ``NEIGHBOURS`` nearest others."""
    n = t.x.shape[0]
    xy = jnp.stack([t.x, t.y], -1)
    dist = jnp.sum((xy[:, None] - xy[None]) ** 2, -1)
    dist = jnp.where(t.valid[:, None] & t.valid[None] & ~jnp.eye(n, dtype=bool), dist, jnp.inf)
    k = min(NEIGHBOURS, n - 1)
    neg, nb = jax.lax.top_k(-dist, k)
    box = jnp.stack([t.x, t.y, t.heading, t.length, t.width], -1)
    hit = boxes_overlap(box[:, None], box[nb]) & jnp.isfinite(neg)
    # Each unordered pair once, whether one or both found the other among their nearest.
    pairs = jnp.zeros((n, n), bool).at[jnp.arange(n)[:, None], nb].max(hit)
    return jnp.sum(jnp.triu(pairs | pairs.T, 1))


def make_rollout(bank, tables, params, num_vehicles: int, config: GraphTrafficConfig):
    """Jitted, vmapped ``(keys, map_ids, steps) -> (per-step outputs, stuck, spawned)``."""

    def rollout(key, map_id, steps: int):
        state = spawn_graph_traffic(key, bank, tables, map_id, num_vehicles, params, config=config)

        def body(carry, _):
            st, worst = carry
            st = step_graph_traffic(key, st, bank, tables, map_id, params, config=config)
            long_stop = st.valid & (st.stopped_time > DEADLOCK_S)
            out = (overlap_pairs(st), jnp.max(jnp.where(st.valid, st.stopped_time, 0.0)))
            return (st, worst | long_stop), (*out, jnp.sum(st.valid))

        init = (state, jnp.zeros((num_vehicles,), bool))
        (_, worst), out = jax.lax.scan(body, init, None, steps)
        return out, jnp.sum(worst), jnp.sum(state.valid)

    return jax.jit(jax.vmap(rollout, in_axes=(0, 0, None)), static_argnums=2)


def scenario_setup(scenario: str):
    """``(bank, tables, vehicle slots)`` of a scenario's default bank."""
    config = BankConfig(scenario=scenario)
    maps = generate_maps(config)
    bank = pack_bank(maps, config)
    tables = build_traffic_tables(maps)
    return bank, tables, max(tables.max_spawned, 1)


def fuzz(setup, scenario: str, rule: str, num_envs: int, steps: int, seed: int) -> dict[str, Any]:
    """Overlaps and standstills of ``num_envs`` traffic-only rollouts."""
    bank, tables, num_vehicles = setup
    params = default_params()
    run = make_rollout(bank, tables, params, num_vehicles, GraphTrafficConfig(junction_rule=rule))
    keys = jax.random.split(jax.random.key(seed), num_envs)
    map_ids = jnp.arange(num_envs, dtype=jnp.int32) % bank.num_maps
    t0 = time.perf_counter()
    (overlaps, max_stop, valid), stuck, spawned = jax.block_until_ready(run(keys, map_ids, steps))
    wall = time.perf_counter() - t0
    overlaps, valid, stuck = np.asarray(overlaps), np.asarray(valid), np.asarray(stuck)
    return {
        "scenario": scenario,
        "rule": rule,
        "envs": num_envs,
        "steps": steps,
        "vehicle_slots": num_vehicles,
        "spawned_mean": float(np.mean(spawned)),
        "valid_end_mean": float(valid[:, -1].mean()),
        "vehicle_steps": int(valid.sum()),
        "overlap_pairs": int(overlaps.sum()),
        "overlap_steps": int((overlaps > 0).sum()),
        "overlap_rate_per_vehicle_step": float(overlaps.sum() / max(valid.sum(), 1)),
        "max_stopped_s": float(np.max(max_stop)),
        "vehicles_stopped_over_30s": int(np.sum(stuck)),
        "envs_with_stop_over_30s": int(np.sum(stuck > 0)),
        "wall_s_incl_compile": wall,
    }


def bench(setups: dict, rules, num_envs: int, repeats: int) -> list[dict[str, Any]]:
    """µs per env-step of graph traffic and of the highway's ``step_traffic``, same N."""
    import envs
    from envs import road as road_lib
    from envs.traffic import step_traffic

    rows = []
    params = default_params()
    keys = jax.random.split(jax.random.key(0), num_envs)
    for scenario, (bank, tables, n) in setups.items():
        map_ids = jnp.arange(num_envs, dtype=jnp.int32) % bank.num_maps
        for rule in rules:
            cfg = GraphTrafficConfig(junction_rule=rule)

            def spawn(k, m, b=bank, t=tables, n=n, c=cfg):
                return spawn_graph_traffic(k, b, t, m, n, params, config=c)

            def step(k, s, m, b=bank, t=tables, c=cfg):
                return step_graph_traffic(k, s, b, t, m, params, config=c)

            state = jax.jit(jax.vmap(spawn))(keys, map_ids)
            timing = time_jitted(jax.jit(jax.vmap(step)), keys, state, map_ids, repeats=repeats)
            rows.append(_bench_row(f"graph {scenario} {rule}", scenario, rule, n, num_envs, timing))
        # The highway with the same vehicle count.
        env, hparams = envs.make("highway", max_vehicles=n)
        hstate = jax.jit(jax.vmap(env.reset_state, in_axes=(0, None)))(keys, hparams)
        c = env.config

        def hstep(s, c=c, hparams=hparams):
            ego_s, ego_d = road_lib.to_frenet(s.road, jnp.stack([s.ego.x, s.ego.y]))
            return step_traffic(
                c,
                hparams,
                s.road,
                s.lane_speeds,
                s.traffic,
                ego_s,
                ego_d,
                s.ego.speed,
                c.ego_length_m,
                c.ego_width_m,
            )

        timing = time_jitted(jax.jit(jax.vmap(hstep)), hstate, repeats=repeats)
        rows.append(_bench_row("highway step_traffic", scenario, None, n, num_envs, timing))
    return rows


def _bench_row(name, scenario, rule, n, num_envs, timing) -> dict[str, Any]:
    return {
        "name": name,
        "scenario": scenario,
        "rule": rule,
        "vehicle_slots": n,
        "envs": num_envs,
        "compile_s": timing.compile_s,
        "us_per_env_step": 1e6 * timing.run_s_min / num_envs,
        "us_per_env_step_median": 1e6 * timing.run_s_median / num_envs,
        "device": str(jax.devices()[0]),
    }


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(
        Args,
        args=argv,
        prog="python -m benchmarks.graph_traffic",
        description=__doc__.split("\n")[0],
    )
    setups = {s: scenario_setup(s) for s in args.scenarios}
    fuzz_rows = []
    for scenario in args.scenarios:
        for rule in args.rules:
            r = fuzz(setups[scenario], scenario, rule, args.num_envs, args.steps, args.seed)
            fuzz_rows.append(r)
            print(f"{scenario} {rule}: done in {r['wall_s_incl_compile']:.1f} s", flush=True)
    print_table(
        f"Graph traffic safety ({args.num_envs} envs x {args.steps} steps, no ego)",
        [
            "scenario",
            "rule",
            "slots",
            "valid start",
            "valid end",
            "overlap pairs",
            "steps with overlap",
            "overlaps / veh-step",
            "longest stop s",
            "vehicles stopped > 30 s",
        ],
        [
            [
                r["scenario"],
                r["rule"],
                r["vehicle_slots"],
                r["spawned_mean"],
                r["valid_end_mean"],
                r["overlap_pairs"],
                r["overlap_steps"],
                r["overlap_rate_per_vehicle_step"],
                r["max_stopped_s"],
                r["vehicles_stopped_over_30s"],
            ]
            for r in fuzz_rows
        ],
    )
    bench_rows = []
    if args.bench:
        bench_rows = bench(setups, args.rules, args.bench_envs, args.repeats)
        print_table(
            f"Traffic step cost ({args.bench_envs} envs, {jax.devices()[0]})",
            ["step", "vehicle slots", "compile s", "µs / env-step (min)", "µs / env-step (median)"],
            [
                [
                    r["name"],
                    r["vehicle_slots"],
                    r["compile_s"],
                    r["us_per_env_step"],
                    r["us_per_env_step_median"],
                ]
                for r in bench_rows
            ],
        )
    write_result(
        args.out,
        dict(
            benchmark="graph_traffic",
            command=" ".join(
                ["python", "-m", "benchmarks.graph_traffic"]
                + (sys.argv[1:] if argv is None else list(argv))
            ),
            deadlock_s=DEADLOCK_S,
            neighbours=NEIGHBOURS,
            fuzz=fuzz_rows,
            bench=bench_rows,
        ),
    )


if __name__ == "__main__":
    main()
