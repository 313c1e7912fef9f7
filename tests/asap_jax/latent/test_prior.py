"""SPiRL's prior: the action ↔ latent map, the closed-form KL, SAC's ``prior_kl`` log-ratio
against the prior, and maximum-likelihood training of p(z|s)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.agents import networks
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.agents.sac_losses import make_losses
from asap_jax.latent import prior as prior_lib

OBS_DIM, Z = 8, 5
SMALL = prior_lib.PriorConfig(hidden_sizes=(32, 32), num_steps=600, eval_every=200)


def _numpy_kl(mu_p, ls_p, mu_q, ls_q):
    sp, sq = np.exp(ls_p), np.exp(ls_q)
    return np.sum(np.log(sq / sp) + (sp**2 + (mu_p - mu_q) ** 2) / (2 * sq**2) - 0.5, axis=-1)


def test_gaussian_kl_matches_numpy():
    rng = np.random.default_rng(0)
    mu_p, mu_q = rng.normal(size=(2, 7, Z))
    ls_p, ls_q = rng.uniform(-2.0, 1.0, size=(2, 7, Z))
    got = np.asarray(prior_lib.gaussian_kl(mu_p, ls_p, mu_q, ls_q))
    assert got.shape == (7,)
    np.testing.assert_allclose(got, _numpy_kl(mu_p, ls_p, mu_q, ls_q), rtol=1e-5, atol=1e-6)
    assert np.all(got > 0.0)
    np.testing.assert_allclose(prior_lib.gaussian_kl(mu_p, ls_p, mu_p, ls_p), 0.0, atol=1e-6)
    # One hand case: KL(N(1, 1) || N(0, 1)) = 1/2 per dimension.
    np.testing.assert_allclose(prior_lib.gaussian_kl(jnp.ones(Z), 0.0, 0.0, 0.0), 2.5, rtol=1e-6)


def test_action_and_latent_map_round_trip_and_stay_finite():
    z = jnp.linspace(-4.0, 4.0, 41)
    np.testing.assert_allclose(
        prior_lib.action_to_latent(prior_lib.latent_to_action(z)), z, atol=2e-3
    )
    wild = prior_lib.action_to_latent(jnp.array([jnp.nan, jnp.inf, -jnp.inf, 1.0, -3.0]))
    assert np.all(np.isfinite(wild))
    np.testing.assert_allclose(wild, [0.0, 7.25, -7.25, 7.25, -7.25], atol=0.01)
    assert np.max(np.abs(wild)) <= prior_lib.MAX_LATENT


def _losses():
    actor = networks.Actor(Z, "mlp", (32, 32))
    critic = networks.TwinCritic("mlp", (32, 32))
    return actor, make_losses(actor, critic, gamma=0.99, target_entropy=-Z, prior_kl=True)


def test_prior_kl_log_ratio_vanishes_at_the_prior_params():
    actor, losses = _losses()
    obs = jax.random.normal(jax.random.PRNGKey(0), (16, OBS_DIM))
    prior = actor.init(jax.random.PRNGKey(1), obs[:1])
    prior = jax.tree.map(lambda x: x + 0.3 * jnp.sign(x), prior)  # a non-trivial prior
    action, logp = losses.sample(prior, prior, obs, jax.random.PRNGKey(2))
    assert action.shape == (16, Z)
    np.testing.assert_allclose(np.asarray(logp), 0.0, atol=1e-5)
    other = actor.init(jax.random.PRNGKey(3), obs[:1])
    _, logp_other = losses.sample(other, prior, obs, jax.random.PRNGKey(2))
    assert np.max(np.abs(np.asarray(logp_other))) > 0.1


def test_prior_kl_log_ratio_averages_to_the_kl_over_latents():
    """z = u: the mean log-ratio over policy samples is KL(π(z|s) ‖ p(z|s)) in closed form."""
    actor, losses = _losses()
    obs = jnp.repeat(jax.random.normal(jax.random.PRNGKey(0), (1, OBS_DIM)), 20000, axis=0)

    def perturbed(seed):
        params = actor.init(jax.random.PRNGKey(seed), obs[:1])
        leaves, tree = jax.tree.flatten(params)
        keys = jax.random.split(jax.random.PRNGKey(seed + 100), len(leaves))
        noisy = [x + 0.2 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
        return jax.tree.unflatten(tree, noisy)

    policy, prior = perturbed(1), perturbed(2)
    _, logp = jax.jit(losses.sample)(policy, prior, obs, jax.random.PRNGKey(5))
    mu, ls = actor.apply(policy, obs[:1])
    mu_p, ls_p = actor.apply(prior, obs[:1])
    exact = float(prior_lib.gaussian_kl(mu, ls, mu_p, ls_p)[0])
    stderr = float(np.std(np.asarray(logp)) / np.sqrt(logp.shape[0]))
    assert exact > 0.05
    assert abs(float(jnp.mean(logp)) - exact) < 4 * stderr + 1e-3, (float(jnp.mean(logp)), exact)


@pytest.fixture(scope="module")
def fitted():
    """A prior fit to latents that depend on the observation (u = W s + 0.1 ε)."""
    obs_key, w_key, noise_key = jax.random.split(jax.random.PRNGKey(0), 3)
    obs = jax.random.normal(obs_key, (2048, OBS_DIM))
    weights = 0.5 * jax.random.normal(w_key, (OBS_DIM, Z))
    latents = obs @ weights + 0.1 * jax.random.normal(noise_key, (2048, Z))
    params, history = prior_lib.train_prior(SMALL, obs, latents, jax.random.PRNGKey(1))
    return obs, latents, weights, params, jax.device_get(history)


def test_prior_fits_state_dependent_latents_by_maximum_likelihood(fitted):
    obs, latents, weights, params, history = fitted
    np.testing.assert_array_equal(history["step"], [200, 400, 600])
    # A standard normal scores 5 * 1.42 + E|u|²/2 ≈ 9 nats; the true model 5 * (log 0.1 + 1.42).
    best = Z * (np.log(0.1) + 0.5 * np.log(2 * np.pi * np.e))
    assert history["eval/nll"][-1] < 0.0 < history["eval/nll"][0] + 10.0
    assert history["eval/nll"][-1] > best - 0.5
    mu, _ = SMALL.actor().apply(params, obs[:256])
    assert float(jnp.sqrt(jnp.mean((mu - obs[:256] @ weights) ** 2))) < 0.15


def test_trained_prior_plugs_into_sac_as_the_frozen_prior_actor(fitted):
    obs, _, _, params, _ = fitted
    sac = make_sac(
        SACConfig(prior_kl=True, hidden_sizes=SMALL.hidden_sizes), (OBS_DIM,), jnp.float32, Z
    )
    state = sac.init_from(jax.random.PRNGKey(0), actor_params=params, prior_actor_params=params)
    _, logp = sac.losses.sample(
        state.actor_params, state.prior_actor_params, obs[:8], jax.random.PRNGKey(1)
    )
    np.testing.assert_allclose(np.asarray(logp), 0.0, atol=1e-5)


def test_prior_config_names_the_bad_field():
    with pytest.raises(ValueError, match=r"PriorConfig\.architecture"):
        prior_lib.PriorConfig(architecture="transformer")
    with pytest.raises(ValueError, match=r"PriorConfig\.num_steps"):
        prior_lib.PriorConfig(num_steps=150, eval_every=100)


def test_target_divergence_raises_alpha_above_it_and_lowers_it_below():
    """SPiRL's α loss: with H_target = −δ the loss −log α (KL − δ) raises α while the sampled
    divergence is above δ and lowers it below, holding KL(π ‖ p) near δ."""
    delta = 5.0
    losses = make_losses(
        networks.Actor(Z, "mlp", (8,)),
        networks.TwinCritic("mlp", (8,)),
        gamma=0.99,
        target_entropy=-delta,
        prior_kl=True,
    )
    grad = jax.grad(losses.alpha_loss)
    for kl, sign in ((8.0, -1.0), (2.0, 1.0)):
        g = float(grad(jnp.zeros(()), jnp.full((16,), kl)))
        assert np.sign(g) == sign and abs(g) == pytest.approx(abs(kl - delta))
