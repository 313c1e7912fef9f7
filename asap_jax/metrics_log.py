"""Host-side metric sinks: tensorboardX scalars, a JSON-lines file and a rich progress bar.

Called between jitted chunks only; nothing here runs inside `jit`. A record is a flat dict with
`chunk` and `env_steps` plus `train/...` and `eval/...` entries whose values are floats, None
(no data this chunk, e.g. no episode ended) or, for multi-seed runs, lists with one value per
seed. Tensorboard gets the mean over seeds; the JSON lines keep every seed.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np


def _mean(value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, list | tuple):
        vals = [v for v in value if v is not None and not math.isnan(v)]
        return float(np.mean(vals)) if vals else None
    value = float(value)
    return None if math.isnan(value) else value


def read_jsonl(path: str | os.PathLike) -> list[dict[str, Any]]:
    """All records of a metrics.jsonl file (empty list if it does not exist)."""
    path = Path(path)
    if not path.exists():
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


class MetricsLogger:
    """Writes records to `<run_dir>/metrics.jsonl` and tensorboard `<run_dir>/tb`.

    Args:
        run_dir: output directory (created).
        tensorboard: write tensorboardX event files.
        history: records to start the JSON-lines file with (on resume, the checkpoint's
            history); the file is rewritten so it never holds records from chunks that a
            resumed run will redo.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        *,
        tensorboard: bool = True,
        history: list[dict[str, Any]] | None = None,
    ):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl_path = self.run_dir / "metrics.jsonl"
        with open(self.jsonl_path, "w") as f:
            for record in history or []:
                f.write(json.dumps(record) + "\n")
        self._writer = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._writer = SummaryWriter(logdir=str(self.run_dir / "tb"))

    def log(self, record: dict[str, Any]) -> None:
        """Appends one record; numeric `train/`, `eval/` and `time/` entries go to tensorboard."""
        with open(self.jsonl_path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self._writer is None:
            return
        step = int(record["env_steps"])
        for name, value in record.items():
            if not name.startswith(("train/", "eval/", "time/")):
                continue
            scalar = _mean(value)
            if scalar is not None:
                self._writer.add_scalar(name, scalar, global_step=step)
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class ProgressBar:
    """A rich progress bar over chunks, with ETA and a one-line metric summary.

    Args:
        total_chunks: number of chunks of the whole run.
        completed: chunks already done (resume).
        enabled: False gives a no-op bar (tests, non-interactive jobs).
    """

    SUMMARY_KEYS = (
        ("train/episode_return", "return"),
        ("eval/return", "eval"),
        ("time/env_steps_per_s", "steps/s"),
    )

    def __init__(self, total_chunks: int, completed: int = 0, *, enabled: bool = True):
        self._progress = None
        if not enabled:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._progress = Progress(
            TextColumn("[bold]train"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            TextColumn("{task.fields[summary]}"),
        )
        self._task = self._progress.add_task(
            "train", total=total_chunks, completed=completed, summary=""
        )
        self._progress.start()

    def update(self, record: dict[str, Any]) -> None:
        if self._progress is None:
            return
        parts = [f"steps {int(record['env_steps']):,}"]
        for key, label in self.SUMMARY_KEYS:
            value = _mean(record.get(key))
            if value is not None:
                parts.append(f"{label} {value:.4g}")
        self._progress.update(self._task, advance=1, summary="  ".join(parts))

    def print(self, message: str) -> None:
        if self._progress is None:
            print(message)
        else:
            self._progress.console.print(message)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
