"""Checks of configuration values at the edge: type, finiteness and range, with clear messages.

Every check names the owner (a config class), the field, the value given and what is allowed,
e.g. ``HighwayConfig.first_block_m must be a finite number > 0 (m), got nan.`` A value of the
wrong type (a string, a list where a number is expected, a bool or a float where an integer is
expected) raises ``ConfigTypeError``, which is both a ``TypeError`` and a ``ValueError``, so
callers that catch either see it. ``envs`` owns this module (it must not import ``asap_jax``);
``asap_jax`` and ``experiments`` use it too.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np


class ConfigTypeError(TypeError, ValueError):
    """A configuration value has the wrong type (also a ``ValueError``)."""


class NonFiniteLossError(FloatingPointError):
    """A training loss or metric became NaN or infinite; the run stops instead of continuing."""


def describe(value: Any) -> str:
    """A short, readable rendering of ``value`` for error messages."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, np.ndarray):
        if value.size == 1:
            return describe(value.reshape(()).item())
        return f"an array of shape {value.shape}"
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _got(value: Any, with_type: bool = False) -> str:
    text = f"got {describe(value)}"
    if with_type:
        text += f" ({type(value).__name__})"
    return text + "."


def _fmt(x: float) -> str:
    return str(int(x)) if is_integer(x) else f"{x:g}"


