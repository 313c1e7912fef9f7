"""Actor pretraining lowers the held-out NLL; frozen-actor SAC lowers the TD error."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.priors import ActorPretrainConfig, pretrain_actor, pretrain_loss, split_holdout
from asap_jax.types import Transition
from envs.validation import NonFiniteLossError


@pytest.fixture(scope="module")
def sac():
    return make_sac(SACConfig(hidden_sizes=(32, 32)), (3,), jnp.float32, 2)


def _dataset(n=512, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    actions = np.tanh(np.stack([obs[:, 0] + 0.5 * obs[:, 1], -obs[:, 2]], -1))
    actions += 0.05 * rng.normal(size=actions.shape)
    return obs, np.clip(actions, -0.99, 0.99).astype(np.float32)


@pytest.mark.parametrize("loss", ["paper", "reference"])
def test_pretraining_lowers_the_held_out_nll(sac, loss):
    obs, actions = _dataset()
    params = sac.init(jax.random.PRNGKey(0)).actor_params
    cfg = ActorPretrainConfig(epochs=15, batch_size=64, loss=loss)
    best, history = pretrain_actor(sac, params, obs, actions, jax.random.PRNGKey(1), cfg)
    assert history[-1]["val_nll"] < history[0]["val_nll"] - 1.0
    mu, _ = sac.actor_distribution(best, jnp.asarray(obs[:64]))
    assert float(jnp.mean(jnp.abs(jnp.tanh(mu) - actions[:64]))) < 0.15


def test_holdout_split_is_disjoint_and_complete():
    train, val = split_holdout(100, 0.1, jax.random.PRNGKey(0))
    assert len(val) == 10 and len(train) == 90
    assert set(train).isdisjoint(val) and set(train) | set(val) == set(range(100))


def test_entropy_term_widens_the_policy():
    mu = jnp.zeros((4, 2))
    action = jnp.full((4, 2), 0.1)
    narrow = jnp.full((4, 2), -1.0)
    base = ActorPretrainConfig(entropy_weight=0.0)
    heavy = ActorPretrainConfig(entropy_weight=10.0)
    g0 = jax.grad(lambda s: pretrain_loss(base, mu, s, action)[0])(narrow)
    g1 = jax.grad(lambda s: pretrain_loss(heavy, mu, s, action)[0])(narrow)
    # A larger β makes increasing log σ more attractive (more negative gradient).
    assert float(g1.sum()) < float(g0.sum())


def test_bad_pretraining_inputs_are_rejected(sac):
    params = sac.init(jax.random.PRNGKey(0)).actor_params
    with pytest.raises(ValueError, match=r"actions must be \(N, 2\)"):
        pretrain_actor(
            sac,
            params,
            np.zeros((8, 3)),
            np.zeros((8, 3)),
            jax.random.PRNGKey(0),
            ActorPretrainConfig(epochs=1),
        )
    with pytest.raises(ValueError, match="holdout_fraction"):
        ActorPretrainConfig(holdout_fraction=1.5)


def test_frozen_actor_sac_fits_the_critic_and_keeps_the_actor():
    """Critic pretraining: policy evaluation of a fixed actor lowers the TD error."""
    frozen = make_sac(
        SACConfig(hidden_sizes=(32, 32), freeze_actor_updates=10_000), (3,), jnp.float32, 2
    )
    state = frozen.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    n = 256
    obs = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    batch = Transition(
        obs=jnp.asarray(obs),
        action=jnp.asarray(rng.uniform(-1, 1, (n, 2)), jnp.float32),
        reward=jnp.asarray(obs[:, 0] + 1.0),
        next_obs=jnp.asarray(rng.uniform(-1, 1, (n, 3)), jnp.float32),
        terminated=jnp.asarray(rng.uniform(size=n) < 0.5, jnp.float32),
    )
    update = jax.jit(frozen.update)
    losses = []
    for i in range(300):
        new_state, metrics = update(state, batch, jax.random.PRNGKey(i))
        losses.append(float(metrics["critic_loss"]))
        state = new_state
    assert np.mean(losses[-20:]) < 0.5 * np.mean(losses[:5])
    init = frozen.init(jax.random.PRNGKey(0))
    for a, b in zip(
        jax.tree_util.tree_leaves(state.actor_params),
        jax.tree_util.tree_leaves(init.actor_params),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert float(state.log_alpha) == float(init.log_alpha)


def test_non_finite_pretraining_losses_stop_with_the_epoch(sac):
    obs, actions = _dataset(n=16)
    key, cfg = jax.random.PRNGKey(1), ActorPretrainConfig(epochs=1, batch_size=8)
    train_idx, _ = split_holdout(16, cfg.holdout_fraction, jax.random.split(key)[0])
    obs[train_idx[0]] = np.nan  # the held-out data stay clean: epoch 0 is fine
    params = sac.actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))  # the actor alone: cheap
    with pytest.raises(NonFiniteLossError, match=r"epoch 1: train_loss=nan"):
        pretrain_actor(sac, params, obs, actions, key, cfg)
