"""SAC: losses against hand computation, targets, temperature, freezing, KL prior, init."""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.agents.distribution import gaussian_log_prob, log_prob, tanh_log_prob
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.testing.fakes import fast_jit
from asap_jax.types import Transition

OBS_DIM, ACTION_SIZE, BATCH = 1, 1, 4
REWARD = np.array([1.0, -0.5, 0.25, 0.0], np.float32)
TERMINATED = np.array([0.0, 0.0, 1.0, 0.0], np.float32)


class _Jitted:
    """A SAC bundle with jitted init/init_from/update, built once per config (compile once)."""

    def __init__(self, sac):
        self.config, self.act, self.actor_distribution = sac.config, sac.act, sac.actor_distribution
        self.init = fast_jit(sac.init)
        self.init_from = fast_jit(sac.init_from)
        self.update = fast_jit(sac.update)
        self.raw = sac


@functools.cache
def _tiny_sac(**overrides):
    config = SACConfig(hidden_sizes=(3,), **overrides)
    return _Jitted(make_sac(config, (OBS_DIM,), jnp.float32, ACTION_SIZE))


def _constant_state(sac, mu=0.3, log_std=-0.5, q=(0.7, 0.4), target_q=(0.2, 0.9)):
    """All weights zero, so the networks output their last-layer biases whatever the input."""
    state = sac.init(jax.random.key(0))
    zero = lambda tree: jax.tree.map(jnp.zeros_like, tree)
    actor = zero(state.actor_params)
    actor["params"]["Dense_0"]["bias"] = jnp.full((ACTION_SIZE,), mu)
    actor["params"]["Dense_1"]["bias"] = jnp.full((ACTION_SIZE,), log_std)

    def critic_with(values):
        c = zero(state.critic_params)
        c["params"]["VmapCritic_0"]["MLP_0"]["Dense_1"]["bias"] = jnp.asarray(values)[:, None]
        return c

    return sac.init_from(
        jax.random.key(1),
        actor_params=actor,
        critic_params=critic_with(q),
        target_critic_params=critic_with(target_q),
    )


def _batch(seed=3):
    obs_key, act_key, next_key = jax.random.split(jax.random.key(seed), 3)
    return Transition(
        obs=jax.random.normal(obs_key, (BATCH, OBS_DIM)),
        action=jax.random.uniform(act_key, (BATCH, ACTION_SIZE), minval=-1, maxval=1),
        reward=jnp.asarray(REWARD),
        next_obs=jax.random.normal(next_key, (BATCH, OBS_DIM)),
        terminated=jnp.asarray(TERMINATED),
    )


def _np_tanh_logp(mu, log_std, eps):
    u = mu + np.exp(log_std) * eps
    gauss = -0.5 * eps**2 - log_std - 0.5 * math.log(2 * math.pi)
    return np.sum(gauss - np.log(1.0 - np.tanh(u) ** 2 + 1e-6), axis=-1)


def test_update_losses_match_hand_computation():
    sac = _tiny_sac()
    state = _constant_state(sac)
    key = jax.random.key(42)
    _, metrics = sac.update(state, _batch(), key)

    # The same noise the update draws: (next-state sample, actor sample).
    next_key, actor_key = jax.random.split(key)
    eps_next = np.asarray(jax.random.normal(next_key, (BATCH, ACTION_SIZE)))
    eps_actor = np.asarray(jax.random.normal(actor_key, (BATCH, ACTION_SIZE)))
    mu, log_std, alpha, gamma, lr = 0.3, -0.5, 0.2, 0.99, 3e-4
    q = np.array([0.7, 0.4])

    logp_next = _np_tanh_logp(mu, log_std, eps_next)
    y = REWARD + gamma * (1 - TERMINATED) * (min(0.2, 0.9) - alpha * logp_next)
    critic_loss = np.mean((q[0] - y) ** 2) + np.mean((q[1] - y) ** 2)
    grad_q = np.array([np.mean(2 * (q[i] - y)) for i in range(2)])
    q_after = q - lr * grad_q / (np.abs(grad_q) + 1e-8)  # Adam's first step
    logp = _np_tanh_logp(mu, log_std, eps_actor)
    actor_loss = np.mean(alpha * logp - q_after.min())
    alpha_loss = -math.log(alpha) * np.mean(logp - ACTION_SIZE)

    np.testing.assert_allclose(metrics["critic_loss"], critic_loss, rtol=1e-5)
    np.testing.assert_allclose(metrics["target_q_mean"], y.mean(), rtol=1e-5)
    # atol well below the 3e-4 shift of the critics' Adam step: actor uses updated critics.
    np.testing.assert_allclose(metrics["actor_loss"], actor_loss, atol=2e-6)
    np.testing.assert_allclose(metrics["alpha_loss"], alpha_loss, rtol=1e-5)
    np.testing.assert_allclose(metrics["entropy"], -logp.mean(), rtol=1e-5)
    np.testing.assert_allclose(metrics["q_mean"], q.mean(), rtol=1e-6)
    np.testing.assert_allclose(metrics["alpha"], alpha, rtol=1e-6)


