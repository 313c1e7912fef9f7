"""Atomic, self-describing orbax checkpoints of a training state, and saved networks (host side).

A training checkpoint is one step of an `orbax.checkpoint.CheckpointManager` over `ckpt_dir`,
named by the number of completed chunks, `<ckpt_dir>/chunk_<NNNNNNNN>/`:

    state/             the state pytree (an orbax PyTree item; typed PRNG keys are stored as
                       their key data and implementation and restored as typed keys).
    meta/metadata      JSON: format version, step, the run's configuration, the tree structure,
                       every leaf's path, key names, shape and dtype, and caller extras (e.g.
                       the metrics history).
    commit_success.txt orbax's commit marker, written when everything else is.

Orbax writes a step into `<name>.orbax-checkpoint-tmp-<time>/` and renames it into place after
the marker (atomic on POSIX; on object stores the marker commits). Only a step directory holding
the marker is a checkpoint: a save killed mid-write leaves a temp directory (removed by the next
save) or an unmarked directory, and neither is ever listed, loaded or pruned. Once a save is
committed orbax deletes all but the newest `keep` (`LatestN`), and the new one is fsynced.

Loading validates the format version, the config and every leaf against a template state and
raises `CheckpointError` naming the file and the mismatch; nothing is written while loading.
`restore_latest` falls back to the previous kept checkpoint when the newest does not load.

`save_params`/`load_params` store a single parameter tree the same way (`<path>/params/`,
`<path>/meta/metadata`, the marker): the one format of every saved network.

Saves are synchronous unless `async_save=True`; then orbax copies the arrays to host, returns,
and writes in background threads until `wait_for_saves` (run before every save and listing, and
at interpreter exit). That is only safe when the caller keeps the saved buffers alive and
unchanged until then: on CPU the host copy can be a view of a buffer that a later donating call
(such as the jitted training chunk) reuses.

In a multi-host run every process calls the same functions; orbax writes from the primary host,
and the few file operations done around it (`asap_jax.orbax_tree`) run there too.
"""

from __future__ import annotations

import atexit
import json
import os
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from asap_jax import orbax_tree as tree_io
from asap_jax.files import FileValidationError, check_leaves, config_diff
from asap_jax.types import PyTree

FORMAT_VERSION = tree_io.FORMAT_VERSION
_PREFIX = "chunk_"
_COMMIT = tree_io.COMMIT
_META = tree_io.META
_META_KEYS = ("format_version", "kind", "step", "config", "treedef", "leaves")
# Listing, pruning and collision checks see only steps that hold the commit marker.
_STEPS = ocp.path.step.standard_name_format(
    step_prefix=_PREFIX[:-1],
    step_format_fixed_length=8,
    atomicity_options=ocp.options.AtomicityOptions(mode=ocp.options.AtomicityMode.COMMIT_FILE),
)
# Asynchronous saves in flight: final step directory -> (manager, checkpoint it replaces).
_PENDING: dict[Path, tuple[ocp.CheckpointManager, Path | None]] = {}


class CheckpointError(FileValidationError, RuntimeError):
    """A checkpoint is unreadable or incompatible with the current run."""


class CheckpointConfigError(CheckpointError):
    """A readable checkpoint was written with another run configuration."""


def wait_for_saves() -> None:
    """Blocks until every asynchronous save of this process is committed, fsynced and pruned.

    Raises:
        Whatever error a background write hit (the checkpoint it replaced is then restored).
    """
    while _PENDING:
        final, (manager, replaced) = _PENDING.popitem()
        try:
            manager.wait_until_finished()
        except BaseException:
            tree_io.restore_replaced(replaced, final)
            raise
        finally:
            manager.close()
        tree_io.fsync_tree(final)
        tree_io.remove(replaced)


atexit.register(wait_for_saves)


def checkpoint_path(ckpt_dir: str | os.PathLike, step: int) -> Path:
    """Directory of the checkpoint for `step` (the number of completed chunks)."""
    return Path(ckpt_dir) / f"{_PREFIX}{step:08d}"


