"""Checkpoints: atomic save/load, clear errors, fallback from a corrupt newest checkpoint, and
exact resume after SIGINT."""

from __future__ import annotations

import json
import os
import pickle
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax import checkpoint as ckpt
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.metrics_log import read_jsonl
from asap_jax.train import TrainConfig, run
from tests.asap_jax.agents.toy_env import FAST_COMPILE, MAX_STEPS, PointMass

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
    with pytest.raises(ckpt.CheckpointError, match=r"meta\.json.*\n.*batch_size: 16 .* 32"):
        run(other, env, env.default_params, sac, run_dir=tmp_path / "b", resume=True, **common)

    # A corrupt newest checkpoint: the resume falls back to the previous kept one, says so,
    # sets the corrupt one aside (never deleted or overwritten) and still reproduces the run.
    ckpt_dir = tmp_path / "b" / "checkpoints"
    assert [p.name for p in ckpt.list_checkpoints(ckpt_dir)] == [
        "chunk_00000003",
        "chunk_00000004",
    ]
    corrupt = ckpt_dir / "chunk_00000004" / "state.npz"
    corrupt.write_bytes(corrupt.read_bytes()[:100])
    with pytest.warns(RuntimeWarning, match=r"chunk_00000004.*falling back.*chunk_00000003"):
        again_state, again = run(
            CONFIG, env, env.default_params, sac, run_dir=tmp_path / "b", resume=True, **common
        )
    assert _reproducible(again.records) == _reproducible(full.records)
    jax.tree.map(np.testing.assert_array_equal, _as_numpy(again_state), _as_numpy(full_state))
    kept = ckpt_dir / "unreadable_chunk_00000004" / "state.npz"
    assert len(kept.read_bytes()) == 100
    assert ckpt.latest_checkpoint(ckpt_dir).name == "chunk_00000004"


def _small_state():
    return {
        "w": jnp.arange(6, dtype=jnp.float32).reshape(2, 3),
        "count": jnp.asarray(3, jnp.int32),
        "key": jax.random.key(5),
        "image": jnp.ones((4, 4, 2), jnp.uint8),
    }


def test_save_then_load_round_trips_every_leaf_and_prng_keys(tmp_path):
    state = _small_state()
    path = ckpt.save_checkpoint(tmp_path, 7, state, {"lr": 0.1})
    assert path.name == "chunk_00000007"
    loaded, meta = ckpt.load_checkpoint(path, state, {"lr": 0.1})
    assert meta["step"] == 7
    np.testing.assert_array_equal(loaded["w"], state["w"])
    assert loaded["image"].dtype == np.uint8
    np.testing.assert_array_equal(
        jax.random.key_data(loaded["key"]), jax.random.key_data(state["key"])
    )
    np.testing.assert_array_equal(
        jax.random.uniform(loaded["key"], (3,)), jax.random.uniform(state["key"], (3,))
    )


def test_old_checkpoints_are_pruned_and_temp_dirs_ignored(tmp_path):
    state = _small_state()
    for step in (1, 2, 3):
        ckpt.save_checkpoint(tmp_path, step, state, {}, keep=2)
    (tmp_path / ".tmp_chunk_00000009_123").mkdir()  # a crash mid-write leaves only this
    assert [p.name for p in ckpt.list_checkpoints(tmp_path)] == ["chunk_00000002", "chunk_00000003"]
    assert ckpt.latest_checkpoint(tmp_path).name == "chunk_00000003"


def test_a_corrupt_checkpoint_is_reported_by_file_and_left_untouched(tmp_path):
    state = _small_state()
    path = ckpt.save_checkpoint(tmp_path, 1, state, {})
    data = path / "state.npz"
    data.write_bytes(data.read_bytes()[:50])
    before = data.read_bytes()
    with pytest.raises(ckpt.CheckpointError, match=r"state\.npz is corrupt"):
        ckpt.load_checkpoint(path, state)
    assert data.read_bytes() == before

    (path / "meta.json").write_text("{ not json")
    with pytest.raises(ckpt.CheckpointError, match=r"meta\.json is unreadable"):
        ckpt.load_checkpoint(path, state)


def test_an_incompatible_checkpoint_names_the_mismatch(tmp_path):
    state = _small_state()
    path = ckpt.save_checkpoint(tmp_path, 1, state, {"agent": {"lr": 0.1}})
    with pytest.raises(ckpt.CheckpointError, match=r"agent\.lr: 0\.1 in checkpoint, 0\.2 now"):
        ckpt.load_checkpoint(path, state, {"agent": {"lr": 0.2}})
    bigger = {**state, "w": jnp.zeros((2, 4))}
    with pytest.raises(ckpt.CheckpointError, match=r"\['w'\] is float32\[2, 3\].*float32\[2, 4\]"):
        ckpt.load_checkpoint(path, bigger)
    other_tree = {"w": state["w"]}
    with pytest.raises(ckpt.CheckpointError, match="differently structured"):
        ckpt.load_checkpoint(path, other_tree)
    meta = json.loads((path / "meta.json").read_text())
    meta["format_version"] = 99
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ckpt.CheckpointError, match="format version 99"):
        ckpt.load_checkpoint(path, state)


def test_every_kind_of_broken_checkpoint_file_raises_a_checkpoint_error_naming_it(tmp_path):
    state = _small_state()
    path = ckpt.save_checkpoint(tmp_path, 1, state, {})
    cases = {
        ("state.npz", b""): r"state\.npz is corrupt or truncated \(EOFError",
        ("state.npz", pickle.dumps({"leaf_0": 1})): r"state\.npz is corrupt",
        ("meta.json", b"\xff\xfe\x00 not text"): r"meta\.json is unreadable \(UnicodeDecodeError",
        ("meta.json", b"[1, 2]"): r"meta\.json holds a JSON list",
        ("meta.json", json.dumps({"format_version": 1}).encode()): r"meta\.json lacks step",
    }
    for (name, data), pattern in cases.items():
        original = (path / name).read_bytes()
        (path / name).write_bytes(data)
        with pytest.raises(ckpt.CheckpointError, match=pattern):
            ckpt.load_checkpoint(path, state)
        (path / name).write_bytes(original)
    ckpt.load_checkpoint(path, state)


def test_a_corrupt_newest_checkpoint_falls_back_to_the_previous_kept_one(tmp_path):
    state = _small_state()
    ckpt.save_checkpoint(tmp_path, 1, state, {"lr": 0.1})
    newest = ckpt.save_checkpoint(
        tmp_path, 2, {**state, "count": jnp.asarray(9, jnp.int32)}, {"lr": 0.1}
    )
    # Another configuration is not a corruption: no fallback.
    with pytest.raises(ckpt.CheckpointConfigError, match=r"lr: 0\.1 in checkpoint, 0\.2 now"):
        ckpt.restore_latest(tmp_path, state, {"lr": 0.2})
    (newest / "state.npz").write_bytes(b"")
    with pytest.warns(RuntimeWarning, match=r"chunk_00000002.*falling back.*chunk_00000001"):
        loaded, meta, used, skipped = ckpt.restore_latest(tmp_path, state, {"lr": 0.1})
    assert meta["step"] == 1 and int(loaded["count"]) == 3
    assert used.name == "chunk_00000001" and skipped == [newest]
    assert (newest / "state.npz").read_bytes() == b""  # left as it was
    (tmp_path / "chunk_00000001" / "meta.json").write_text("{")
    with pytest.raises(
        ckpt.CheckpointError, match=r"(?s)no checkpoint in .* loads.*chunk_00000002.*chunk_00000001"
    ):
        ckpt.restore_latest(tmp_path, state)