def test_polyak_target_update_moves_tau_towards_online_critics():
    sac = _tiny_sac()
    state = sac.init(jax.random.key(0))
    # Distinct targets so the check is not trivially target == online.
    state = state.replace(
        target_critic_params=jax.tree.map(lambda x: x + 1.0, state.target_critic_params)
    )
    new_state, _ = sac.update(state, _batch(), jax.random.key(1))
    tau = sac.config.tau
    expected = jax.tree.map(
        lambda old_t, online: (1 - tau) * old_t + tau * online,
        state.target_critic_params,
        new_state.critic_params,
    )
    chex.assert_trees_all_close(new_state.target_critic_params, expected, rtol=1e-6)


@pytest.mark.parametrize(
    ("log_std", "alpha_should"),
    [(0.0, "decrease"), (-5.0, "increase")],  # entropy ≈ 0.55 > −1, ≈ −3.6 < −1
)
def test_temperature_falls_above_target_entropy_and_rises_below(log_std, alpha_should):
    sac = _tiny_sac()
    state = _constant_state(sac, mu=0.0, log_std=log_std)
    new_state, metrics = sac.update(state, _batch(), jax.random.key(5))
    entropy = float(metrics["entropy"])
    assert (entropy > -ACTION_SIZE) == (alpha_should == "decrease")
    if alpha_should == "decrease":
        assert new_state.log_alpha < state.log_alpha
    else:
        assert new_state.log_alpha > state.log_alpha


def _last_critic_bias(state):
    return state.critic_params["params"]["VmapCritic_0"]["MLP_0"]["Dense_1"]["bias"]


def test_freeze_actor_updates_trains_only_the_critics_for_n_updates():
    sac = _tiny_sac(freeze_actor_updates=2)
    state = sac.init(jax.random.key(0))
    batch = _batch()
    s1, m1 = sac.update(state, batch, jax.random.key(1))
    s2, m2 = sac.update(s1, batch, jax.random.key(2))
    s3, m3 = sac.update(s2, batch, jax.random.key(3))
    chex.assert_trees_all_equal(s2.actor_params, state.actor_params)
    chex.assert_trees_all_equal(s2.actor_opt_state, state.actor_opt_state)
    assert s2.log_alpha == state.log_alpha
    assert not np.allclose(_last_critic_bias(s2), _last_critic_bias(state))
    assert (m1["actor_frozen"], m2["actor_frozen"], m3["actor_frozen"]) == (1.0, 1.0, 0.0)
    assert not np.allclose(
        s3.actor_params["params"]["Dense_0"]["bias"],
        state.actor_params["params"]["Dense_0"]["bias"],
    )
    assert s3.log_alpha != state.log_alpha


def test_kl_prior_equal_to_actor_gives_a_zero_entropy_term():
    sac = _tiny_sac(prior_kl=True)
    plain = _constant_state(_tiny_sac())
    state = sac.init_from(
        jax.random.key(1),
        actor_params=plain.actor_params,
        critic_params=plain.critic_params,
        target_critic_params=plain.target_critic_params,
        prior_actor_params=plain.actor_params,
    )
    _, metrics = sac.update(state, _batch(), jax.random.key(42))
    # log N(u;μ,σ) − log N(u;μ_prior,σ_prior) = 0, so y = r + γ(1−d)·min Q' and
    # L_alpha = −log α · (0 + H_target).
    y = REWARD + 0.99 * (1 - TERMINATED) * 0.2
    np.testing.assert_allclose(metrics["target_q_mean"], y.mean(), rtol=1e-6)
    np.testing.assert_allclose(metrics["entropy"], 0.0, atol=1e-6)
    np.testing.assert_allclose(metrics["alpha_loss"], -math.log(0.2) * -ACTION_SIZE, rtol=1e-6)


def test_kl_prior_differs_from_plain_logp_when_prior_differs():
    sac = _tiny_sac(prior_kl=True)
    plain = _constant_state(_tiny_sac())
    prior = _constant_state(_tiny_sac(), mu=-0.4, log_std=0.1).actor_params
    state = sac.init_from(
        jax.random.key(1),
        actor_params=plain.actor_params,
        critic_params=plain.critic_params,
        target_critic_params=plain.target_critic_params,
        prior_actor_params=prior,
    )
    key = jax.random.key(42)
    _, metrics = sac.update(state, _batch(), key)
    _, actor_key = jax.random.split(key)
    eps = np.asarray(jax.random.normal(actor_key, (BATCH, ACTION_SIZE)))
    u = 0.3 + math.exp(-0.5) * eps
    log_ratio = np.sum(
        (-0.5 * eps**2 + 0.5) - (-0.5 * ((u + 0.4) / math.exp(0.1)) ** 2 - 0.1), axis=-1
    )
    np.testing.assert_allclose(metrics["entropy"], -log_ratio.mean(), rtol=1e-5)