def list_checkpoints(ckpt_dir: str | os.PathLike) -> list[Path]:
    """Committed checkpoints under `ckpt_dir`, oldest first.

    Raises:
        CheckpointError: `ckpt_dir` holds checkpoints of the earlier npz format.
    """
    wait_for_saves()
    d = Path(ckpt_dir)
    if not d.is_dir():
        return []
    for p in d.glob(f"{_PREFIX}*/state.npz"):
        if not (p.parent / _COMMIT).exists():
            raise CheckpointError(
                f"{p.parent} is a checkpoint of an earlier asap-jax format (state.npz + "
                "meta.json), which this version does not read; finish that run with the version "
                f"that started it, or delete {d} to restart the stage."
            )
    return [Path(m.path) for m in sorted(_STEPS.find_all(d), key=lambda m: m.step)]


def latest_checkpoint(ckpt_dir: str | os.PathLike) -> Path | None:
    """The newest committed checkpoint directory, or None."""
    found = list_checkpoints(ckpt_dir)
    return found[-1] if found else None


def save_checkpoint(
    ckpt_dir: str | os.PathLike,
    step: int,
    state: PyTree,
    config: dict[str, Any],
    *,
    extras: dict[str, Any] | None = None,
    keep: int = 2,
    async_save: bool = False,
) -> Path:
    """Writes `state` atomically as checkpoint `step` and prunes all but the newest `keep`.

    A checkpoint of the same step is replaced once the new one is committed.

    Args:
        ckpt_dir: directory holding the run's checkpoints (created if missing).
        step: number of completed chunks; names the checkpoint.
        state: any pytree of arrays (device arrays are fetched to host).
        config: JSON-serialisable run configuration, compared on load.
        extras: JSON-serialisable caller data stored in the metadata (e.g. metrics history).
        keep: number of checkpoints to keep (≥ 1).
        async_save: return before the data is written (see the module docstring).

    Returns:
        The checkpoint directory (committed, unless `async_save`).
    """
    wait_for_saves()
    ckpt_dir = Path(ckpt_dir).absolute()  # orbax refuses relative paths
    meta = {
        "format_version": FORMAT_VERSION,
        "kind": "train_state",
        "step": int(step),
        "config": config,
        "treedef": str(jax.tree.structure(state)),
        "leaves": tree_io.describe_leaves(state),
        "extras": extras or {},
    }
    json.dumps(meta)  # a non-JSON config fails here, before anything is written
    options = ocp.CheckpointManagerOptions(
        step_name_format=_STEPS,
        preservation_policy=ocp.checkpoint_managers.LatestN(max(keep, 1)),
        enable_async_checkpointing=async_save,
        cleanup_tmp_directories=True,
        save_root_metadata=False,
    )
    final = checkpoint_path(ckpt_dir, step)
    items = ocp.args.Composite(
        state=ocp.args.PyTreeSave(_savable(state)), meta=ocp.args.JsonSave(meta)
    )
    with tree_io.vacated(final) as replaced:
        manager = ocp.CheckpointManager(ckpt_dir, options=options)
        try:
            manager.save(step, args=items, force=True)
        finally:
            if not async_save:
                manager.close()
    if async_save:
        _PENDING[final] = (manager, replaced)
        return final
    tree_io.fsync_tree(final)
    tree_io.remove(replaced)
    return final


