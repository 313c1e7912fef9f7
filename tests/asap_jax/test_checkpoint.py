"""Orbax checkpoints and saved networks: exact round trips (typed keys included), keep-N,
interrupted writes, clear errors for broken and foreign directories, config diffs, fallback to
the previous checkpoint, and nothing written while loading."""

from __future__ import annotations

import json
import shutil
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from asap_jax import checkpoint as ckpt
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.files import FileValidationError
from asap_jax.policy import actor_template


def _small_state():
    return {
        "w": jnp.arange(6, dtype=jnp.float32).reshape(2, 3),
        "count": jnp.asarray(3, jnp.int32),
        "key": jax.random.key(5),
        "keys": jax.random.split(jax.random.key(6), 3),
        "image": jnp.ones((4, 4, 2), jnp.uint8),
        "host": np.arange(3.0),
        "nothing": None,
    }


def _key_data(tree):
    def leaf(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return np.asarray(jax.random.key_data(x))
        return np.asarray(x)

    return jax.tree.map(leaf, tree)


def _snapshot(root):
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def test_save_then_load_round_trips_every_leaf_and_typed_prng_keys(tmp_path):
    state = _small_state()
    path = ckpt.save_checkpoint(tmp_path, 7, state, {"lr": 0.1}, extras={"history": [1, 2]})
    assert path == tmp_path / "chunk_00000007"
    loaded, meta = ckpt.load_checkpoint(path, state, {"lr": 0.1})
    assert meta["step"] == 7 and meta["extras"] == {"history": [1, 2]}
    assert jax.tree.structure(loaded) == jax.tree.structure(state)
    chex.assert_trees_all_equal(_key_data(loaded), _key_data(state))
    chex.assert_trees_all_equal_dtypes(
        {k: v for k, v in loaded.items() if "key" not in k},
        {k: v for k, v in state.items() if "key" not in k},
    )
    assert isinstance(loaded["w"], jax.Array) and isinstance(loaded["host"], np.ndarray)
    for name in ("key", "keys"):
        assert jax.dtypes.issubdtype(loaded[name].dtype, jax.dtypes.prng_key)
        assert jax.random.key_impl(loaded[name]) == jax.random.key_impl(state[name])
    np.testing.assert_array_equal(
        jax.random.uniform(loaded["key"], (3,)), jax.random.uniform(state["key"], (3,))
    )
    # A template of shapes and dtypes restores NumPy arrays (and typed keys).
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), state)
    host, _ = ckpt.load_checkpoint(path, abstract)
    chex.assert_trees_all_equal(_key_data(host), _key_data(state))


def test_relative_paths_save_and_load(tmp_path, monkeypatch):
    """Run folders are often relative (``runs/...``); orbax itself takes only absolute ones."""
    monkeypatch.chdir(tmp_path)
    state = {"w": jnp.arange(3.0)}
    path = ckpt.save_checkpoint("runs/a/checkpoints", 1, state, {})
    assert path == tmp_path / "runs/a/checkpoints/chunk_00000001"
    loaded, _ = ckpt.load_checkpoint("runs/a/checkpoints/chunk_00000001", state)
    np.testing.assert_array_equal(loaded["w"], state["w"])
    ckpt.save_params("runs/a/actor_params", state, what="actor network")
    loaded = ckpt.load_params("runs/a/actor_params", state, what="actor network")
    np.testing.assert_array_equal(loaded["w"], state["w"])


def test_loading_writes_nothing(tmp_path):
    state = _small_state()
    for step in (1, 2):
        ckpt.save_checkpoint(tmp_path, step, state, {"lr": 0.1})
    before = _snapshot(tmp_path)
    ckpt.load_checkpoint(tmp_path / "chunk_00000002", state, {"lr": 0.1})
    ckpt.restore_latest(tmp_path, state, {"lr": 0.1})
    ckpt.list_checkpoints(tmp_path)
    assert _snapshot(tmp_path) == before


