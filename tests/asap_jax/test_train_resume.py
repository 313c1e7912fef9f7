"""Resume of a training run from its orbax checkpoints: exact after SIGINT, refused under another
configuration, and falling back from a corrupt newest checkpoint (the checkpoint module itself
is tested in test_checkpoint.py)."""

from __future__ import annotations

import os
import signal

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax import checkpoint as ckpt
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.metrics_log import read_jsonl
from asap_jax.policy import actor_template
from asap_jax.testing.fakes import FAST_COMPILE, MAX_STEPS, PointMass
from asap_jax.training import TrainConfig, run

CONFIG = TrainConfig(
    num_chunks=4,
    iterations_per_chunk=10,
    num_envs=2,
    batch_size=16,
    replay_capacity=500,
    min_replay_size=16,
    eval_episodes=4,
    eval_max_steps=MAX_STEPS,
    checkpoint_every_chunks=3,
)


def _reproducible(records):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]


def _as_numpy(state):
    def leaf(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return jax.tree.map(leaf, state)


def test_interrupted_and_resumed_run_equals_an_uninterrupted_run(tmp_path):
    env = PointMass()
    sac = make_sac(SACConfig(hidden_sizes=(16,)), (2,), jnp.float32, 2)
    common = dict(
        key=jax.random.key(0), progress=False, tensorboard=False, compiler_options=FAST_COMPILE
    )
    full_state, full = run(CONFIG, env, env.default_params, sac, run_dir=tmp_path / "a", **common)

    def interrupt_after_chunk_2(record):
        if record["chunk"] == 2:
            os.kill(os.getpid(), signal.SIGINT)

    _, part = run(
        CONFIG,
        env,
        env.default_params,
        sac,
        run_dir=tmp_path / "b",
        callback=interrupt_after_chunk_2,
        **common,
    )
    assert part.interrupted and len(part.records) == 2
    assert ckpt.latest_checkpoint(tmp_path / "b" / "checkpoints").name == "chunk_00000002"

    resumed_state, resumed = run(
        CONFIG, env, env.default_params, sac, run_dir=tmp_path / "b", resume=True, **common
    )
    assert not resumed.interrupted
    assert _reproducible(resumed.records) == _reproducible(full.records)
    jax.tree.map(np.testing.assert_array_equal, _as_numpy(resumed_state), _as_numpy(full_state))
    # The JSON lines of the resumed run read like those of the uninterrupted run.
    assert _reproducible(read_jsonl(tmp_path / "b" / "metrics.jsonl")) == _reproducible(
        read_jsonl(tmp_path / "a" / "metrics.jsonl")
    )

    # Restarting without resume must not clobber the run; resuming a different config fails.
    with pytest.raises(FileExistsError, match="resume=True"):
        run(CONFIG, env, env.default_params, sac, run_dir=tmp_path / "b", **common)
    other = TrainConfig(**{**CONFIG.__dict__, "batch_size": 32})
    with pytest.raises(ckpt.CheckpointError, match=r"meta/metadata.*\n.*batch_size: 16 .* 32"):
        run(other, env, env.default_params, sac, run_dir=tmp_path / "b", resume=True, **common)

    # A corrupt newest checkpoint: the resume falls back to the previous kept one, says so,
    # sets the corrupt one aside (never deleted or overwritten) and still reproduces the run.
    ckpt_dir = tmp_path / "b" / "checkpoints"
    assert [p.name for p in ckpt.list_checkpoints(ckpt_dir)] == [
        "chunk_00000003",
        "chunk_00000004",
    ]
    # The actor alone loads from a real TrainState checkpoint (what experiments.evaluate reads).
    actor, _ = ckpt.load_checkpoint(
        ckpt_dir / "chunk_00000004", actor_template(sac), part=("agent", "actor_params")
    )
    chex.assert_trees_all_equal(actor, jax.device_get(full_state.agent.actor_params))
    corrupt = ckpt_dir / "chunk_00000004" / "state" / "manifest.ocdbt"
    corrupt.write_bytes(corrupt.read_bytes()[:10])
    with pytest.warns(RuntimeWarning, match=r"chunk_00000004.*falling back.*chunk_00000003"):
        again_state, again = run(
            CONFIG, env, env.default_params, sac, run_dir=tmp_path / "b", resume=True, **common
        )
    assert _reproducible(again.records) == _reproducible(full.records)
    jax.tree.map(np.testing.assert_array_equal, _as_numpy(again_state), _as_numpy(full_state))
    kept = ckpt_dir / "unreadable_chunk_00000004" / "state" / "manifest.ocdbt"
    assert len(kept.read_bytes()) == 10
    assert ckpt.latest_checkpoint(ckpt_dir).name == "chunk_00000004"