def test_kl_prior_without_prior_params_is_an_error():
    with pytest.raises(ValueError, match="prior_actor_params"):
        _tiny_sac(prior_kl=True).init(jax.random.key(0))


def test_init_from_loads_networks_and_resets_optimisers_and_alpha():
    sac = _tiny_sac()
    trained = sac.init(jax.random.key(0))
    for i in range(3):
        trained, _ = sac.update(trained, _batch(), jax.random.key(i))
    assert float(trained.log_alpha) != math.log(0.2)
    state = sac.init_from(
        jax.random.key(9), actor_params=trained.actor_params, critic_params=trained.critic_params
    )
    chex.assert_trees_all_equal(state.actor_params, trained.actor_params)
    chex.assert_trees_all_equal(state.critic_params, trained.critic_params)
    chex.assert_trees_all_equal(state.target_critic_params, trained.critic_params)
    np.testing.assert_allclose(state.log_alpha, math.log(0.2), rtol=1e-6)
    assert int(state.num_updates) == 0
    chex.assert_trees_all_equal(state.actor_opt_state, sac.init(jax.random.key(9)).actor_opt_state)


def test_init_from_rejects_params_of_another_network():
    other = make_sac(SACConfig(hidden_sizes=(3,)), (OBS_DIM + 1,), jnp.float32, ACTION_SIZE)
    other_params = jax.eval_shape(other.init, jax.random.key(0)).actor_params
    with pytest.raises(ValueError, match=r"actor_params.*shape"):
        # Raised while tracing, so an abstract evaluation suffices.
        jax.eval_shape(
            lambda: _tiny_sac().raw.init_from(jax.random.key(0), actor_params=other_params)
        )


def test_log_prob_helpers_agree_with_the_tanh_gaussian_formula():
    mu = jnp.array([[0.2, -0.1]])
    log_std = jnp.array([[-0.3, 0.4]])
    u = jnp.array([[0.5, -1.2]])
    gauss = np.sum(
        -0.5 * ((np.asarray(u) - np.asarray(mu)) / np.exp(log_std)) ** 2
        - np.asarray(log_std)
        - 0.5 * math.log(2 * math.pi)
    )
    np.testing.assert_allclose(gaussian_log_prob(mu, log_std, u), [gauss], rtol=1e-6)
    np.testing.assert_allclose(log_prob(mu, log_std, u, pre_tanh=True), [gauss], rtol=1e-6)
    expected = gauss - np.sum(np.log(1 - np.tanh(np.asarray(u)) ** 2 + 1e-6))
    np.testing.assert_allclose(tanh_log_prob(mu, log_std, u), [expected], rtol=1e-5)
    np.testing.assert_allclose(log_prob(mu, log_std, jnp.tanh(u)), [expected], rtol=1e-4)


def test_actor_distribution_and_act_are_consistent():
    sac = _tiny_sac()
    state = sac.init(jax.random.key(0))
    obs = jax.random.normal(jax.random.key(1), (6, OBS_DIM))
    mu, log_std = sac.actor_distribution(state.actor_params, obs)
    chex.assert_shape([mu, log_std], (6, ACTION_SIZE))
    np.testing.assert_allclose(
        sac.act(state.actor_params, obs, jax.random.key(2), True), jnp.tanh(mu), rtol=1e-6
    )
    sample = sac.act(state.actor_params, obs, jax.random.key(2), False)
    assert sample.shape == (6, ACTION_SIZE) and bool(jnp.all(jnp.abs(sample) < 1))


def test_wrong_shapes_raise_clear_errors():
    sac = _tiny_sac()
    state = sac.init(jax.random.key(0))
    with pytest.raises(ValueError, match=r"observations of shape"):
        sac.act(state.actor_params, jnp.zeros((4, 5)), jax.random.key(0), True)
    bad = _batch()._replace(action=jnp.zeros((BATCH, ACTION_SIZE + 1)))
    with pytest.raises(ValueError, match=r"batch.action has shape"):
        sac.update(state, bad, jax.random.key(0))


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("gamma", 1.5, "gamma"),
        ("tau", 0.0, "tau"),
        ("actor_lr", -1.0, "actor_lr"),
        ("init_alpha", 0.0, "init_alpha"),
        ("architecture", "resnet", "architecture"),
        ("freeze_actor_updates", -1, "freeze_actor_updates"),
        ("hidden_sizes", (), "hidden_sizes"),
    ],
)
def test_bad_config_values_are_rejected_with_the_field_name(field, value, message):
    with pytest.raises(ValueError, match=message):
        SACConfig(**{field: value})


def test_image_architecture_on_vector_observations_is_rejected():
    with pytest.raises(ValueError, match="image observations"):
        make_sac(SACConfig(architecture="light"), (3,), jnp.float32, 2)
