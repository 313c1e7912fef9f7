"""Shared pieces of the benchmark scripts: timing, machine description, table and JSON output."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax


def machine() -> dict[str, Any]:
    """What the numbers were measured on (the comparison reports' description plus devices)."""
    from experiments.compare import machine_info

    return {**machine_info(), "devices": [str(d) for d in jax.devices()]}


def block(tree: Any) -> Any:
    """Wait for every array in ``tree``."""
    return jax.block_until_ready(tree)


def time_call(fn: Callable[[], Any], repeats: int = 3) -> tuple[float, float]:
    """Run ``fn`` once to compile and warm up, then ``repeats`` times.

    Returns:
        ``(compile_seconds, best_seconds)``: the first call's time and the fastest repeat.
    """
    start = time.perf_counter()
    block(fn())
    compile_s = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        block(fn())
        best = min(best, time.perf_counter() - start)
    return compile_s, best


def print_table(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """Print a Markdown table (so it pastes straight into the README)."""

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


def write_json(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` plus the machine description to ``path`` (atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine(), "unix_time": time.time(), **payload}
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=float))
    os.replace(tmp, path)
    print(f"wrote {path}")
    return path
