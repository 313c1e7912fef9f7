"""Training fully on device: collection, replay and SGD in one jitted chunk; logging at the edge.

- `state`: `TrainConfig`, `TrainState`, `Trainer`, `CompactReplay`.
- `loop`: `make_train`, one seed's pure init / iteration / chunk.
- `sac`, `ppo`: the per-algorithm iteration bodies.
- `history`: `History` of a run and the non-finite check of each chunk.
- `runner`: `compile_run` → `Programs`, and `run`, the host loop over chunks (logging,
  evaluation with `asap_jax.acting.evaluate`, checkpoints, SIGINT/SIGTERM, exact resume).
"""

from asap_jax.training.history import NON_FINITE_HINT, History, check_chunk_metrics
from asap_jax.training.loop import Agent, make_train
from asap_jax.training.runner import FAST_COMPILE, Programs, compile_run, run, run_config_dict
from asap_jax.training.state import (
    CompactReplay,
    TrainConfig,
    Trainer,
    TrainState,
    replay_item_spec,
)

__all__ = [
    "FAST_COMPILE",
    "NON_FINITE_HINT",
    "Agent",
    "CompactReplay",
    "History",
    "Programs",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "check_chunk_metrics",
    "compile_run",
    "make_train",
    "replay_item_spec",
    "run",
    "run_config_dict",
]
