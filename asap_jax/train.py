"""Deprecated alias of `asap_jax.training` (and of `asap_jax.acting` for ``evaluate``).

The training driver lives in the package `asap_jax.training` (`state`, `loop`, `sac`, `ppo`,
`runner`) and evaluation in `asap_jax.acting`. This module keeps ``from asap_jax.training import
...`` working; import from `asap_jax.training` instead.
"""

from __future__ import annotations

import warnings

from asap_jax import acting
from asap_jax.training import (
    NON_FINITE_HINT,
    CompactReplay,
    History,
    Programs,
    TrainConfig,
    Trainer,
    TrainState,
    check_chunk_metrics,
    compile_run,
    make_train,
    replay_item_spec,
    run,
    run_config_dict,
)

warnings.warn(
    "asap_jax.train is deprecated: import from asap_jax.training (and asap_jax.acting for "
    "evaluate)",
    DeprecationWarning,
    stacklevel=2,
)


def evaluate(env, env_params, policy_fn, key, num_episodes, max_steps):
    """Means over episodes of `asap_jax.acting.evaluate` (see `acting.summarise_episodes`)."""
    return acting.summarise_episodes(
        acting.evaluate(env, env_params, policy_fn, key, num_episodes, max_steps)
    )


__all__ = [
    "NON_FINITE_HINT",
    "CompactReplay",
    "History",
    "Programs",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "check_chunk_metrics",
    "compile_run",
    "evaluate",
    "make_train",
    "replay_item_spec",
    "run",
    "run_config_dict",
]
