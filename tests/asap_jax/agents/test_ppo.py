"""PPO: GAE against a NumPy loop, clipped loss behaviour, config validation."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.agents import networks
from asap_jax.agents.ppo import PPOBatch, PPOConfig, compute_gae, make_ppo
from asap_jax.testing.fakes import fast_jit


def _numpy_gae(rewards, values, dones, last_value, gamma, lam):
    T, N = rewards.shape
    adv = np.zeros((T, N))
    for n in range(N):
        gae, next_value = 0.0, last_value[n]
        for t in reversed(range(T)):
            nonterminal = 1.0 - dones[t, n]
            delta = rewards[t, n] + gamma * nonterminal * next_value - values[t, n]
            gae = delta + gamma * lam * nonterminal * gae
            adv[t, n] = gae
            next_value = values[t, n]
    return adv


def test_gae_matches_a_numpy_loop():
    rng = np.random.default_rng(0)
    T, N = 7, 3
    rewards = rng.normal(size=(T, N)).astype(np.float32)
    values = rng.normal(size=(T, N)).astype(np.float32)
    dones = (rng.random((T, N)) < 0.3).astype(np.float32)
    last_value = rng.normal(size=N).astype(np.float32)
    adv, target = compute_gae(
        jnp.asarray(rewards),
        jnp.asarray(values),
        jnp.asarray(dones),
        jnp.asarray(last_value),
        0.9,
        0.8,
    )
    expected = _numpy_gae(rewards, values, dones, last_value, 0.9, 0.8)
    np.testing.assert_allclose(adv, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(target, expected + values, rtol=1e-5, atol=1e-6)


def test_gae_with_lambda_one_and_no_dones_is_the_discounted_return_minus_value():
    rewards = jnp.ones((4, 1))
    values = jnp.zeros((4, 1))
    adv, _ = compute_gae(rewards, values, jnp.zeros((4, 1)), jnp.array([10.0]), 0.5, 1.0)
    np.testing.assert_allclose(adv[0, 0], 1 + 0.5 + 0.25 + 0.125 + 0.0625 * 10, rtol=1e-6)


def _make(**overrides):
    config = PPOConfig(**{"minibatch_size": 8, "hidden_sizes": (8,), **overrides})
    return make_ppo(config, (3,), jnp.float32, 2)


@functools.cache
def _state_and_batch():
    """A fresh PPO state and a 16-step rollout batch; networks are shared by every config."""
    ppo = _make()
    state = fast_jit(ppo.init)(jax.random.key(0))
    obs = jax.random.normal(jax.random.key(1), (16, 3))
    _, raw, logp, value = fast_jit(ppo.sample)(state.params, obs, jax.random.key(2))
    adv = jax.random.normal(jax.random.key(3), (16,))
    return state, PPOBatch(obs, raw, logp, value, adv, value + adv)


def test_first_update_sees_ratio_one_and_updates_the_params():
    state, batch = _state_and_batch()
    # With one minibatch, the first step evaluates the loss at the rollout policy: ratio = 1.
    ppo = _make(minibatch_size=16, num_epochs=1)
    new_state, metrics = fast_jit(ppo.update)(state, batch, jax.random.key(4))
    np.testing.assert_allclose(metrics["approx_kl"], 0.0, atol=1e-7)
    np.testing.assert_allclose(metrics["clip_fraction"], 0.0)
    assert int(new_state.num_updates) == 1
    changed = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), new_state.params, state.params)
    assert any(jax.tree.leaves(changed))


def test_update_runs_epochs_times_minibatches_steps():
    state, batch = _state_and_batch()
    new_state, _ = fast_jit(_make(num_epochs=3).update)(state, batch, jax.random.key(4))
    assert int(new_state.num_updates) == 3 * 2


def test_clip_squash_keeps_actions_in_range_and_deterministic_is_the_clipped_mean():
    state, batch = _state_and_batch()
    ppo = _make(action_squash="clip")
    obs = batch.obs * 100
    actions = ppo.act(state.params, obs, jax.random.key(0), False)
    assert float(jnp.max(jnp.abs(actions))) <= 1.0
    mu, _ = networks.Actor(2, "mlp", (8,)).apply(state.params["actor"], obs)
    np.testing.assert_allclose(
        ppo.act(state.params, obs, jax.random.key(0), True), jnp.clip(mu, -1, 1), rtol=1e-6
    )


def test_rollout_not_divisible_by_minibatch_is_an_error():
    state, batch = _state_and_batch()
    odd = jax.tree.map(lambda x: x[:12], batch)
    with pytest.raises(ValueError, match="not divisible"):
        jax.eval_shape(_make().update, state, odd, jax.random.key(0))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("clip_eps", 0.0),
        ("num_epochs", 0),
        ("gae_lambda", 1.5),
        ("action_squash", "sigmoid"),
        ("max_grad_norm", 0.0),
        ("value_clip_eps", -0.1),
    ],
)
def test_bad_ppo_config_values_are_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        PPOConfig(**{field: value})


def test_ppo_learns_from_images_with_the_patch_networks():
    config = PPOConfig(architecture="patch", minibatch_size=8, num_epochs=1)
    ppo = make_ppo(config, (16, 16, 5), jnp.uint8, 2)
    state = fast_jit(ppo.init)(jax.random.key(0))
    assert {"actor", "value"} <= set(state.params)
    for net in ("actor", "value"):  # PPO's two networks each own an encoder
        assert "encoder" in state.params[net]["params"]
    obs = jax.random.randint(jax.random.key(1), (16, 16, 16, 5), 0, 256).astype(jnp.uint8)
    _, raw, logp, value = jax.jit(ppo.sample)(state.params, obs, jax.random.key(2))
    adv = jax.random.normal(jax.random.key(3), (16,))
    batch = PPOBatch(obs, raw, logp, value, adv, value + adv)
    new_state, metrics = jax.jit(ppo.update)(state, batch, jax.random.key(4))
    assert all(np.isfinite(float(v)) for v in jax.tree.leaves(metrics))
    moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), new_state.params, state.params)
    assert any(jax.tree.leaves(moved["value"]["params"]["encoder"]))
