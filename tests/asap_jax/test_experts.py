"""The rule-based expert lives beside the simulator; ``asap_jax.experts`` re-exports it."""

import chex
import jax
import jax.numpy as jnp

import asap_jax.experts
import envs
from envs.highway import expert


def test_asap_jax_experts_re_exports_the_simulator_side_expert():
    assert asap_jax.experts.RuleExpertConfig is expert.RuleExpertConfig
    assert asap_jax.experts.expert_action is expert.expert_action
    assert set(asap_jax.experts.__all__) == {"RuleExpertConfig", "expert_action"}


def test_the_expert_gives_one_control_action_and_a_lane_per_scene():
    env, params = envs.make("highway", num_blocks=0, max_vehicles=8, traffic_density=0.05)
    state = jax.eval_shape(env.reset_state, jax.random.PRNGKey(0), params)
    settings = expert.RuleExpertConfig()
    action, lane = jax.eval_shape(
        lambda scene, key: expert.expert_action(env.config, settings, scene, jnp.int32(-1), key),
        state,
        jax.random.PRNGKey(1),
    )
    chex.assert_shape([action, lane], [(2,), ()])
    chex.assert_type([action, lane], [jnp.float32, jnp.int32])
