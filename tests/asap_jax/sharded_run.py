"""Runs in a subprocess with two forced host devices (see test_train_sharding.py): trains the
same seeds on one and on two devices and prints what the test compares, as JSON."""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.testing.fakes import FAST_COMPILE, MAX_STEPS, PointMass
from asap_jax.training import TrainConfig, run
from asap_jax.training.sharding import is_sharded_like

CONFIG = TrainConfig(
    num_chunks=2,
    iterations_per_chunk=10,
    num_envs=2,
    batch_size=16,
    replay_capacity=500,
    min_replay_size=16,
    eval_episodes=4,
    eval_max_steps=MAX_STEPS,
    checkpoint_every_chunks=1,
)


def numbers(records):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]


def leaves(state):
    def leaf(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [leaf(x) for x in jax.tree.leaves(state)]


def records_close(a, b) -> bool:
    """Equal keys, and values within float32 rounding (the partitioned program may fuse
    differently)."""
    a, b = numbers(a), numbers(b)
    if [sorted(r) for r in a] != [sorted(r) for r in b]:
        return False
    for ra, rb in zip(a, b, strict=True):
        for k in ra:
            x = np.asarray(ra[k], dtype=np.float64)
            y = np.asarray(rb[k], dtype=np.float64)
            if not np.allclose(x, y, rtol=1e-4, atol=1e-5, equal_nan=True):
                return False
    return True


def max_diff(a, b):
    return max(float(np.max(np.abs(x - y), initial=0.0)) for x, y in zip(a, b, strict=True))


def main() -> dict:
    env = PointMass()
    sac = make_sac(SACConfig(hidden_sizes=(16,)), (2,), jnp.float32, 2)
    common = dict(progress=False, tensorboard=False, compiler_options=FAST_COMPILE)
    out: dict = {"device_count": jax.device_count()}
    tmp = Path(tempfile.mkdtemp())

    one, h1 = run(CONFIG, env, env.default_params, sac, seeds=[0, 1], devices=1, **common)
    two, h2 = run(
        CONFIG, env, env.default_params, sac, seeds=[0, 1], devices=2, run_dir=tmp / "s", **common
    )
    actor = jax.tree.leaves(two.agent.actor_params)[0]
    out["seeds"] = {
        "records_equal": numbers(h1.records) == numbers(h2.records),
        "records_close": records_close(h1.records, h2.records),
        "state_max_diff": max_diff(leaves(one), leaves(two)),
        "actor_spec": str(actor.sharding.spec),
        "actor_devices": len(actor.sharding.device_set),
        "placed": is_sharded_like(two, _placement(2, 2, True)),
    }
    # Resume the 2-device run's checkpoint on one device, two chunks further.
    longer = TrainConfig(**{**CONFIG.__dict__, "num_chunks": 4})
    full, hf = run(longer, env, env.default_params, sac, seeds=[0, 1], devices=1, **common)
    resumed, hr = run(
        longer,
        env,
        env.default_params,
        sac,
        seeds=[0, 1],
        devices=1,
        run_dir=tmp / "s",
        resume=True,
        **common,
    )
    out["resume_across_device_counts"] = {
        "records_close": records_close(hf.records, hr.records),
        "state_max_diff": max_diff(leaves(full), leaves(resumed)),
    }

    key = jax.random.key(3)
    one, h1 = run(CONFIG, env, env.default_params, sac, key=key, devices=1, **common)
    two, h2 = run(CONFIG, env, env.default_params, sac, key=key, devices=2, **common)
    out["envs"] = {
        "records_equal": numbers(h1.records) == numbers(h2.records),
        "state_max_diff": max_diff(leaves(one), leaves(two)),
        "obs_spec": str(two.obs.sharding.spec),
        "actor_spec": str(jax.tree.leaves(two.agent.actor_params)[0].sharding.spec),
        "placed": is_sharded_like(two, _placement(2, 1, False)),
    }
    assert str(PartitionSpec("seed")) == out["seeds"]["actor_spec"], out
    return out


def handover() -> dict:
    """With three devices: a one-seed run on two of them hands its agent to a three-seed run
    on all three (critic pretraining to the RL stage of a pipeline), as would a host copy."""
    env = PointMass()
    sac = make_sac(SACConfig(hidden_sizes=(16,)), (2,), jnp.float32, 2)
    common = dict(progress=False, tensorboard=False, compiler_options=FAST_COMPILE)
    first, _ = run(CONFIG, env, env.default_params, sac, key=jax.random.key(3), devices=2, **common)
    kw = dict(seeds=[0, 1, 2], devices=3, **common)
    a, ha = run(CONFIG, env, env.default_params, sac, init_state=first.agent, **kw)
    b, hb = run(CONFIG, env, env.default_params, sac, init_state=jax.device_get(first.agent), **kw)
    return {
        "device_count": jax.device_count(),
        "given_devices": len(jax.tree.leaves(first.agent)[0].sharding.device_set),
        "records_close": records_close(ha.records, hb.records),
        "state_max_diff": max_diff(leaves(a), leaves(b)),
    }


def _placement(devices, seeds, multi):
    from asap_jax.training.sharding import make_placement

    return make_placement(devices, num_seeds=seeds, num_envs=CONFIG.num_envs, multi=multi)


if __name__ == "__main__":
    json.dump(handover() if sys.argv[1:] == ["handover"] else main(), sys.stdout)