def _savable(tree: PyTree) -> PyTree:
    """``tree`` as orbax can write it from every process of a `jax.distributed` run: arrays
    that live on this process alone (computed the same on every process, e.g. a pretrained
    network) become NumPy arrays, which orbax writes once; global arrays stay (each process
    writes its shards). With one process ``tree`` is returned as it is."""
    if jax.process_count() == 1:
        return tree

    def leaf(x):
        local = isinstance(x, jax.Array) and x.is_fully_addressable
        if local and not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return np.asarray(x)
        return x

    return jax.tree.map(leaf, tree)


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata of checkpoint `path`; CheckpointError if missing or unreadable."""
    path = Path(path)
    meta = tree_io.read_description(path, "checkpoint", CheckpointError)
    missing = [k for k in _META_KEYS if k not in meta]
    if missing or meta["kind"] != "train_state":
        raise CheckpointError(
            f"checkpoint metadata {path / _META} lacks {', '.join(missing) or 'kind train_state'}"
            "; it is not a checkpoint of this code"
        )
    meta.setdefault("extras", {})
    return meta


def _config_diff(saved: Any, current: Any) -> list[str]:
    return config_diff(saved, current, where="checkpoint")


def check_config(path: str | os.PathLike, config: dict[str, Any]) -> dict[str, Any]:
    """Raises CheckpointError unless checkpoint `path` was written with `config`.

    Returns:
        The checkpoint's metadata.
    """
    path = Path(path)
    meta = read_metadata(path)
    diff = _config_diff(meta["config"], config)
    if diff:
        raise CheckpointConfigError(
            f"checkpoint {path / _META} was written with a different configuration; "
            "start a new run directory or restore the old settings. Differences:\n  "
            + "\n  ".join(diff)
        )
    return meta


def load_checkpoint(
    path: str | os.PathLike,
    template: PyTree,
    config: dict[str, Any] | None = None,
    *,
    part: Sequence[str] = (),
) -> tuple[PyTree, dict[str, Any]]:
    """Loads checkpoint `path` into the structure of `template`.

    Args:
        path: a checkpoint directory (see `latest_checkpoint`).
        template: a state with the expected structure, shapes and dtypes, e.g. the run's fresh
            initial state (concrete arrays or `jax.ShapeDtypeStruct`s); typed PRNG keys in it
            are restored as typed keys.
        config: if given, must equal the checkpoint's stored config.
        part: field or key names leading to a subtree of the saved state, e.g.
            `("agent", "actor_params")`; `template` is then that subtree's and only it is read.

    Returns:
        (state, metadata): jax arrays on the template's shardings where the template holds jax
        arrays, NumPy arrays elsewhere.

    Raises:
        CheckpointError: naming the file and what differs.
    """
    path = Path(path)
    meta = read_metadata(path) if config is None else check_config(path, config)
    expected = tree_io.describe_leaves(template)
    saved = [s for s in meta["leaves"] if s["keys"][: len(part)] == list(part)]
    if part:
        for e in expected:
            e["keys"] = [*part, *e["keys"]]
            e["path"] = ".".join(part) + e["path"]
        same_tree = [s["keys"] for s in saved] == [e["keys"] for e in expected]
    else:
        same_tree = meta["treedef"] == str(jax.tree.structure(template))
    if not same_tree or len(saved) != len(expected):
        raise CheckpointError(
            f"checkpoint {path / _META} holds a differently structured state "
            f"({len(saved)} leaves{' under ' + '.'.join(part) if part else ''}, expected "
            f"{len(expected)}); it belongs to another agent, environment or code version"
        )
    for s, e in zip(saved, expected, strict=True):
        if (s["shape"], s["dtype"]) != (e["shape"], e["dtype"]) or (
            not part and s["path"] != e["path"]
        ):
            raise CheckpointError(
                f"checkpoint {path / _META}: leaf {s['path']} is {s['dtype']}{s['shape']} "
                f"but this run expects {e['path']} as {e['dtype']}{e['shape']}"
            )
    return tree_io.restore(
        path.absolute() / "state", template, part, CheckpointError, "checkpoint"
    ), meta


def restore_latest(
    ckpt_dir: str | os.PathLike,
    template: PyTree,
    config: dict[str, Any] | None = None,
    *,
    part: Sequence[str] = (),
    warn: Callable[[str], None] | None = None,
) -> tuple[PyTree, dict[str, Any], Path, list[Path]]:
    """Loads the newest kept checkpoint of `ckpt_dir` that loads, newest first.

    A checkpoint that fails to load (truncated, corrupt, unreadable) is reported through `warn`
    with its path and the reason, and the previous kept one is tried; nothing is written,
    moved or deleted. A configuration mismatch is not a corruption: it is raised at once.

    Args:
        ckpt_dir: the run's checkpoint directory.
        template: the expected state (see `load_checkpoint`).
        config: if given, must equal the checkpoints' stored config.
        part: restore only this subtree (see `load_checkpoint`).
        warn: receives one message per checkpoint skipped (default: `warnings.warn`).

    Returns:
        (state, metadata, the checkpoint loaded, the newer checkpoints that failed to load).

    Raises:
        CheckpointConfigError: the newest readable checkpoint has another configuration.
        CheckpointError: no checkpoint loads (listing every one tried and why), or none exists.
    """
    warn = warn or (lambda msg: warnings.warn(msg, RuntimeWarning, stacklevel=3))
    candidates = list_checkpoints(ckpt_dir)[::-1]
    if not candidates:
        raise CheckpointError(f"{ckpt_dir} holds no checkpoint")
    failed: list[tuple[Path, CheckpointError]] = []
    for path in candidates:
        try:
            state, meta = load_checkpoint(path, template, config, part=part)
        except CheckpointConfigError:
            raise
        except CheckpointError as err:
            failed.append((path, err))
            continue
        for bad, err in failed:
            warn(
                f"checkpoint {bad} does not load ({err}); falling back to the previous kept "
                f"checkpoint {path}"
            )
        return state, meta, path, [p for p, _ in failed]
    raise CheckpointError(
        f"no checkpoint in {ckpt_dir} loads; tried, newest first:\n  "
        + "\n  ".join(f"{p}: {e}" for p, e in failed)
        + "\nDelete the checkpoints directory to restart the stage from scratch."
    )


def set_aside(path: str | os.PathLike) -> Path:
    """Renames checkpoint `path` to `unreadable_<name>[_<n>]` beside it, so that neither
    `latest_checkpoint` nor pruning nor a new save of the same step touches it again (it is
    kept for inspection, never deleted). Returns the new path."""
    return tree_io.set_aside(Path(path))


def save_params(
    path: str | os.PathLike,
    params: PyTree,
    *,
    what: str = "network",
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Writes one parameter tree atomically as the orbax directory `path` (replacing one there).

    Args:
        path: the directory to write (its parent is created if missing).
        params: a pytree of arrays, e.g. flax params (with a leading seed axis or not).
        what: what it holds, e.g. "actor network" (stored; names it in load errors).
        metadata: JSON-serialisable caller data stored beside it (see `read_params_metadata`).

    Returns:
        The directory.
    """
    path = Path(path).absolute()  # orbax refuses relative paths
    meta = {
        "format_version": FORMAT_VERSION,
        "kind": "params",
        "what": what,
        "leaves": tree_io.describe_leaves(params),
        "metadata": metadata or {},
    }
    json.dumps(meta)
    if tree_io.is_primary():
        path.parent.mkdir(parents=True, exist_ok=True)
        # What a save of this path killed before its commit left (never a network).
        for stale in path.parent.glob(f"{path.name}.orbax-checkpoint-tmp-*"):
            tree_io.remove(stale)
    with (
        tree_io.vacated(path) as replaced,
        ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ck,
    ):
        ck.save(
            path,
            args=ocp.args.Composite(
                params=ocp.args.PyTreeSave(_savable(params)), meta=ocp.args.JsonSave(meta)
            ),
        )
    tree_io.fsync_tree(path)
    tree_io.remove(replaced)
    return path


