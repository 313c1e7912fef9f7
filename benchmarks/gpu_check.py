"""One prepared check of the GPU path, under 8 minutes: ``python -m benchmarks.gpu_check``.

On the accelerator JAX finds it measures, each compiled ahead of time and timed apart from the
compile:

1. highway simulation steps/s at ``--num-envs`` (4,096) auto-resetting environments
   (vector observation, random actions, ``--steps``-step scans);
2. full 200 × 200 × 5 BEV observations/s (``env.observe`` vmapped over ``--bev-batch`` states);
3. SAC updates/s with the paper's ConvQAC on 200 × 200 × 5 uint8 observations, batch 128, and
   with the shared ``patch`` encoder at 200 × 200 × 5 and 64 × 64 × 5;
4. one training chunk of the ``paper`` preset (3 seeds, scene replay, ConvQAC): seconds,
   decisions/s and updates/s.

and writes ``benchmarks/results/gpu_check.json`` with the device's name. ``--small`` shrinks
every size (64 envs, 32 × 32 BEV, batch 8, a chunk of 3 iterations of 2 envs and 1 update), so
that the script itself is checked on a CPU in 1.5 minutes. A part that fails is reported in the
table and the JSON, and the others still run.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import envs
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.skill_env import SkillEnv
from asap_jax.training import TrainConfig, compile_run
from asap_jax.types import Transition
from benchmarks.common import print_table, time_jitted, write_result
from benchmarks.env_throughput import make_rollout
from experiments.presets import preset
from experiments.stages import scene_replay

RESULTS = Path("benchmarks/results/gpu_check.json")


@dataclasses.dataclass(frozen=True)
class Args:
    """Options of the GPU check."""

    num_envs: int = 4096
    """environments of the simulator measurement"""
    steps: int = 100
    """simulation steps per timed scan"""
    bev_batch: int = 256
    """BEV observations per timed call"""
    batch_size: int = 128
    """SAC batch"""
    small: bool = False
    """tiny sizes, to check the script on a CPU"""
    out: Path = RESULTS
    """JSON result file"""


def simulator(num_envs: int, steps: int) -> dict:
    env, params = envs.make("highway")
    rollout = make_rollout(env, params, num_envs, steps)
    t = time_jitted(rollout, jax.random.PRNGKey(0), repeats=3)
    return {"compile_s": t.compile_s, "steps_per_s": num_envs * steps / t.run_s_median}


def bev(batch: int, size_px: int) -> dict:
    env, params = envs.make("highway", observation="bev", bev={"size_px": size_px})
    states = jax.vmap(env.reset_state, in_axes=(0, None))(
        jax.random.split(jax.random.PRNGKey(1), batch), params
    )
    observe = jax.jit(jax.vmap(env.observe, in_axes=(0, None)))
    t = time_jitted(observe, states, params, repeats=3)
    return {"compile_s": t.compile_s, "observations_per_s": batch / t.run_s_median}


def sac_updates(batch: int, size_px: int, architecture: str = "paper") -> dict:
    shape = (size_px, size_px, 5)
    sac = make_sac(SACConfig(architecture=architecture), shape, jnp.uint8, 4)
    state = sac.init(jax.random.PRNGKey(2))
    rng = np.random.default_rng(0)
    data = Transition(
        obs=jnp.asarray(rng.integers(0, 256, (batch, *shape), dtype=np.uint8)),
        action=jnp.asarray(rng.uniform(-1, 1, (batch, 4)), jnp.float32),
        reward=jnp.zeros((batch,), jnp.float32),
        next_obs=jnp.asarray(rng.integers(0, 256, (batch, *shape), dtype=np.uint8)),
        terminated=jnp.zeros((batch,), jnp.float32),
    )
    update = jax.jit(lambda s, b, k: sac.update(s, b, k)[0])
    t = time_jitted(update, state, data, jax.random.PRNGKey(3), repeats=3)
    return {"compile_s": t.compile_s, "updates_per_s": 1.0 / t.run_s_median}


def paper_chunk(small: bool) -> dict:
    cfg = preset("paper")
    if small:
        cfg = cfg.replace(
            env=cfg.env.replace(num_blocks=0, max_vehicles=48, bev=envs.BEVConfig(size_px=32)),
            train=dataclasses.replace(
                cfg.train,
                iterations_per_chunk=3,
                num_envs=2,
                updates_per_iteration=1,
                batch_size=8,
                replay_capacity=512,
                min_replay_size=4,
            ),
        )
    env, params = cfg.make_env()
    skill_env = envs.AutoResetWrapper(SkillEnv(env, skill=cfg.skill, horizon=cfg.horizon))
    sac = make_sac(cfg.sac, env.observation_shape, env.observation_dtype, skill_env.action_size)
    train: TrainConfig = dataclasses.replace(cfg.train, num_chunks=1, eval_every_chunks=0)
    programs = compile_run(
        train,
        skill_env,
        params,
        sac,
        num_seeds=cfg.num_seeds,
        compact=scene_replay(env, params, skill_env),
    )
    keys = jnp.stack([jax.random.key(s) for s in range(cfg.num_seeds)])
    state = programs.init(keys, None)
    start = time.perf_counter()
    compiled = programs.chunk.lower(state).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    state, _ = jax.block_until_ready(compiled(state))
    seconds = time.perf_counter() - start
    decisions = train.iterations_per_chunk * train.rollout_steps * train.num_envs * cfg.num_seeds
    updates = train.iterations_per_chunk * train.updates_per_iteration * cfg.num_seeds
    return {
        "compile_s": compile_s,
        "chunk_s": seconds,
        "decisions_per_s": decisions / seconds,
        "updates_per_s": updates / seconds,
        "bev_px": env.config.bev.size_px,
        "num_seeds": cfg.num_seeds,
    }


def main(args: Args) -> dict:
    device = jax.devices()[0]
    name = f"{device.platform}: {device.device_kind}"
    print(f"gpu_check on {name} ({len(jax.devices())} device(s))")
    small = args.small
    sac_batch = 8 if small else args.batch_size
    results = {}
    parts = (
        ("simulator", lambda: simulator(64 if small else args.num_envs, args.steps)),
        ("bev", lambda: bev(8 if small else args.bev_batch, 32 if small else 200)),
        ("sac_convqac", lambda: sac_updates(sac_batch, 32 if small else 200)),
        ("sac_patch_200", lambda: sac_updates(sac_batch, 32 if small else 200, "patch")),
        ("sac_patch_64", lambda: sac_updates(sac_batch, 16 if small else 64, "patch")),
        ("paper_chunk", lambda: paper_chunk(small)),
    )
    for part, measure in parts:
        start = time.perf_counter()
        try:
            results[part] = measure()
        except Exception as err:  # a failing part is reported, the others still run
            results[part] = {"error": f"{type(err).__name__}: {err}"}
        results[part]["wall_s"] = time.perf_counter() - start
        print(f"{part}: {results[part]}", flush=True)
    rows = []
    for part, r in results.items():
        figures = {k: v for k, v in r.items() if k.endswith("_per_s") or k == "chunk_s"}
        rows.append([part, r.get("compile_s", "-"), r.get("error", "") or str(figures)])
    print_table(f"GPU check on {name}", ["part", "compile s", "result"], rows)
    write_result(args.out, {"device": name, "small": small, "results": results})
    return results


if __name__ == "__main__":
    main(tyro.cli(Args))
