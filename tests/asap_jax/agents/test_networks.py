"""Networks: the paper architecture's size, image scaling and shapes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from asap_jax.agents import networks
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.testing.fakes import fast_jit


def test_paper_architecture_at_200x200x5_has_the_released_parameter_counts():
    sac = make_sac(SACConfig(architecture="paper"), (200, 200, 5), jnp.uint8, 3)
    state = jax.eval_shape(sac.init, jax.random.key(0))  # no 7.8 M-parameter allocation
    actor = networks.count_params(state.actor_params)
    critics = networks.count_params(state.critic_params)
    encoder = networks.count_params(state.actor_params["params"]["ConvEncoder_0"])
    # Reference §7.1: encoder 2,586,624; actor 2,591,174; each critic 2,591,248; total 7.77 M.
    assert encoder == 2_586_624
    assert actor == 2_591_174
    assert critics == 2 * 2_591_248
    assert actor + critics == 7_773_670


def test_each_critic_has_its_own_encoder():
    critic = networks.TwinCritic("light")
    obs, action = jnp.zeros((1, 16, 16, 2), jnp.uint8), jnp.zeros((1, 3))
    params = jax.eval_shape(critic.init, jax.random.key(0), obs, action)["params"]
    assert set(params) == {"VmapCritic_0"}
    for leaf in jax.tree.leaves(params):
        assert leaf.shape[0] == 2  # one slice per critic, encoder included


def test_uint8_inputs_are_scaled_to_unit_range_inside_the_network():
    actor = networks.Actor(2, "mlp", (8,))
    obs_u8 = jax.random.randint(jax.random.key(0), (3, 6), 0, 256).astype(jnp.uint8)
    apply = fast_jit(lambda k, v: actor.apply(actor.init(k, obs_u8), v))
    mu_u8, _ = apply(jax.random.key(1), obs_u8)
    mu_f, _ = apply(jax.random.key(1), obs_u8.astype(jnp.float32) / 255.0)
    np.testing.assert_allclose(mu_u8, mu_f, rtol=1e-5, atol=1e-7)


def _primitives(module, x):
    params = jax.eval_shape(module.init, jax.random.key(0), x)
    jaxpr = jax.make_jaxpr(module.apply)(params, x)
    return [str(eqn.primitive) for eqn in jaxpr.eqns]


def test_paper_actor_encoder_is_linear_and_critic_encoder_is_not():
    x = jnp.zeros((1, 20, 20, 5), jnp.uint8)
    actor_prims = _primitives(networks.ConvEncoder((128, 128, 64), conv_activation=False), x)
    critic_prims = _primitives(networks.ConvEncoder((128, 128, 64), conv_activation=True), x)
    assert actor_prims.count("conv_general_dilated") == 3
    # Only affine operations in the actor's stack; a ReLU (a custom_jvp call) after each
    # critic conv.
    affine = {
        "convert_element_type",
        "div",
        "conv_general_dilated",
        "reshape",
        "add",
        "dot_general",
    }
    assert set(actor_prims) <= affine
    assert critic_prims.count("custom_jvp_call") == 3


def test_log_std_is_clamped_and_heads_start_near_zero():
    actor = networks.Actor(3, "mlp", (16,))
    obs = jnp.ones((4, 5))
    params = fast_jit(actor.init)(jax.random.key(0), obs)
    mu, log_std = actor.apply(params, obs)
    assert float(jnp.max(jnp.abs(mu))) < 0.2
    big = jax.tree.map(lambda x: x * 1e4, params)
    _, log_std = actor.apply(big, obs * 100)
    assert float(log_std.min()) >= networks.LOG_STD_MIN
    assert float(log_std.max()) <= networks.LOG_STD_MAX