def read_params_metadata(path: str | os.PathLike, *, what: str = "network") -> dict[str, Any]:
    """The stored description of a `save_params` directory: `what`, `leaves`, `metadata`.

    Raises:
        FileValidationError: missing, unfinished, unreadable or not a parameter directory.
    """
    path = Path(path)
    if path.is_file():
        raise FileValidationError(
            f"{path} is a file, not a saved {what} (an orbax directory written by "
            "asap_jax.checkpoint.save_params); delete it to redo the stage."
        )
    meta = tree_io.read_description(path, what, FileValidationError)
    if meta.get("kind") != "params" or not isinstance(meta.get("metadata"), dict):
        raise FileValidationError(
            f"{path} is an orbax directory of kind {meta.get('kind')!r}, not saved {what} "
            "parameters; delete it to redo the stage."
        )
    return meta


def load_params(path: str | os.PathLike, template: PyTree, *, what: str = "network") -> PyTree:
    """Parameters written by `save_params`, checked against `template` (every leaf's path,
    shape and dtype) before they are read, and returned in the template's structure.

    Raises:
        FileValidationError: naming the directory and the first mismatching leaf (e.g. a network
            of another width), or saying that it is unfinished, corrupt or not parameters.
    """
    path = Path(path)
    meta = read_params_metadata(path, what=what)

    def specs(leaves: list[dict[str, Any]]) -> dict[str, jax.ShapeDtypeStruct]:
        return {d["path"]: jax.ShapeDtypeStruct(tuple(d["shape"]), d["dtype"]) for d in leaves}

    check_leaves(
        specs(meta["leaves"]), specs(tree_io.describe_leaves(template)), path=path, what=what
    )
    return tree_io.restore(path.absolute() / "params", template, (), FileValidationError, what)