def _bounds(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {_fmt(lo)}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {_fmt(hi)}"
    return ""


def _in_bounds(x: Any, lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> Any:
    ok = np.ones(np.shape(x), bool)
    if lo is not None:
        ok &= (x > lo) if lo_open else (x >= lo)
    if hi is not None:
        ok &= (x < hi) if hi_open else (x <= hi)
    return ok


def _unit(unit: str | None) -> str:
    return f" ({unit})" if unit else ""


def _allowed(
    lo: float | None, hi: float | None, lo_open: bool, hi_open: bool, unit: str | None
) -> str:
    """ "a finite number > 0 (m)" and the like, for messages."""
    bound = _bounds(lo, hi, lo_open, hi_open)
    return "a finite number" + (f" {bound}" if bound else "") + _unit(unit)


def is_number(value: Any) -> bool:
    """A real scalar (Python or NumPy int/float), not a bool."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )


def _finite(value: Any) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a float
        return False


def is_integer(value: Any) -> bool:
    """A Python or NumPy integer, not a bool."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def check_number(
    owner: str,
    name: str,
    value: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str | None = None,
    allow_none: bool = False,
) -> Any:
    """A finite real number inside the given bounds.

    Args:
        owner: the class the field belongs to (``"HighwayConfig"``).
        name: the field.
        value: the value given.
        lo, hi: bounds (None: unbounded on that side).
        lo_open, hi_open: exclude the bound itself.
        unit: SI unit quoted in the message.
        allow_none: ``None`` is accepted (an optional setting).

    Returns:
        ``value`` unchanged.

    Raises:
        ConfigTypeError: not a real number (a string, a bool, a list, ...).
        ValueError: NaN, infinite or out of bounds.
    """
    if allow_none and value is None:
        return value
    allowed = _allowed(lo, hi, lo_open, hi_open, unit)
    if allow_none:
        allowed += " or None"
    if not is_number(value):
        raise ConfigTypeError(f"{owner}.{name} must be {allowed}, {_got(value, True)}")
    if not _finite(value) or not bool(_in_bounds(value, lo, hi, lo_open, hi_open)):
        raise ValueError(f"{owner}.{name} must be {allowed}, {_got(value)}")
    return value


check_range = check_number


def check_finite(owner: str, name: str, value: Any, unit: str | None = None) -> Any:
    """A finite real number (no bounds). Returns ``value``."""
    return check_number(owner, name, value, unit=unit)


def check_int(
    owner: str,
    name: str,
    value: Any,
    *,
    lo: int | None = None,
    hi: int | None = None,
    allow_none: bool = False,
    what: str = "an integer",
) -> Any:
    """An integer (not a bool, not a float) inside ``[lo, hi]``. Returns ``int(value)``.

    Raises:
        ConfigTypeError: not an integer.
        ValueError: out of bounds.
    """
    if allow_none and value is None:
        return value
    allowed = " ".join(s for s in (what, _bounds(lo, hi, False, False)) if s)
    if allow_none:
        allowed += " or None"
    if not is_integer(value):
        raise ConfigTypeError(f"{owner}.{name} must be {allowed}, {_got(value, True)}")
    if not bool(_in_bounds(value, lo, hi, False, False)):
        raise ValueError(f"{owner}.{name} must be {allowed}, {_got(value)}")
    return int(value)


def check_bool(owner: str, name: str, value: Any) -> bool:
    """``True`` or ``False`` (a NumPy bool too). Returns ``bool(value)``."""
    if not isinstance(value, bool | np.bool_):
        raise ConfigTypeError(f"{owner}.{name} must be True or False, {_got(value, True)}")
    return bool(value)


def check_type(owner: str, name: str, value: Any, types: type | tuple[type, ...]) -> Any:
    """An instance of ``types``. Returns ``value``.

    Raises:
        ConfigTypeError: of another type.
    """
    if not isinstance(value, types):
        names = (
            types.__name__ if isinstance(types, type) else " or ".join(t.__name__ for t in types)
        )
        raise ConfigTypeError(f"{owner}.{name} must be a {names}, {_got(value, True)}")
    return value


def check_choice(owner: str, name: str, value: Any, choices: Iterable[Any]) -> Any:
    """One of ``choices``. Returns ``value``."""
    choices = tuple(choices)
    try:
        ok = value in choices
    except TypeError:  # unhashable or incomparable
        ok = False
    if not ok:
        listed = ", ".join(repr(c) for c in choices)
        raise ValueError(f"{owner}.{name} must be one of {listed}, {_got(value)}")
    return value


def check_pair(
    owner: str,
    name: str,
    value: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    strict: bool = False,
    unit: str | None = None,
) -> tuple[Any, Any]:
    """A (low, high) pair of finite numbers inside the bounds with low <= high (< if strict).

    Returns:
        The pair as a tuple.

    Raises:
        ConfigTypeError: not a sequence of two real numbers.
        ValueError: non-finite, out of bounds or low above high.
    """
    order = "low < high" if strict else "low <= high"
    bounds = _bounds(lo, hi, lo_open, hi_open)
    allowed = f"a (low, high) pair of finite numbers{' ' + bounds if bounds else ''}"
    allowed += f"{_unit(unit)} with {order}"
    if (
        isinstance(value, str | bytes)
        or not isinstance(value, Sequence | np.ndarray)
        or len(value) != 2
        or not all(is_number(v) for v in value)
    ):
        raise ConfigTypeError(f"{owner}.{name} must be {allowed}, {_got(value, True)}")
    low, high = value
    finite = _finite(low) and _finite(high)
    inside = finite and all(bool(_in_bounds(v, lo, hi, lo_open, hi_open)) for v in value)
    ordered = low < high if strict else low <= high
    if not (inside and ordered):
        raise ValueError(f"{owner}.{name} must be {allowed}, {_got(tuple(value))}")
    return tuple(value)


def check_int_tuple(
    owner: str,
    name: str,
    value: Any,
    *,
    lo: int | None = 1,
    nonempty: bool = True,
) -> tuple[int, ...]:
    """A sequence of integers >= ``lo`` (non-empty unless told). Returns a tuple of ints."""
    bound = _bounds(lo, None, False, False)
    allowed = f"a {'non-empty ' if nonempty else ''}tuple of integers{' ' + bound if bound else ''}"
    if (
        isinstance(value, str | bytes)
        or not isinstance(value, Sequence | np.ndarray)
        or not all(is_integer(v) for v in value)
    ):
        raise ConfigTypeError(f"{owner}.{name} must be {allowed}, {_got(value, True)}")
    if (nonempty and len(value) == 0) or not all(
        bool(_in_bounds(v, lo, None, False, False)) for v in value
    ):
        raise ValueError(f"{owner}.{name} must be {allowed}, {_got(tuple(value))}")
    return tuple(int(v) for v in value)


def check_array(
    owner: str,
    name: str,
    value: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str | None = None,
    float32: bool = False,
) -> None:
    """Every element of a concrete scalar or array is finite and inside the bounds.

    With ``float32`` the values must also stay finite when cast to float32.

    Tracers (values inside ``jit``/``vmap``) are skipped: they can only be checked where they
    are concrete, on the host.

    Raises:
        ConfigTypeError: not numeric.
        ValueError: some element is non-finite or out of bounds (the first one is quoted).
    """
    import jax

    if isinstance(value, jax.core.Tracer):
        return
    allowed = _allowed(lo, hi, lo_open, hi_open, unit)
    if isinstance(value, bool | np.bool_ | str | bytes):
        raise ConfigTypeError(f"{owner}.{name} must be {allowed}, {_got(value, True)}")
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError) as err:
        raise ConfigTypeError(f"{owner}.{name} must be {allowed}, {_got(value, True)}") from err
    if a.dtype == object:
        raise ConfigTypeError(f"{owner}.{name} must be {allowed}, {_got(value, True)}")
    checks = [(np.isfinite(a) & _in_bounds(a, lo, hi, lo_open, hi_open), allowed)]
    if float32:
        f32 = np.finfo(np.float32).max
        checks.append((np.abs(a) <= f32, f"{allowed}, within float32 range (±{f32:.3g})"))
    for ok, what in checks:
        if not np.all(ok):
            bad = ~ok
            first = a[bad].reshape(-1)[0]
            where = "" if a.ndim == 0 else f" (element {np.argwhere(bad)[0].tolist()} of {a.shape})"
            raise ValueError(f"{owner}.{name} must be {what}, got {describe(first)}{where}.")


