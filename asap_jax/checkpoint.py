"""Atomic, self-describing checkpoints of a whole training state (host side only).

Layout of `<ckpt_dir>/chunk_<NNNNNNNN>/`:
    state.npz   every leaf of the state pytree, in `jax.tree.leaves` order (`leaf_<i>`); typed
                PRNG keys are stored as their raw key data.
    meta.json   format version, the run's configuration, the tree structure, every leaf's path,
                shape and dtype, and any caller extras (e.g. the metrics history).

A checkpoint is written to a hidden temp directory next to it, every file is fsynced, and the
directory is renamed into place (atomic on POSIX); a crash mid-write leaves only a temp
directory, which `latest_checkpoint` ignores. Loading validates the format version, the config
and every leaf against a template state and raises `CheckpointError` naming the file and the
mismatch; nothing is ever written while loading. `restore_latest` falls back to the previous
kept checkpoint when the newest does not load, and says so.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from asap_jax.files import READ_ERRORS, FileValidationError, config_diff
from asap_jax.types import PyTree

FORMAT_VERSION = 1
_PREFIX = "chunk_"


class CheckpointError(FileValidationError, RuntimeError):
    """A checkpoint is unreadable or incompatible with the current run."""


class CheckpointConfigError(CheckpointError):
    """A readable checkpoint was written with another run configuration."""


_META_KEYS = ("format_version", "step", "config", "treedef", "leaves")


def _is_prng_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _leaf_descriptions(state: PyTree) -> list[dict[str, Any]]:
    out = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(state):
        is_key = _is_prng_key(leaf)
        data = jax.random.key_data(leaf) if is_key else leaf
        out.append(
            {
                "path": jax.tree_util.keystr(path),
                "shape": list(np.shape(data)),
                "dtype": str(
                    np.dtype(data.dtype if hasattr(data, "dtype") else np.asarray(data).dtype)
                ),
                "prng_key": is_key,
            }
        )
    return out


def checkpoint_path(ckpt_dir: str | os.PathLike, step: int) -> Path:
    """Directory of the checkpoint for `step` (the number of completed chunks)."""
    return Path(ckpt_dir) / f"{_PREFIX}{step:08d}"


def list_checkpoints(ckpt_dir: str | os.PathLike) -> list[Path]:
    """Complete checkpoints under `ckpt_dir`, oldest first."""
    d = Path(ckpt_dir)
    if not d.is_dir():
        return []
    found = [p for p in d.iterdir() if p.is_dir() and p.name.startswith(_PREFIX)]
    return sorted(found, key=lambda p: int(p.name[len(_PREFIX) :]))


def latest_checkpoint(ckpt_dir: str | os.PathLike) -> Path | None:
    """The newest complete checkpoint directory, or None."""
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
) -> Path:
    """Writes `state` atomically as checkpoint `step` and prunes all but the newest `keep`.

    Args:
        ckpt_dir: directory holding the run's checkpoints (created if missing).
        step: number of completed chunks; names the checkpoint.
        state: any pytree of arrays (device arrays are fetched to host).
        config: JSON-serialisable run configuration, compared on load.
        extras: JSON-serialisable caller data stored in meta.json (e.g. metrics history).
        keep: number of checkpoints to keep (≥ 1).

    Returns:
        The checkpoint directory.
    """
    ckpt_dir = Path(ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    final = checkpoint_path(ckpt_dir, step)
    tmp = ckpt_dir / f".tmp_{final.name}_{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    host_leaves = [
        np.asarray(jax.device_get(jax.random.key_data(x) if _is_prng_key(x) else x))
        for x in jax.tree.leaves(state)
    ]
    meta = {
        "format_version": FORMAT_VERSION,
        "step": int(step),
        "config": config,
        "treedef": str(jax.tree.structure(state)),
        "leaves": _leaf_descriptions(state),
        "extras": extras or {},
    }
    with open(tmp / "state.npz", "wb") as f:
        np.savez(f, **{f"leaf_{i}": x for i, x in enumerate(host_leaves)})
        f.flush()
        os.fsync(f.fileno())
    with open(tmp / "meta.json", "w") as f:
        json.dump(meta, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    _fsync_dir(tmp)
    if final.exists():
        # Same step written again (e.g. a signal right after a periodic save): replace it.
        old = ckpt_dir / f".old_{final.name}_{os.getpid()}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old)
    else:
        os.replace(tmp, final)
    _fsync_dir(ckpt_dir)
    for old in list_checkpoints(ckpt_dir)[: -max(keep, 1)]:
        shutil.rmtree(old)
    return final


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The meta.json of checkpoint `path`; CheckpointError if missing or unreadable."""
    meta_file = Path(path) / "meta.json"
    try:
        with open(meta_file, encoding="utf-8") as f:
            meta = json.load(f)
    except READ_ERRORS as e:
        raise CheckpointError(
            f"checkpoint metadata {meta_file} is unreadable ({type(e).__name__}: {e}); the "
            "checkpoint is truncated or corrupt"
        ) from e
    if not isinstance(meta, dict):
        raise CheckpointError(
            f"checkpoint metadata {meta_file} holds a JSON {type(meta).__name__}, not a "
            "checkpoint description"
        )
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{meta_file} has format version {meta.get('format_version')!r}; this code reads "
            f"version {FORMAT_VERSION}"
        )
    missing = [k for k in _META_KEYS if k not in meta]
    leaves = meta.get("leaves")
    if missing or not isinstance(leaves, list):
        raise CheckpointError(
            f"checkpoint metadata {meta_file} lacks {', '.join(missing) or 'a leaf list'}; it "
            "is not a checkpoint of this code"
        )
    for i, leaf in enumerate(leaves):
        if not isinstance(leaf, dict) or not {"path", "shape", "dtype"} <= set(leaf):
            raise CheckpointError(f"checkpoint metadata {meta_file}: leaf entry {i} is malformed")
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
            f"checkpoint {path / 'meta.json'} was written with a different configuration; "
            "start a new run directory or restore the old settings. Differences:\n  "
            + "\n  ".join(diff)
        )
    return meta


