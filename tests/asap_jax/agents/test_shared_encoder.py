"""The "patch" architecture: one space-to-depth encoder shared by actor and critics.

What makes it DrQ-v2's layout rather than three networks side by side: only the critic loss
trains the encoder, the actor's copy follows it, the target critics are heads only, and the
encoder stays put while the actor is frozen (critic pretraining).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.agents import networks
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.testing.fakes import fast_jit
from asap_jax.types import Transition

SIZE, CHANNELS, ACTION_SIZE, BATCH = 32, 5, 3, 8


def _sac(**overrides):
    config = SACConfig(architecture="patch", **overrides)
    return make_sac(config, (SIZE, SIZE, CHANNELS), jnp.uint8, ACTION_SIZE)


def _batch(seed: int = 0) -> Transition:
    keys = jax.random.split(jax.random.key(seed), 4)
    obs = jax.random.randint(keys[0], (2, BATCH, SIZE, SIZE, CHANNELS), 0, 256)
    return Transition(
        obs=obs[0].astype(jnp.uint8),
        action=jax.random.uniform(keys[1], (BATCH, ACTION_SIZE), minval=-1, maxval=1),
        reward=jax.random.normal(keys[2], (BATCH,)),
        next_obs=obs[1].astype(jnp.uint8),
        terminated=jnp.zeros((BATCH,)),
    )


def _encoder(params):
    return params["params"]["encoder"]


def _max_abs(tree) -> float:
    return max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(tree))


def _max_diff(a, b) -> float:
    return _max_abs(jax.tree.map(jnp.subtract, a, b))


@pytest.mark.parametrize("size", [16, 24, 31, 64, 100, 200])
def test_encoder_output_shapes_for_every_bev_size(size):
    encoder = networks.PatchEncoder()
    obs = jax.ShapeDtypeStruct((2, size, size, 5), jnp.uint8)
    params = jax.eval_shape(encoder.init, jax.random.key(0), obs)
    feature = jax.eval_shape(encoder.apply, params, obs)
    assert feature.shape == (2, 64) and feature.dtype == jnp.float32
    rows, cols = networks.patch_grid(size, size)
    assert rows == cols == -(-size // networks.PATCH_STRIDE)
    kernel = params["params"]["Dense_3"]["kernel"]  # flatten → feature
    assert kernel.shape == (rows * cols * networks.PATCH_CHANNELS[-1], 64)


def test_images_smaller_than_one_cell_are_refused_with_the_size():
    with pytest.raises(ValueError, match=r"at least 16×16.*\(8, 8, 5\)"):
        make_sac(SACConfig(architecture="patch"), (8, 8, 5), jnp.uint8, 2)


def test_space_to_depth_keeps_every_pixel_of_each_patch_together():
    x = jnp.arange(2 * 4 * 4 * 3).reshape(2, 4, 4, 3)
    y = networks.space_to_depth(x, 2)
    assert y.shape == (2, 2, 2, 12)
    np.testing.assert_array_equal(y[1, 0, 1], np.asarray(x[1, 0:2, 2:4]).reshape(-1))


def test_feature_is_bounded_and_depends_on_every_pixel():
    encoder = networks.PatchEncoder()
    obs = _batch().obs[:1].astype(jnp.float32)
    params = fast_jit(encoder.init)(jax.random.key(0), obs)
    feature = encoder.apply(params, obs)
    assert float(jnp.max(jnp.abs(feature))) < 1.0
    weights = jax.random.normal(jax.random.key(1), (64,))  # LayerNorm makes a plain sum flat
    grad = jax.grad(lambda o: (encoder.apply(params, o) @ weights).sum())(obs)
    assert np.all(np.abs(np.asarray(grad)).sum(axis=-1) > 0)  # no pixel is ignored


def test_state_layout_actor_copy_and_heads_only_targets():
    sac = _sac()
    state = fast_jit(sac.init)(jax.random.key(0))
    assert set(state.critic_params["params"]) == {"encoder", "heads"}
    assert set(state.target_critic_params["params"]) == {"heads"}
    assert _max_diff(_encoder(state.actor_params), _encoder(state.critic_params)) == 0.0
    for leaf in jax.tree.leaves(state.critic_params["params"]["heads"]):
        assert leaf.shape[0] == 2  # two critic heads, stacked
    obs = jax.ShapeDtypeStruct((1, SIZE, SIZE, CHANNELS), jnp.uint8)
    single = jax.eval_shape(networks.PatchEncoder().init, jax.random.key(0), obs)["params"]
    # One encoder, not one per critic: exactly the shapes of a lone PatchEncoder.
    assert jax.tree.map(jnp.shape, _encoder(state.critic_params)) == jax.tree.map(jnp.shape, single)


def test_shared_encoder_receives_no_actor_gradient():
    sac = _sac()
    state = fast_jit(sac.init)(jax.random.key(0))
    batch = _batch()
    key = jax.random.key(1)
    alpha = jnp.float32(0.2)
    (_, (_, _, feature)), critic_grads = jax.value_and_grad(sac.losses.critic_loss, has_aux=True)(
        state.critic_params, state.target_critic_params, state.actor_params, None, alpha, batch, key
    )
    assert _max_abs(_encoder(critic_grads)) > 0  # the critic trains the encoder

    def actor_loss(actor_params, critic_params):
        loss, _ = sac.losses.actor_loss(
            actor_params, None, critic_params, alpha, batch.obs, key, feature
        )
        return loss

    actor_grads, critic_side = jax.grad(actor_loss, argnums=(0, 1))(
        state.actor_params, state.critic_params
    )
    assert _max_abs(_encoder(actor_grads)) == 0.0  # the actor's copy is not trained
    assert _max_abs(_encoder(critic_side)) == 0.0  # nor, through it, the critics' encoder
    head_grads = {k: v for k, v in actor_grads["params"].items() if k != "encoder"}
    assert _max_abs(head_grads) > 0

    # Without the precomputed feature the actor loss encodes obs itself, still detached.
    no_feature = jax.grad(
        lambda c: sac.losses.actor_loss(state.actor_params, None, c, alpha, batch.obs, key)[0]
    )(state.critic_params)
    assert _max_abs(_encoder(no_feature)) == 0.0


def test_update_trains_the_encoder_and_the_actor_copy_follows():
    sac = _sac()
    state = fast_jit(sac.init)(jax.random.key(0))
    new, metrics = jax.jit(sac.update)(state, _batch(), jax.random.key(2))
    assert _max_diff(_encoder(new.critic_params), _encoder(state.critic_params)) > 0
    assert _max_diff(_encoder(new.actor_params), _encoder(new.critic_params)) == 0.0
    assert set(new.target_critic_params["params"]) == {"heads"}
    assert all(np.isfinite(float(v)) for v in metrics.values())
    # The deterministic policy runs from the actor's parameters alone.
    action = sac.act(sac.policy_params(new), _batch().obs, jax.random.key(3), True)
    assert action.shape == (BATCH, ACTION_SIZE)


def _updated(sac, updates: int, frozen: float):
    """The fresh state, the state after ``updates`` updates, and the jitted update."""
    state = fast_jit(sac.init)(jax.random.key(0))
    update = jax.jit(sac.update)
    new = state
    for i in range(updates):
        new, metrics = update(new, _batch(i), jax.random.key(i))
        assert float(metrics["actor_frozen"]) == frozen
    return state, new, update


def test_frozen_actor_freezes_the_shared_encoder_but_not_the_heads():
    state, new, update = _updated(_sac(freeze_actor_updates=2), 2, frozen=1.0)
    assert _max_diff(_encoder(new.critic_params), _encoder(state.critic_params)) == 0.0
    assert _max_diff(new.actor_params, state.actor_params) == 0.0
    heads = new.critic_params["params"]["heads"]
    assert _max_diff(heads, state.critic_params["params"]["heads"]) > 0
    thawed, _ = update(new, _batch(5), jax.random.key(5))
    assert _max_diff(_encoder(thawed.critic_params), _encoder(new.critic_params)) > 0
    assert _max_diff(_encoder(thawed.actor_params), _encoder(thawed.critic_params)) == 0.0


def test_an_encoder_kept_as_pretrained_stays_put_while_heads_and_actor_learn():
    state, new, _ = _updated(_sac(train_encoder=False), 3, frozen=0.0)
    for params in (new.critic_params, new.actor_params):
        assert _max_diff(_encoder(params), _encoder(state.critic_params)) == 0.0
    assert (
        _max_diff(new.critic_params["params"]["heads"], state.critic_params["params"]["heads"]) > 0
    )
    assert _max_diff(new.actor_params, state.actor_params) > 0
    with pytest.raises((TypeError, ValueError), match="train_encoder"):
        SACConfig(train_encoder="no")


def test_init_from_shares_the_given_encoder():
    sac = _sac()
    init = fast_jit(sac.init)
    pretrained_actor = init(jax.random.key(1)).actor_params
    trained_critic = init(jax.random.key(2)).critic_params
    # Actor only (critic pretraining): the critics start from the actor's encoder.
    state = sac.init_from(jax.random.key(3), actor_params=pretrained_actor)
    assert _max_diff(_encoder(state.critic_params), _encoder(pretrained_actor)) == 0.0
    assert _max_diff(state.actor_params, pretrained_actor) == 0.0
    # Both (double initialisation): the critics' encoder is the shared one.
    state = sac.init_from(
        jax.random.key(3), actor_params=pretrained_actor, critic_params=trained_critic
    )
    assert _max_diff(_encoder(state.actor_params), _encoder(trained_critic)) == 0.0
    assert _max_diff(state.target_critic_params, networks.heads_only(trained_critic)) == 0.0
    with pytest.raises(ValueError, match="target_critic_params"):
        sac.init_from(jax.random.key(3), target_critic_params=trained_critic)


def test_a_feature_is_refused_by_architectures_with_own_encoders():
    actor = networks.Actor(2, "light")
    obs = jnp.zeros((1, 16, 16, 5), jnp.uint8)
    params = jax.eval_shape(actor.init, jax.random.key(0), obs)
    with pytest.raises(ValueError, match="shared-encoder"):
        jax.eval_shape(actor.apply, params, obs, jnp.zeros((1, 64)))
