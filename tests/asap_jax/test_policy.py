"""Exported policies: a saved actor rebuilds from its directory alone and acts exactly as the
original; broken, foreign and mismatched directories are refused with their path."""

from __future__ import annotations

import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax import checkpoint as ckpt
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.files import FileValidationError
from asap_jax.policy import actor_template, load_policy, make_policy, save_policy


def _random_actor(sac, seed=0):
    rng = np.random.default_rng(seed)
    return jax.tree.map(
        lambda s: jnp.asarray(rng.standard_normal(s.shape), s.dtype), actor_template(sac)
    )


@pytest.mark.parametrize(
    "config, obs_shape, obs_dtype",
    [
        (SACConfig(hidden_sizes=(8,)), (3,), jnp.float32),
        (SACConfig(architecture="light"), (16, 16, 2), jnp.uint8),
        (SACConfig(architecture="patch"), (16, 16, 2), jnp.uint8),  # with its encoder copy
    ],
)
def test_a_saved_policy_acts_exactly_as_the_actor_it_was_saved_from(
    tmp_path, config, obs_shape, obs_dtype
):
    sac = make_sac(config, obs_shape, obs_dtype, 2)
    params = _random_actor(sac)
    save_policy(
        tmp_path / "policy", params, config, obs_shape, 2, {"run": "r"}, obs_dtype=obs_dtype
    )
    policy = load_policy(tmp_path / "policy")
    assert policy.config == config and policy.action_size == 2 and policy.metadata == {"run": "r"}
    assert policy.obs_spec == jax.ShapeDtypeStruct(obs_shape, np.dtype(obs_dtype))
    chex.assert_trees_all_equal(policy.params, params)
    obs = jax.random.uniform(jax.random.key(1), (4, *obs_shape), maxval=200).astype(obs_dtype)
    key = jax.random.key(2)
    for deterministic in (True, False):
        np.testing.assert_array_equal(
            policy.act(obs, key, deterministic), sac.act(params, obs, key, deterministic)
        )


def test_saving_refuses_parameters_the_described_actor_cannot_take(tmp_path):
    config = SACConfig(hidden_sizes=(8,))
    params = _random_actor(make_sac(config, (3,), jnp.float32, 2))
    with pytest.raises(ValueError, match=r"actor_params\['params'\]\['Dense_0'\]\['kernel'\]"):
        save_policy(tmp_path / "p", params, SACConfig(hidden_sizes=(16,)), (3,), 2)
    with pytest.raises(ValueError, match=r"dict of \['bev', 'vector'\].*'both' mode"):
        save_policy(tmp_path / "p", params, config, {"vector": (3,), "bev": (16, 16, 5)}, 2)
    assert not (tmp_path / "p").exists()
    sac = make_sac(config, (3,), jnp.float32, 2)
    with pytest.raises(ValueError, match="absent"):
        make_policy(sac, {"params": {}})


def test_a_missing_foreign_or_edited_policy_directory_is_refused_by_name(tmp_path):
    config = SACConfig(hidden_sizes=(8,))
    params = _random_actor(make_sac(config, (3,), jnp.float32, 2))
    with pytest.raises(FileValidationError, match=r"nowhere is not a finished policy"):
        load_policy(tmp_path / "nowhere")
    ckpt.save_params(tmp_path / "bare", params)
    with pytest.raises(FileValidationError, match=r"bare holds saved parameters but no sac_policy"):
        load_policy(tmp_path / "bare")

    path = save_policy(tmp_path / "policy", params, config, (3,), 2)
    meta_file = path / "meta" / "metadata"
    original = json.loads(meta_file.read_text())

    def edited(**changes):
        meta = json.loads(json.dumps(original))
        meta["metadata"]["sac_config"].update(changes)
        meta_file.write_text(json.dumps(meta))

    edited(hidden_sizes=[16])
    with pytest.raises(
        FileValidationError,
        match=r"policy: leaf .* is float32\[8, 2\] in the file but float32\[16, 2\]",
    ):
        load_policy(path)
    edited(depth=3)
    with pytest.raises(FileValidationError, match=r"does not build an actor.*depth"):
        load_policy(path)
    edited(architecture="transformer")
    with pytest.raises(FileValidationError, match=r"does not build an actor.*architecture"):
        load_policy(path)
    meta_file.write_text("{")
    with pytest.raises(FileValidationError, match=r"policy metadata .*meta/metadata is unreadable"):
        load_policy(path)
