"""What a run records: per-chunk metrics (`History`) and the check that stops a broken run."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from envs import validation


@dataclasses.dataclass
class History:
    """Per-chunk records of a run, against environment steps (for learning curves).

    Attributes:
        records: one dict per completed chunk: `chunk`, `env_steps`, `train/...`, `eval/...`
            (when evaluated) and `time/...` (wall clock; not reproducible). Values are floats or
            None, or per-seed lists for multi-seed runs.
        compile_time_s: seconds spent compiling the chunk function in this call (0 when an
            earlier `run` with the same objects had compiled it).
        interrupted: the run stopped early on SIGINT/SIGTERM (after saving a checkpoint).
    """

    records: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    compile_time_s: float = 0.0
    interrupted: bool = False

    @property
    def train(self) -> list[dict[str, Any]]:
        return [{k: v for k, v in r.items() if not k.startswith("eval/")} for r in self.records]

    @property
    def eval(self) -> list[dict[str, Any]]:
        return [
            {k: v for k, v in r.items() if not k.startswith(("train/", "time/"))}
            for r in self.records
            if any(k.startswith("eval/") for k in r)
        ]

    def curve(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(env_steps, values) of metric `name` over the chunks that recorded it."""
        pts = [(r["env_steps"], r[name]) for r in self.records if r.get(name) is not None]
        if not pts:
            return np.zeros(0), np.zeros(0)
        steps, values = zip(*pts, strict=True)
        return np.asarray(steps), np.asarray(values, dtype=float)


# Chunk metrics that are counts (always finite) and ratios over finished episodes (NaN when no
# episode finished in the chunk, which is fine). Every other `train/` metric is an agent loss or
# statistic, averaged over the chunk's updates: it must be finite whenever updates were made.
_COUNT_METRICS = ("train/episodes", "train/updates", "train/replay_size", "train/reward_per_step")
_EPISODE_METRICS = ("train/episode_return", "train/episode_length")
NON_FINITE_HINT = (
    "Likely causes: a learning rate or reward scale too large for float32, NaN or infinite "
    "observations or rewards from the environment, or NaN initial parameters. The run stopped "
    "without saving this chunk; the newest checkpoint (if any) is the last good state."
)


def check_chunk_metrics(
    metrics: dict[str, Any], env_metric_names: Sequence[str], chunk: int, env_steps: int
) -> None:
    """Stop the run when a chunk's losses or counters are NaN or infinite.

    Args:
        metrics: the chunk's `train/...` metrics (scalars, or per-seed vectors).
        env_metric_names: the environment's episode metrics (ratios over finished episodes,
            allowed to be NaN).
        chunk: 1-based chunk index, for the message.
        env_steps: environment steps after the chunk, for the message.

    Raises:
        NonFiniteLossError: names every non-finite metric, the chunk and the likely causes.
    """
    episodic = {*_EPISODE_METRICS, *(f"train/{n}" for n in env_metric_names)}
    counts = {k: v for k, v in metrics.items() if k in _COUNT_METRICS}
    losses = {
        k: v
        for k, v in metrics.items()
        if k.startswith("train/") and k not in episodic and k not in _COUNT_METRICS
    }
    where = f"chunk {chunk} (env step {env_steps:,})"
    validation.check_finite_metrics(counts, where=where, hint=NON_FINITE_HINT)
    updated = np.asarray(metrics.get("train/updates", 1.0)) > 0
    validation.check_finite_metrics(losses, where=where, hint=NON_FINITE_HINT, mask=updated)


def to_host(x: Any) -> Any:
    """Scalar (or per-seed vector) jax value → float / None / list for JSON."""
    a = np.asarray(jax.device_get(x), dtype=np.float64)
    if a.ndim == 0:
        return None if math.isnan(a) else float(a)
    return [None if math.isnan(v) else float(v) for v in a]
