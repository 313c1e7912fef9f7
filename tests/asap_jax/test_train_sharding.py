"""Training on a device mesh: a run on two (forced host) devices gives the single-device
results, its state is really sharded (seeds first, then environments), a checkpoint of it
resumes on one device, a state made on other devices starts a run, and impossible device counts
are refused with the counts that work."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from asap_jax.training import sharding

SCRIPT = Path(__file__).with_name("sharded_run.py")


@pytest.fixture(scope="module")
def two_devices():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env.pop("JAX_PLATFORMS", None)
    done = subprocess.run(
        [sys.executable, str(SCRIPT)], capture_output=True, text=True, env=env, timeout=900
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_seeds_are_split_over_the_devices_with_single_device_results(two_devices):
    out = two_devices
    assert out["device_count"] == 2
    seeds = out["seeds"]
    assert seeds["actor_spec"] == "P('seed',)" and seeds["actor_devices"] == 2
    assert seeds["placed"]
    assert seeds["records_close"]
    assert seeds["state_max_diff"] < 1e-5


def test_one_seed_splits_its_environments_and_replicates_the_rest(two_devices):
    envs = two_devices["envs"]
    assert envs["obs_spec"] == "P('env',)" and envs["actor_spec"] == "P()"
    assert envs["placed"] and envs["records_equal"]
    assert envs["state_max_diff"] < 1e-5


def test_a_sharded_checkpoint_resumes_on_one_device(two_devices):
    resumed = two_devices["resume_across_device_counts"]
    assert resumed["records_close"] and resumed["state_max_diff"] < 1e-5


def test_a_state_on_other_devices_starts_a_run_on_this_mesh():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=3")
    env.pop("JAX_PLATFORMS", None)
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "handover"],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    given = json.loads(done.stdout.strip().splitlines()[-1])
    assert given["device_count"] == 3 and given["given_devices"] == 2
    assert given["records_close"] and given["state_max_diff"] < 1e-5


def test_mesh_shapes_put_seeds_first_and_refuse_what_cannot_split():
    assert sharding.mesh_shape(4, 4, 16) == (4, 1)
    assert sharding.mesh_shape(4, 2, 16) == (2, 2)
    assert sharding.mesh_shape(2, 3, 16) == (1, 2)
    assert sharding.mesh_shape(1, 3, 5) == (1, 1)
    with pytest.raises(ValueError, match=r"must divide num_envs=5; use a device count in \[1\]"):
        sharding.mesh_shape(2, 3, 5)
    with pytest.raises(ValueError, match="devices=3 but this process sees 1"):
        sharding.resolve_devices(3)
    with pytest.raises(ValueError, match="positive integer"):
        sharding.resolve_devices(0)
    with pytest.raises(ValueError, match="positive integer"):
        sharding.make_placement("2", num_seeds=1, num_envs=2, multi=False)
    one = sharding.make_placement(None, num_seeds=3, num_envs=5, multi=True)
    assert one.num_devices == 1 and "1 cpu device" in one.describe()
