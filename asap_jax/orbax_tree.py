"""The building blocks of `asap_jax.checkpoint`: pytrees in committed orbax directories.

Every directory `asap_jax.checkpoint` writes is an orbax composite item: a PyTree item of
arrays, a `meta/metadata` JSON describing it (format version, kind, every leaf's path, key
names, shape and dtype) and orbax's commit marker `commit_success.txt`, written last. This
module describes trees, reads and validates the JSON, restores a tree (or one subtree) into a
template, and does the file operations around a save (moving an old directory out of the way,
fsyncing the new one) on the primary host of a multi-host run. Host side only.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from asap_jax.files import READ_ERRORS, FileValidationError
from asap_jax.types import PyTree

FORMAT_VERSION = 2
COMMIT = "commit_success.txt"
META = "meta/metadata"


def is_prng_key(x: Any) -> bool:
    """Whether `x` (an array or a shape/dtype struct) holds typed PRNG keys."""
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _key_name(entry: Any) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def describe_leaves(tree: PyTree) -> list[dict[str, Any]]:
    """Path (`jax.tree_util.keystr`), key names, shape and dtype of every leaf of `tree`.

    Typed PRNG keys are described by their key data (e.g. uint32 (..., 2)) with `prng_key` set.
    """
    out = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        is_key = is_prng_key(leaf)
        spec = jax.eval_shape(jax.random.key_data, leaf) if is_key else leaf
        dtype = spec.dtype if hasattr(spec, "dtype") else np.asarray(spec).dtype
        out.append(
            {
                "path": jax.tree_util.keystr(path),
                "keys": [_key_name(p) for p in path],
                "shape": list(np.shape(spec)),
                "dtype": str(np.dtype(dtype)),
                "prng_key": is_key,
            }
        )
    return out


def read_description(path: Path, what: str, error: type[FileValidationError]) -> dict[str, Any]:
    """The metadata JSON of the committed orbax directory `path`.

    Args:
        path: the directory.
        what: what it should hold, for the messages (e.g. "checkpoint").
        error: the exception raised.

    Raises:
        error: `path` is missing or unfinished (no commit marker), its JSON is unreadable, of
            another format version, or lacks a well-formed leaf list.
    """
    if not (path / COMMIT).is_file():
        reason = "does not exist" if not path.exists() else f"holds no {COMMIT}"
        raise error(
            f"{path} is not a finished {what}: it {reason} (an interrupted write, or a directory "
            "another program wrote)"
        )
    meta_file = path / META
    try:
        meta = json.loads(meta_file.read_text(encoding="utf-8"))
    except READ_ERRORS as e:
        raise error(
            f"{what} metadata {meta_file} is unreadable ({type(e).__name__}: {e}); the {what} is "
            "truncated or corrupt"
        ) from e
    if not isinstance(meta, dict):
        raise error(
            f"{what} metadata {meta_file} holds a JSON {type(meta).__name__}, not a {what} "
            "description"
        )
    if meta.get("format_version") != FORMAT_VERSION:
        raise error(
            f"{meta_file} has format version {meta.get('format_version')!r}; this code reads "
            f"version {FORMAT_VERSION}"
        )
    leaves = meta.get("leaves")
    if not isinstance(leaves, list) or not all(
        isinstance(leaf, dict) and {"path", "keys", "shape", "dtype"} <= set(leaf)
        for leaf in leaves
    ):
        raise error(f"{what} metadata {meta_file} lacks a well-formed leaf list")
    return meta


def _restore_target(template: PyTree) -> PyTree:
    """Shape/dtype structs: on the template's sharding for jax arrays, else restored as NumPy."""

    def leaf(x: Any) -> jax.ShapeDtypeStruct:
        if isinstance(x, jax.ShapeDtypeStruct):
            return x
        if isinstance(x, jax.Array):
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
        return jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype)

    return jax.tree.map(leaf, template)


def restore(
    item: Path, template: PyTree, part: Sequence[str], error: type[FileValidationError], what: str
) -> PyTree:
    """Reads the orbax PyTree item directory `item` into the structure of `template`.

    Args:
        item: e.g. `<checkpoint>/state`.
        template: arrays or `jax.ShapeDtypeStruct`s; jax arrays are restored onto their
            sharding, everything else as NumPy arrays; typed PRNG keys as typed keys.
        part: names leading from the saved tree's root to the subtree `template` describes
            (empty: the whole tree); only that subtree is read.
        error: raised with the directory and the reason when orbax cannot read it.
        what: what it holds, for the message.
    """
    target = _restore_target(template)
    for name in reversed(part):
        target = {name: target}
    args = ocp.args.PyTreeRestore(
        item=target,
        restore_args=ocp.checkpoint_utils.construct_restore_args(target),
        partial_restore=bool(part),
    )
    try:
        with ocp.PyTreeCheckpointer() as checkpointer:
            restored = checkpointer.restore(item, args=args)
        for name in part:
            restored = restored[name]
    except (*READ_ERRORS, RuntimeError) as err:
        reason = (str(err).strip().splitlines() or [""])[0].split(" [tensorstore_spec")[0]
        raise error(
            f"{what} data {item} is corrupt or truncated ({type(err).__name__}: {reason})"
        ) from err
    return restored


def is_primary() -> bool:
    """Whether this process does the file operations of a multi-host run."""
    return jax.process_index() == 0


def sync(name: str) -> None:
    """A barrier across processes (nothing with one process)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def _fsync(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """Flushes every file and directory under `root`, and `root`'s entry, to disk."""
    if not is_primary():
        return
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            _fsync(os.path.join(dirpath, name))
        _fsync(dirpath)
    _fsync(root.parent)


def set_aside(path: Path) -> Path:
    """Renames `path` to `unreadable_<name>[_<n>]` beside it and returns the new path."""
    target = path.with_name(f"unreadable_{path.name}")
    n = 1
    while target.exists():
        target = path.with_name(f"unreadable_{path.name}_{n}")
        n += 1
    os.replace(path, target)
    return target


@contextlib.contextmanager
def vacated(final: Path) -> Iterator[Path | None]:
    """Clears `final` for a new save inside the block.

    A committed directory there is moved to a hidden name, yielded, and moved back if the block
    raises before a new `final` exists; the caller deletes it (`remove`) once the new one is
    committed. An unfinished or foreign directory there is `set_aside`.
    """
    hidden = None
    if is_primary() and final.exists():
        if (final / COMMIT).is_file():
            hidden = final.with_name(f".replaced_{final.name}_{os.getpid()}")
            os.replace(final, hidden)
        else:
            set_aside(final)
    sync(f"asap_jax.orbax_tree.vacated:{final}")
    try:
        yield hidden
    except BaseException:
        restore_replaced(hidden, final)
        raise


def restore_replaced(hidden: Path | None, final: Path) -> None:
    """Moves a directory `vacated` hid back to `final` unless a new one was committed there."""
    if hidden is not None and is_primary() and not final.exists():
        os.replace(hidden, final)


def remove(path: Path | None) -> None:
    """Deletes a directory `vacated` hid (on the primary host)."""
    if path is not None and is_primary():
        shutil.rmtree(path, ignore_errors=True)
