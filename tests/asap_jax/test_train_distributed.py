"""Two processes on this machine train one run together through `jax.distributed` (localhost
coordinator, CPU collectives over Gloo): each holds one seed's shard, both see the gathered
metrics, process 0 writes the logs once, the checkpoint is complete, and the numbers are the
single-process run's."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.checkpoint import latest_checkpoint, load_checkpoint
from asap_jax.testing.fakes import FAST_COMPILE, PointMass
from asap_jax.training import compile_run, distributed, run
from tests.asap_jax.sharded_run import CONFIG, records_close

SCRIPT = Path(__file__).with_name("distributed_run.py")
ROOT = Path(__file__).parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def together(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("two_processes")
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)
    procs = [
        subprocess.Popen(
            [sys.executable, str(SCRIPT), str(port), str(i), str(run_dir)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for i in range(2)
    ]
    outs = []
    for p in procs:
        try:
            outs.append(p.communicate(timeout=600))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-4000:]
    return run_dir, json.loads(outs[0][0].strip().splitlines()[-1])


def test_two_processes_train_the_seeds_of_one_run(together):
    _, out = together
    assert out["process_count"] == 2 and out["devices"] == 2
    assert out["local_shards"] == 1  # each process holds one seed


def test_they_give_the_single_process_numbers(together):
    _, out = together
    env = PointMass()
    sac = make_sac(SACConfig(hidden_sizes=(16,)), (2,), jnp.float32, 2)
    _, alone = run(
        CONFIG,
        env,
        env.default_params,
        sac,
        seeds=[0, 1],
        progress=False,
        tensorboard=False,
        compiler_options=FAST_COMPILE,
    )
    assert records_close(alone.records, out["records"])


def test_process_zero_writes_the_logs_once_and_the_checkpoint_is_whole(together):
    run_dir, out = together
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == CONFIG.num_chunks
    latest = latest_checkpoint(run_dir / "checkpoints")
    assert latest is not None and latest.name.endswith(f"{CONFIG.num_chunks:08d}")
    env = PointMass()
    sac = make_sac(SACConfig(hidden_sizes=(16,)), (2,), jnp.float32, 2)
    programs = compile_run(CONFIG, env, env.default_params, sac, num_seeds=2)
    template = jax.eval_shape(
        programs.init, jnp.stack([jax.random.key(0), jax.random.key(1)]), None
    )
    state, meta = load_checkpoint(latest, template)
    assert meta["step"] == CONFIG.num_chunks
    assert jax.tree.leaves(state.agent.actor_params)[0].shape[0] == 2


def test_bad_process_settings_are_refused_before_jax_starts():
    assert distributed.initialize(None) is False
    with pytest.raises(ValueError, match="need --coordinator-address"):
        distributed.initialize(None, 2, 0)
    with pytest.raises(ValueError, match="host:port"):
        distributed.initialize("localhost", 2, 0)
    with pytest.raises(ValueError, match="process_id"):
        distributed.initialize("localhost:1234", 2, 2)


def test_importing_the_entry_points_starts_no_backend():
    """`jax.distributed.initialize` must come before any backend: nothing may start one at
    import time (a module-level jnp constant would)."""
    code = (
        "import jax._src.xla_bridge as xb\n"
        "import experiments.highway, experiments.compare, benchmarks.env_throughput\n"
        "assert not xb._backends, 'a backend started at import'\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
