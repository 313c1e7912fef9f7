"""Host-side file and machine utilities: JSON conversion, atomic writes, machine description.

Nothing here is traced; these helpers serve the experiment drivers, the trainer's checkpoint
metadata and the benchmark scripts alike.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import os
import platform
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

__all__ = ["machine_info", "to_jsonable", "write_bytes_atomic", "write_json_atomic"]


def to_jsonable(value: Any) -> Any:
    """``value`` as plain JSON values (dicts with string keys, lists, numbers, strings, None).

    Conversions, applied recursively:

    * dataclass instances → dicts of their fields; mappings → dicts with ``str`` keys;
      lists and tuples (NamedTuples included) → lists;
    * NumPy scalars → Python scalars; NumPy and JAX arrays → nested lists (typed PRNG keys
      through their key data);
    * paths → strings; dtypes → their name (``"float32"``); classes → their ``__name__``;
    * ``str``, ``int``, ``float`` (NaN and ±inf included), ``bool`` and ``None`` unchanged;
    * anything else → its ``repr``.

    Args:
        value: any Python value.

    Returns:
        A value that ``json.dumps`` accepts.
    """
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if value is None or isinstance(value, str | bool | int | float):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, jax.Array):
        if jax.dtypes.issubdtype(value.dtype, jax.dtypes.prng_key):
            value = jax.random.key_data(value)
        return np.asarray(value).tolist()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, np.dtype):
        return str(value)
    if isinstance(value, type):
        return value.__name__
    return repr(value)


def _fsync_dir(path: Path) -> None:
    """Flush a directory entry (the rename) to disk where the OS allows it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Writes ``data`` to ``path`` so that a crash leaves the old file or the new one, never a
    truncated one.

    The bytes go to a uniquely named temporary file in the same directory (created with the
    usual permissions), which is fsynced and renamed over ``path`` with ``os.replace``; the
    directory is then fsynced so the rename itself survives a power loss. Missing parent
    directories are created.

    Args:
        path: destination file.
        data: the complete new contents.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def write_json_atomic(path: str | os.PathLike, payload: Any) -> Path:
    """Writes ``to_jsonable(payload)`` as indented JSON (UTF-8) with :func:`write_bytes_atomic`.

    Args:
        path: destination file.
        payload: anything :func:`to_jsonable` converts.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    return write_bytes_atomic(path, json.dumps(to_jsonable(payload), indent=2).encode())


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict[str, Any]:
    """What a measurement ran on, in one schema for reports and benchmarks.

    Returns:
        A JSON-able dict: ``cpu`` (model name from ``/proc/cpuinfo``, else
        ``platform.processor()``), ``cores`` (``os.cpu_count()``), ``python`` (version),
        ``jax`` (version), ``backend`` (JAX's default backend), ``devices`` (``str`` of each JAX
        device), ``platform`` (``platform.platform()``) and ``load_average`` (the 1-, 5- and
        15-minute load averages now, or None where the OS has none), and ``packages`` (the
        installed versions of jaxlib, numpy and scipy, None for one that is not installed: a
        same-run ratio against a NumPy or SciPy baseline depends on them).
    """
    try:
        load: list[float] | None = [float(x) for x in os.getloadavg()]
    except (AttributeError, OSError):
        load = None
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "platform": platform.platform(),
        "load_average": load,
        "packages": {name: _version(name) for name in ("jaxlib", "numpy", "scipy")},
    }


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None