def load_checkpoint(
    path: str | os.PathLike,
    template: PyTree,
    config: dict[str, Any] | None = None,
) -> tuple[PyTree, dict[str, Any]]:
    """Loads checkpoint `path` into the structure of `template`.

    Args:
        path: a checkpoint directory (see `latest_checkpoint`).
        template: a state (concrete arrays) with the expected structure, shapes and dtypes,
            e.g. the run's fresh initial state; typed PRNG keys in it are restored as typed keys.
        config: if given, must equal the checkpoint's stored config.

    Returns:
        (state, metadata) with numpy leaves (PRNG keys as jax keys).

    Raises:
        CheckpointError: naming the file and what differs.
    """
    path = Path(path)
    meta = read_metadata(path) if config is None else check_config(path, config)
    expected = _leaf_descriptions(template)
    saved = meta["leaves"]
    if meta["treedef"] != str(jax.tree.structure(template)) or len(saved) != len(expected):
        raise CheckpointError(
            f"checkpoint {path / 'meta.json'} holds a differently structured state "
            f"({len(saved)} leaves, expected {len(expected)}); it belongs to another agent, "
            "environment or code version"
        )
    for s, e in zip(saved, expected, strict=True):
        if (s["path"], s["shape"], s["dtype"]) != (e["path"], e["shape"], e["dtype"]):
            raise CheckpointError(
                f"checkpoint {path / 'meta.json'}: leaf {s['path']} is {s['dtype']}{s['shape']} "
                f"but this run expects {e['path']} as {e['dtype']}{e['shape']}"
            )
    npz_file = path / "state.npz"
    try:
        with np.load(npz_file, allow_pickle=False) as data:
            host_leaves = [np.array(data[f"leaf_{i}"]) for i in range(len(saved))]
    except READ_ERRORS as e:  # EOFError (empty), BadZipFile, KeyError (missing leaf), OSError...
        raise CheckpointError(
            f"checkpoint data {npz_file} is corrupt or truncated ({type(e).__name__}: {e})"
        ) from e
    for i, (x, s) in enumerate(zip(host_leaves, saved, strict=True)):
        if list(x.shape) != s["shape"] or str(x.dtype) != s["dtype"]:
            raise CheckpointError(
                f"checkpoint data {npz_file}: leaf_{i} ({s['path']}) is {x.dtype}{list(x.shape)}, "
                f"meta.json says {s['dtype']}{s['shape']}"
            )
    leaves = []
    for x, t in zip(host_leaves, jax.tree.leaves(template), strict=True):
        if _is_prng_key(t):
            leaves.append(jax.random.wrap_key_data(x, impl=jax.random.key_impl(t)))
        else:
            leaves.append(x)
    return jax.tree.unflatten(jax.tree.structure(template), leaves), meta


def restore_latest(
    ckpt_dir: str | os.PathLike,
    template: PyTree,
    config: dict[str, Any] | None = None,
    *,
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
            state, meta = load_checkpoint(path, template, config)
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
    path = Path(path)
    target = path.with_name(f"unreadable_{path.name}")
    n = 1
    while target.exists():
        target = path.with_name(f"unreadable_{path.name}_{n}")
        n += 1
    os.replace(path, target)
    return target