def test_old_checkpoints_are_pruned_and_the_same_step_is_replaced(tmp_path):
    state = _small_state()
    for step in (1, 2, 3):
        ckpt.save_checkpoint(tmp_path, step, state, {}, keep=2)
    assert [p.name for p in ckpt.list_checkpoints(tmp_path)] == ["chunk_00000002", "chunk_00000003"]
    assert ckpt.latest_checkpoint(tmp_path).name == "chunk_00000003"
    ckpt.save_checkpoint(tmp_path, 3, {**state, "count": jnp.asarray(9, jnp.int32)}, {}, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["chunk_00000002", "chunk_00000003"]
    loaded, _ = ckpt.load_checkpoint(tmp_path / "chunk_00000003", state)
    assert int(loaded["count"]) == 9


def test_an_interrupted_write_is_never_listed_or_loaded(tmp_path, monkeypatch):
    state = _small_state()
    for step in (1, 2):
        ckpt.save_checkpoint(tmp_path, step, state, {})
    # What a kill leaves: orbax's temp directory, or (on object stores) a step without marker.
    (tmp_path / "chunk_00000009.orbax-checkpoint-tmp-1234" / "state").mkdir(parents=True)
    unmarked = tmp_path / "chunk_00000008"
    shutil.copytree(tmp_path / "chunk_00000002", unmarked)
    (unmarked / "commit_success.txt").unlink()
    assert ckpt.latest_checkpoint(tmp_path).name == "chunk_00000002"
    with pytest.raises(ckpt.CheckpointError, match=r"chunk_00000008 is not a finished checkpoint"):
        ckpt.load_checkpoint(unmarked, state)

    # Ctrl-C while orbax commits a save: no new checkpoint; the one it replaced is back.
    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(ocp.path.atomicity.AtomicRenameTemporaryPath, "finalize", interrupted)
    for step in (3, 2):
        with pytest.raises(KeyboardInterrupt):
            ckpt.save_checkpoint(tmp_path, step, {**state, "count": jnp.asarray(7)}, {})
    monkeypatch.undo()
    assert [p.name for p in ckpt.list_checkpoints(tmp_path)] == ["chunk_00000001", "chunk_00000002"]
    loaded, _, used, skipped = ckpt.restore_latest(tmp_path, state)
    assert used.name == "chunk_00000002" and not skipped and int(loaded["count"]) == 3

    # The next save clears the temp directories, leaves the unmarked step alone, prunes 1.
    ckpt.save_checkpoint(tmp_path, 4, state, {}, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "chunk_00000002",
        "chunk_00000004",
        "chunk_00000008",
    ]


def test_a_corrupt_checkpoint_is_reported_by_file_and_left_untouched(tmp_path):
    state = _small_state()
    path = ckpt.save_checkpoint(tmp_path, 1, state, {})
    data = path / "state" / "manifest.ocdbt"
    data.write_bytes(data.read_bytes()[:20])
    before = _snapshot(tmp_path)
    with pytest.raises(ckpt.CheckpointError, match=r"chunk_00000001/state is corrupt"):
        ckpt.load_checkpoint(path, state)
    assert _snapshot(tmp_path) == before


def test_every_kind_of_broken_checkpoint_raises_a_checkpoint_error_naming_it(tmp_path):
    state = _small_state()
    path = ckpt.save_checkpoint(tmp_path, 1, state, {})
    meta = "meta/metadata"
    cases = {
        (meta, b""): r"meta/metadata is unreadable \(JSONDecodeError",
        (meta, b"\xff\xfe\x00 not text"): r"meta/metadata is unreadable \(UnicodeDecodeError",
        (meta, b"[1, 2]"): r"meta/metadata holds a JSON list",
        (meta, json.dumps({"format_version": 2}).encode()): r"lacks a well-formed leaf list",
        (meta, json.dumps({"format_version": 2, "leaves": []}).encode()): r"lacks kind, step",
        ("state/_METADATA", b"{"): r"state is corrupt or truncated \(JSONDecodeError",
    }
    for (name, data), pattern in cases.items():
        original = (path / name).read_bytes()
        (path / name).write_bytes(data)
        with pytest.raises(ckpt.CheckpointError, match=pattern):
            ckpt.load_checkpoint(path, state)
        (path / name).write_bytes(original)
    ckpt.load_checkpoint(path, state)

    broken = tmp_path / "broken"
    shutil.copytree(path, broken)
    for p in (broken / "state").glob("d/*"):
        p.unlink()
    with pytest.raises(ckpt.CheckpointError, match=r"broken/state is corrupt .*NOT_FOUND"):
        ckpt.load_checkpoint(broken, state)
    shutil.rmtree(broken / "state")
    with pytest.raises(ckpt.CheckpointError, match=r"broken/state is corrupt"):
        ckpt.load_checkpoint(broken, state)

    foreign = tmp_path / "foreign"  # another program's directory, even with a marker
    foreign.mkdir()
    with pytest.raises(ckpt.CheckpointError, match=r"foreign is not a finished checkpoint"):
        ckpt.load_checkpoint(foreign, state)
    (foreign / "commit_success.txt").write_text("ok")
    with pytest.raises(ckpt.CheckpointError, match=r"foreign/meta/metadata is unreadable"):
        ckpt.load_checkpoint(foreign, state)
    params = ckpt.save_params(tmp_path / "params", {"w": state["w"]})
    with pytest.raises(ckpt.CheckpointError, match=r"lacks step, config, treedef"):
        ckpt.load_checkpoint(params, state)


def test_an_incompatible_checkpoint_names_the_mismatch(tmp_path):
    state = _small_state()
    path = ckpt.save_checkpoint(tmp_path, 1, state, {"agent": {"lr": 0.1}})
    with pytest.raises(
        ckpt.CheckpointConfigError, match=r"agent\.lr: 0\.1 in checkpoint, 0\.2 now"
    ):
        ckpt.load_checkpoint(path, state, {"agent": {"lr": 0.2}})
    bigger = {**state, "w": jnp.zeros((2, 4))}
    with pytest.raises(ckpt.CheckpointError, match=r"\['w'\] is float32\[2, 3\].*float32\[2, 4\]"):
        ckpt.load_checkpoint(path, bigger)
    wider_dtype = {**state, "count": jnp.asarray(3, jnp.float32)}
    with pytest.raises(ckpt.CheckpointError, match=r"\['count'\] is int32\[\].*float32\[\]"):
        ckpt.load_checkpoint(path, wider_dtype)
    with pytest.raises(ckpt.CheckpointError, match="differently structured"):
        ckpt.load_checkpoint(path, {"w": state["w"]})
    meta = json.loads((path / "meta" / "metadata").read_text())
    meta["format_version"] = 99
    (path / "meta" / "metadata").write_text(json.dumps(meta))
    with pytest.raises(ckpt.CheckpointError, match="format version 99"):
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
    (newest / "state" / "manifest.ocdbt").write_bytes(b"")
    with pytest.warns(RuntimeWarning, match=r"chunk_00000002.*falling back.*chunk_00000001"):
        loaded, meta, used, skipped = ckpt.restore_latest(tmp_path, state, {"lr": 0.1})
    assert meta["step"] == 1 and int(loaded["count"]) == 3
    assert used.name == "chunk_00000001" and skipped == [newest]
    assert (newest / "state" / "manifest.ocdbt").read_bytes() == b""  # left as it was
    (tmp_path / "chunk_00000001" / "meta" / "metadata").write_text("{")
    with pytest.raises(
        ckpt.CheckpointError, match=r"(?s)no checkpoint in .* loads.*chunk_00000002.*chunk_00000001"
    ):
        ckpt.restore_latest(tmp_path, state)
    kept = ckpt.set_aside(newest)
    assert kept.name == "unreadable_chunk_00000002" and (kept / "meta").is_dir()
    assert [p.name for p in ckpt.list_checkpoints(tmp_path)] == ["chunk_00000001"]


def test_checkpoints_of_the_earlier_npz_format_are_refused_by_name(tmp_path):
    old = tmp_path / "chunk_00000003"
    old.mkdir()
    (old / "state.npz").write_bytes(b"PK")
    (old / "meta.json").write_text("{}")
    with pytest.raises(ckpt.CheckpointError, match=r"chunk_00000003 is a checkpoint of an earlier"):
        ckpt.latest_checkpoint(tmp_path)


class _Agent(NamedTuple):
    actor_params: dict
    log_alpha: jax.Array


def test_one_subtree_of_a_multi_seed_state_is_restored_alone(tmp_path):
    sac = make_sac(SACConfig(hidden_sizes=(8,)), (3,), jnp.float32, 2)
    rng = np.random.default_rng(0)
    actors = jax.tree.map(
        lambda s: rng.standard_normal(s.shape).astype(s.dtype), actor_template(sac, 2)
    )
    state = {"agent": _Agent(actors, jnp.zeros(2)), "key": jax.random.key(1)}
    path = ckpt.save_checkpoint(tmp_path, 1, state, {})
    loaded, _ = ckpt.load_checkpoint(path, actor_template(sac, 2), part=("agent", "actor_params"))
    chex.assert_trees_all_equal(loaded, actors)
    with pytest.raises(
        ckpt.CheckpointError,
        match=r"is float32\[2, 2\] but this run expects agent\.actor_params.* float32\[3, 2\]",
    ):
        ckpt.load_checkpoint(path, actor_template(sac, 3), part=("agent", "actor_params"))
    with pytest.raises(ckpt.CheckpointError, match=r"0 leaves under agent\.critic"):
        ckpt.load_checkpoint(path, actor_template(sac, 2), part=("agent", "critic"))


def test_an_asynchronous_save_is_committed_before_anything_reads_the_directory(tmp_path):
    state = _small_state()
    path = ckpt.save_checkpoint(tmp_path, 1, state, {}, async_save=True)
    assert ckpt.latest_checkpoint(tmp_path) == path
    ckpt.save_checkpoint(tmp_path, 2, state, {}, async_save=True)
    ckpt.wait_for_saves()
    loaded, _ = ckpt.load_checkpoint(tmp_path / "chunk_00000002", state)
    chex.assert_trees_all_equal(_key_data(loaded), _key_data(state))


def _params(width=4):
    return {"params": {"Dense_0": {"kernel": jnp.ones((3, width)), "bias": jnp.zeros((width,))}}}


def test_saved_params_round_trip_and_refuse_another_network(tmp_path):
    path = ckpt.save_params(tmp_path / "actor_params", _params(), what="actor network")
    assert ckpt.read_params_metadata(path)["what"] == "actor network"
    chex.assert_trees_all_equal(ckpt.load_params(path, _params(), what="actor network"), _params())
    with pytest.raises(
        FileValidationError,
        match=r"actor_params: leaf \['params'\]\['Dense_0'\]\['bias'\] is float32\[4\] in the "
        r"file but float32\[8\] in this run's actor network \(network width 4 but this run's",
    ):
        ckpt.load_params(path, _params(8), what="actor network")
    with pytest.raises(FileValidationError, match=r"has no leaf \['params'\]\['Dense_1'\]"):
        ckpt.load_params(path, {"params": {**_params()["params"], "Dense_1": jnp.ones(2)}})
    # Replacing is atomic; the old directory is gone once the new one is committed, and so is
    # what a killed save of the same path left.
    killed = tmp_path / "actor_params.orbax-checkpoint-tmp-1734567890"
    (killed / "params").mkdir(parents=True)
    ckpt.save_params(path, _params(8))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["actor_params"]
    chex.assert_trees_all_equal(ckpt.load_params(path, _params(8)), _params(8))


def test_a_broken_or_foreign_params_directory_is_refused_by_name(tmp_path):
    template = _params()
    with pytest.raises(FileValidationError, match=r"missing is not a finished network: it does"):
        ckpt.load_params(tmp_path / "missing", template)
    (tmp_path / "actor.msgpack").write_bytes(b"\x81")
    with pytest.raises(FileValidationError, match=r"actor\.msgpack is a file, not a saved"):
        ckpt.load_params(tmp_path / "actor.msgpack", template)
    state_dir = ckpt.save_checkpoint(tmp_path / "ckpts", 1, template, {})
    with pytest.raises(FileValidationError, match=r"of kind 'train_state', not saved network"):
        ckpt.load_params(state_dir, template)
    path = ckpt.save_params(tmp_path / "p", template)
    (path / "params" / "manifest.ocdbt").write_bytes(b"junk")
    with pytest.raises(FileValidationError, match=r"p/params is corrupt or truncated"):
        ckpt.load_params(path, template)
