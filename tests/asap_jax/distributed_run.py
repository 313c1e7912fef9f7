"""One process of a two-process training run on this machine (see test_train_distributed.py):
``python distributed_run.py <port> <process_id> <run_dir>``; process 0 prints the records."""

from __future__ import annotations

import json
import sys

from asap_jax.training import distributed


def main(port: int, process_id: int, run_dir: str) -> None:
    distributed.initialize(f"localhost:{port}", 2, process_id)
    import jax
    import jax.numpy as jnp

    from asap_jax.agents.sac import SACConfig, make_sac
    from asap_jax.testing.fakes import FAST_COMPILE, PointMass
    from asap_jax.training import run
    from tests.asap_jax.sharded_run import CONFIG, numbers

    env = PointMass()
    sac = make_sac(SACConfig(hidden_sizes=(16,)), (2,), jnp.float32, 2)
    state, history = run(
        CONFIG,
        env,
        env.default_params,
        sac,
        seeds=[0, 1],
        devices=None,
        run_dir=run_dir,
        progress=False,
        tensorboard=False,
        compiler_options=FAST_COMPILE,
    )
    actor = jax.tree.leaves(state.agent.actor_params)[0]
    out = {
        "process_count": jax.process_count(),
        "devices": len(jax.devices()),
        "local_shards": len(actor.addressable_shards),
        "records": numbers(history.records),
    }
    if process_id == 0:
        print(json.dumps(out))


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])
