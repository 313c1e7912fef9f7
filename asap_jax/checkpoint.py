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
mismatch; nothing is ever written while loading.
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from asap_jax.types import PyTree

FORMAT_VERSION = 1
_PREFIX = "chunk_"


class CheckpointError(RuntimeError):
    """A checkpoint is unreadable or incompatible with the current run."""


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
        with open(meta_file) as f:
            meta = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint metadata {meta_file} is unreadable: {e}") from e
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{meta_file} has format version {meta.get('format_version')!r}; this code reads "
            f"version {FORMAT_VERSION}"
        )
    return meta


def _config_diff(saved: Any, current: Any, prefix: str = "") -> list[str]:
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for k in sorted(set(saved) | set(current)):
            name = f"{prefix}.{k}" if prefix else str(k)
            if k not in saved:
                out.append(f"{name}: missing in checkpoint, now {current[k]!r}")
            elif k not in current:
                out.append(f"{name}: {saved[k]!r} in checkpoint, absent now")
            else:
                out.extend(_config_diff(saved[k], current[k], name))
        return out
    return [] if saved == current else [f"{prefix}: {saved!r} in checkpoint, {current!r} now"]


def check_config(path: str | os.PathLike, config: dict[str, Any]) -> dict[str, Any]:
    """Raises CheckpointError unless checkpoint `path` was written with `config`.

    Returns:
        The checkpoint's metadata.
    """
    path = Path(path)
    meta = read_metadata(path)
    diff = _config_diff(meta["config"], config)
    if diff:
        raise CheckpointError(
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
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
        raise CheckpointError(f"checkpoint data {npz_file} is corrupt or truncated: {e}") from e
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
