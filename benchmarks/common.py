"""The benchmark harness: timing with compile time apart, a Markdown table, JSON results.

Every script in ``benchmarks/`` times with :func:`time_jitted` (or :func:`run_times` for code
that compiles nothing), prints with :func:`print_table` and writes with :func:`write_result`,
which records the machine in the schema of :func:`asap_jax.io.machine_info`.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax

from asap_jax.io import machine_info, write_json_atomic

__all__ = ["Timing", "print_table", "run_times", "time_jitted", "write_result"]


class Timing(NamedTuple):
    """What :func:`time_jitted` measured.

    Attributes:
        compile_s: s to trace, lower and compile (see :func:`time_jitted`).
        run_s_median: median s per call over the repeats.
        run_s_min: fastest repeat, s per call.
        run_s_max: slowest repeat, s per call.
        result: the output of the last call (ready).
    """

    compile_s: float
    run_s_median: float
    run_s_min: float
    run_s_max: float
    result: Any

    def as_dict(self) -> dict[str, float]:
        """The four timings, for a JSON result."""
        return {k: v for k, v in self._asdict().items() if k != "result"}


def run_times(
    fn: Callable[..., Any], *args: Any, repeats: int = 3, min_seconds: float = 0.0
) -> tuple[list[float], Any]:
    """Seconds per call of ``fn(*args)``, one figure per repeat, each blocking on the result.

    Args:
        fn: the callable (already compiled and warm, if it compiles).
        *args: its arguments, the same for every call.
        repeats: number of figures.
        min_seconds: each repeat calls ``fn`` until this many s have passed (at least once) and
            reports the mean time per call.

    Returns:
        ``(seconds_per_call, result)``: ``repeats`` figures and the last call's output.
    """
    times, result = [], None
    for _ in range(repeats):
        calls, start = 0, time.perf_counter()
        while True:
            result = jax.block_until_ready(fn(*args))
            calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_seconds:
                break
        times.append(elapsed / calls)
    return times, result


def time_jitted(
    fn: Callable[..., Any], *args: Any, repeats: int = 3, min_seconds: float = 0.0
) -> Timing:
    """Compile time and run time of ``fn(*args)``, apart.

    A ``jax.jit`` function is compiled ahead of time for ``args`` (``fn.lower(*args).compile()``,
    timed as ``compile_s``), run once untimed, then timed as the compiled program. Any other
    callable (e.g. Python that calls jitted functions) is called once, and ``compile_s`` is that
    first call's time minus the median run time.

    Args:
        fn: a jitted function or any callable returning JAX values.
        *args: its arguments, the same for every call.
        repeats: timed repeats (>= 1).
        min_seconds: minimum s per repeat (see :func:`run_times`).

    Returns:
        A :class:`Timing`.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}.")
    lower = getattr(fn, "lower", None)
    start = time.perf_counter()
    if lower is not None:
        fn = lower(*args).compile()
        compile_s = time.perf_counter() - start
        jax.block_until_ready(fn(*args))
    else:
        jax.block_until_ready(fn(*args))
        compile_s = None
        first_s = time.perf_counter() - start
    times, result = run_times(fn, *args, repeats=repeats, min_seconds=min_seconds)
    median = statistics.median(times)
    if compile_s is None:
        compile_s = max(first_s - median, 0.0)
    return Timing(compile_s, median, min(times), max(times), result)


def print_table(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """Prints a Markdown table (so it pastes straight into the README)."""

    def fmt(x: Any) -> str:
        if isinstance(x, float):
            if x == 0 or 1e-2 <= abs(x) < 1e6:
                return f"{x:,.2f}" if abs(x) < 100 else f"{x:,.0f}"
            return f"{x:.3g}"
        return str(x)

    print(f"\n### {title}\n")
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" for _ in header) + "|")
    for row in rows:
        print("| " + " | ".join(fmt(x) for x in row) + " |")
    print()


def write_result(path: str | Path, payload: dict[str, Any]) -> Path:
    """Writes ``{"machine": machine_info(), "unix_time": ..., **payload}`` to ``path`` atomically.

    Args:
        path: the JSON file (parent folders are created).
        payload: the benchmark's results (anything :func:`asap_jax.io.to_jsonable` converts).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = write_json_atomic(path, {"machine": machine_info(), "unix_time": time.time(), **payload})
    print(f"wrote {path}")
    return path
