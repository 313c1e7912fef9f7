"""Validated loading of the files a run leaves on disk (host side only).

Every loader in the project raises `FileValidationError` (or a subclass: checkpoints'
`asap_jax.checkpoint.CheckpointError`, demonstrations' `asap_jax.demos.DemoFileError`) whose
message names the file, says what is wrong with it (truncated, not this kind of file, another
format version, another configuration, a leaf of the wrong shape) and what to do. Low-level
errors (`EOFError`, `UnicodeDecodeError`, msgpack, zip and JSON errors, `KeyError`, ...) never
escape a loader without the path.

Files that are derived from a configuration store a *fingerprint* of the configuration sections
that produced them (`fingerprint`), so that a file copied from another run, or left by another
version, is refused instead of being used silently.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

# Everything a corrupt, truncated or foreign file can make a parser raise.
READ_ERRORS = (
    OSError,
    EOFError,
    ValueError,  # json.JSONDecodeError, msgpack's errors, NumPy's format errors
    zipfile.BadZipFile,
    pickle.UnpicklingError,
    UnicodeDecodeError,
    KeyError,
    IndexError,
    AttributeError,
    TypeError,
)


class FileValidationError(ValueError):
    """A file on disk is unreadable, corrupt, of another format version or of another
    configuration; the message names the file and what to do."""


def canonical(value: Any) -> Any:
    """``value`` (JSON-able: dicts, lists, tuples, numbers, strings) as it reads back from JSON."""
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def fingerprint(sections: Any) -> str:
    """A short stable hash of JSON-able configuration ``sections`` (16 hex digits)."""
    text = json.dumps(canonical(sections), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# Settings added after files were written: a saved configuration without one behaved as the
# value recorded here (``register_added_setting``). Each entry: (key, that value, a test of
# the dict the key belongs in).
_ADDED_SETTINGS: list[tuple[str, Any, Callable[[dict], bool]]] = []


def register_added_setting(key: str, before: Any, applies: Callable[[dict], bool]) -> None:
    """Declare that ``key`` was added to the configurations for which ``applies(config)`` holds
    (``config`` the JSON dict the key sits in) and that one saved before it behaved as
    ``before``: ``config_diff`` then takes a missing ``key`` for ``before`` and
    ``fill_added_settings`` writes it in."""
    _ADDED_SETTINGS[:] = [e for e in _ADDED_SETTINGS if e[0] != key]
    _ADDED_SETTINGS.append((key, before, applies))


def _before(saved: dict, key: Any) -> tuple[bool, Any]:
    for name, before, applies in _ADDED_SETTINGS:
        if name == key and applies(saved):
            return True, before
    return False, None


def _each_dict(config: Any, edit: Callable[[dict], None]) -> Any:
    """A copy of JSON-able ``config`` with ``edit`` applied in place to every dict, innermost
    first."""
    if isinstance(config, list):
        return [_each_dict(v, edit) for v in config]
    if not isinstance(config, dict):
        return config
    out = {k: _each_dict(v, edit) for k, v in config.items()}
    edit(out)
    return out


def strip_added_settings(config: Any, since: int = 0) -> Any:
    """``config`` (JSON-able) without the registered added settings that hold the value a
    configuration saved before them had in effect: what such a configuration looked like then
    (a new object; the input is not changed).

    Args:
        config: a JSON-able configuration.
        since: strip only the settings registered from this one on (registration order is the
            order they were added in, so a file written between two additions lacks exactly the
            later ones).
    """

    def strip(d: dict) -> None:
        for name, before, applies in _ADDED_SETTINGS[since:]:
            if name in d and applies(d) and d[name] == before:
                del d[name]

    return _each_dict(config, strip)


def fill_added_settings(saved: Any) -> Any:
    """``saved`` (JSON-able) with every registered added setting it lacks set to the value
    its configuration had in effect (a new object; the input is not changed)."""

    def fill(d: dict) -> None:
        for name, before, applies in _ADDED_SETTINGS:
            if name not in d and applies(d):
                d[name] = before

    return _each_dict(saved, fill)


def config_diff(
    saved: Any,
    current: Any,
    *,
    where: str = "file",
    prefix: str = "",
    new_unset_ok: bool = False,
) -> list[str]:
    """Human-readable differences between two JSON-able configurations, by dotted key.

    With ``new_unset_ok``, a setting missing from ``saved`` whose current value is None (a
    setting added since, left at "not set", i.e. the behaviour of the version without it) is
    not a difference. Neither is a missing setting registered with ``register_added_setting``
    whose current value is the one it was registered with.
    """
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for k in sorted(set(saved) | set(current), key=str):
            name = f"{prefix}.{k}" if prefix else str(k)
            if k not in saved:
                known, before = _before(saved, k)
                if known and current[k] == before:
                    continue
                if not (new_unset_ok and current[k] is None):
                    out.append(f"{name}: missing in {where}, now {current[k]!r}")
            elif k not in current:
                out.append(f"{name}: {saved[k]!r} in {where}, absent now")
            else:
                out.extend(
                    config_diff(
                        saved[k], current[k], where=where, prefix=name, new_unset_ok=new_unset_ok
                    )
                )
        return out
    return [] if saved == current else [f"{prefix}: {saved!r} in {where}, {current!r} now"]


def check_fingerprint(
    path: str | os.PathLike,
    stored: dict[str, Any],
    sections: Any,
    *,
    redo: str,
    error: type[FileValidationError] = FileValidationError,
) -> None:
    """Refuses a file whose stored configuration is not ``sections``.

    Args:
        path: the file (for the message).
        stored: its metadata; ``stored["fingerprint"]`` and ``stored["config"]`` as written.
        sections: the configuration sections this run expects.
        redo: what deleting the file makes the pipeline do (e.g. "recollect them").
        error: the exception type raised.

    Raises:
        error: the file has no fingerprint (an older version wrote it) or another one.
    """
    if "fingerprint" not in stored:
        raise error(
            f"{path} was written by an older version of asap-jax (no configuration "
            f"fingerprint); delete it to {redo}."
        )
    # A file written before a registered setting existed (and so before every later one) matches
    # the settings that reproduce it.
    accepted = [fingerprint(sections)] + [
        fingerprint(strip_added_settings(sections, since)) for since in range(len(_ADDED_SETTINGS))
    ]
    if stored["fingerprint"] in accepted:
        return
    diff = config_diff(stored.get("config"), canonical(sections))
    raise error(
        f"{path} was made with another configuration (fingerprint {stored['fingerprint']}, "
        f"this run {fingerprint(sections)}); it belongs to another run. Delete it to {redo}, "
        "or use the run directory it came from. Differences:\n  " + "\n  ".join(diff or ["?"])
    )


def read_json(path: str | os.PathLike, expect: type | tuple[type, ...] = object) -> Any:
    """The JSON in ``path``, of type ``expect``.

    Raises:
        FileValidationError: missing, unreadable, not JSON, or not an ``expect``.
    """
    path = Path(path)
    try:
        value = json.loads(path.read_text())
    except READ_ERRORS as err:
        raise FileValidationError(
            f"{path} is not readable JSON ({type(err).__name__}: {err}); it is truncated or "
            "not this run's file: delete it to redo what wrote it."
        ) from err
    if not isinstance(value, expect):
        names = (
            expect.__name__ if isinstance(expect, type) else "/".join(t.__name__ for t in expect)
        )
        raise FileValidationError(
            f"{path} holds a JSON {type(value).__name__}, expected a {names}; it is not this "
            "run's file: delete it to redo what wrote it."
        )
    return value


def _shape(x: Any) -> tuple[int, ...]:
    return tuple(x.shape) if hasattr(x, "shape") else np.shape(x)


def _leaf_text(x: Any) -> str:
    return f"{np.dtype(x.dtype)}{list(_shape(x))}"


def check_leaves(
    saved: dict[str, Any], expected: dict[str, Any], *, path: str | os.PathLike, what: str
) -> None:
    """Raises FileValidationError at the first leaf where ``saved`` and ``expected`` differ.

    Args:
        saved: the file's leaves by path (``jax.tree_util.keystr``); values with ``shape`` and
            ``dtype`` (arrays or ``jax.ShapeDtypeStruct``).
        expected: this run's leaves, likewise.
        path: the file (for the message).
        what: what the file holds, e.g. "actor network".
    """
    for name, want in expected.items():
        if name not in saved:
            raise FileValidationError(
                f"{path} is not a {what} of this run: it has no leaf {name} (it holds "
                f"{len(saved)} leaves, this run's {what} {len(expected)}; another "
                "architecture?). Delete it to redo the stage."
            )
        got = saved[name]
        if not hasattr(got, "shape") or not hasattr(got, "dtype"):
            raise FileValidationError(
                f"{path}: leaf {name} is a {type(got).__name__}, not an array. Delete the file "
                "to redo the stage."
            )
        if _shape(got) != _shape(want) or np.dtype(got.dtype) != np.dtype(want.dtype):
            hint = ""
            axes = [(a, b) for a, b in zip(_shape(got), _shape(want), strict=False) if a != b]
            if len(_shape(got)) == len(_shape(want)) and len(axes) == 1:
                hint = f" (network width {axes[0][0]} but this run's config expects {axes[0][1]})"
            raise FileValidationError(
                f"{path}: leaf {name} is {_leaf_text(got)} in the file but {_leaf_text(want)} in "
                f"this run's {what}{hint}; it was written with another configuration. Delete it "
                "to redo the stage."
            )
    extra = sorted(set(saved) - set(expected))
    if extra:
        raise FileValidationError(
            f"{path} is not a {what} of this run: it has the extra leaf {extra[0]} (another "
            "architecture?). Delete it to redo the stage."
        )