def check_finite_metrics(
    values: Mapping[str, Any], *, where: str, hint: str = "", mask: Any = None
) -> None:
    """Raise ``NonFiniteLossError`` when a loss or metric is NaN or infinite.

    Args:
        values: name → scalar or array (host or device values; tracers are not allowed).
        where: where they come from, e.g. ``"SAC chunk 3 (env step 1200)"``.
        hint: the likely causes, appended to the message.
        mask: optional boolean array broadcast against each value; only entries where it is
            true must be finite (e.g. seeds that made updates in the chunk).

    Raises:
        NonFiniteLossError: names every non-finite metric and its value.
    """
    bad = []
    for name, value in values.items():
        a = np.asarray(value, np.float64)
        nonfinite = ~np.isfinite(a)
        if mask is not None:
            nonfinite &= np.broadcast_to(np.asarray(mask, bool), a.shape)
        if np.any(nonfinite):
            bad.append(f"{name}={describe(a[nonfinite].reshape(-1)[0])}")
    if bad:
        message = f"non-finite training values in {where}: {', '.join(bad)}."
        if hint:
            message += f" {hint}"
        raise NonFiniteLossError(message)


def check_action(owner: str, action: Any, size: int, layout: str = "") -> Any:
    """One action of shape ``(size,)`` with a floating dtype, as an array (checked at trace time).

    Only the static shape and dtype are checked, so this works on tracers inside ``jit`` and
    ``vmap`` (where it sees the per-environment shape) and changes no value.

    Args:
        owner: the entry point, e.g. ``"HighwayEnv.step"``.
        action: the action given (array-like).
        size: the expected length.
        layout: what the components are, e.g. ``"[steer, accel]"``.

    Returns:
        ``jnp.asarray(action)``.

    Raises:
        ValueError: wrong shape or a non-floating dtype; the message names the expected shape.
    """
    import jax.numpy as jnp

    action = jnp.asarray(action)
    expected = f"shape ({size},)" + (f" {layout}" if layout else "") + " in [-1, 1]"
    if action.shape != (size,):
        raise ValueError(
            f"{owner}: action must have {expected}; got shape {action.shape}. Batch with jax.vmap."
        )
    if not jnp.issubdtype(action.dtype, jnp.floating):
        raise ValueError(
            f"{owner}: action must be a float array of {expected}; got {action.dtype}."
        )
    return action


def check_key(owner: str, key: Any) -> Any:
    """One PRNG key: a typed key of shape () or a raw uint32 key of shape (2,) (trace time).

    Raises:
        ValueError: anything else, e.g. a batch of keys (batch with ``jax.vmap``) or an integer
            seed (wrap it in ``jax.random.key``).
    """
    import jax
    import jax.numpy as jnp

    dtype, shape = getattr(key, "dtype", None), getattr(key, "shape", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        if shape == ():
            return key
    elif dtype == jnp.uint32 and shape == (2,):
        return key
    got = f"shape {shape}, dtype {dtype}" if dtype is not None else type(key).__name__
    raise ValueError(
        f"{owner}: key must be one PRNG key (jax.random.key(seed), shape (), or "
        f"jax.random.PRNGKey(seed), shape (2,) uint32); got {got}. Batch with jax.vmap."
    )
