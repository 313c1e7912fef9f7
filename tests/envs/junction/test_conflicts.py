"""The junction block of the vector observation (``envs.junction.conflicts``): where it sits,
that ``num_conflicts=0`` gives the layout without it, and that it shows the vehicles the expert
yields to."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import ego as ego_lib
from envs.highway.env import VEHICLE_FEATURES
from envs.junction import expert as expert_lib
from envs.junction.conflicts import (
    CONFLICT_FEATURES,
    CONFLICT_RANGE_M,
    EGO_CONFLICT_FEATURES,
    conflict_size,
)
from envs.junction.env import EGO_FEATURES, ROUTE_FEATURES

START = EGO_FEATURES + ROUTE_FEATURES


def test_the_block_sits_between_the_route_preview_and_the_nearest_vehicles():
    with_block, params = envs.make("roundabout", num_maps=1)
    without, _ = envs.make("roundabout", num_maps=1, num_conflicts=0)
    m, k = with_block.config.num_conflicts, with_block.config.num_nearest
    assert with_block.vector_size == START + conflict_size(m) + VEHICLE_FEATURES * k
    assert conflict_size(m) == EGO_CONFLICT_FEATURES + CONFLICT_FEATURES * m
    assert without.vector_size == START + VEHICLE_FEATURES * k and conflict_size(0) == 0

    keys = jax.random.split(jax.random.key(0), 4)
    states = jax.vmap(with_block.reset_state, (0, None))(keys, params)
    full = np.asarray(jax.jit(jax.vmap(with_block.vector_observation))(states))
    bare = np.asarray(jax.jit(jax.vmap(without.vector_observation))(states))
    block = full[:, START : START + conflict_size(m)]
    assert np.any(block[:, EGO_CONFLICT_FEATURES] == 1.0)  # a foe is shown at some start
    np.testing.assert_array_equal(np.delete(full, np.s_[START : START + conflict_size(m)], 1), bare)


@pytest.mark.parametrize("value", [-1, 2.5, 65])
def test_a_bad_number_of_conflicts_is_refused_with_the_field_named(value):
    with pytest.raises((ValueError, TypeError), match="num_conflicts"):
        envs.make("intersection", num_conflicts=value)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["roundabout", "intersection"])
def test_whenever_the_expert_waits_a_foe_is_shown(scenario):
    """The expert (with the demonstrations' perturbation) waits before a cluster for a holder
    or an arriving vehicle of a foe cluster: the block shows at least one foe at every such
    step, its own cluster within range, foes nearest first and absent slots empty."""
    env, params = envs.make(scenario)
    expert = expert_lib.JunctionExpertConfig()
    m = env.config.num_conflicts

    def body(carry, k):
        st, memory = carry
        action, new_memory, info = expert_lib.expert_step(env, expert, st, memory, k)
        obs = env.vector_observation(st)
        new = env.transition(k, st, lambda e: ego_lib.bicycle_step(env.config, e, action), params)
        new = jax.tree.map(lambda a, b: jnp.where(st.done, a, b), st, new[0])
        return (new, new_memory), (obs, ~st.done & info.waiting)

    @jax.jit
    def rollout(key):
        state = env.reset_state(key, params)
        init = (state, expert_lib.initial_memory())
        return jax.lax.scan(body, init, jax.random.split(key, 600))[1]

    obs, waiting = map(np.asarray, jax.vmap(rollout)(jax.random.split(jax.random.key(0), 4)))
    block = obs[..., START : START + conflict_size(m)]
    foes = block[..., EGO_CONFLICT_FEATURES:].reshape(*block.shape[:-1], m, CONFLICT_FEATURES)
    present = foes[..., 0] > 0
    assert waiting.sum() >= 20, waiting.sum()  # it met traffic
    assert np.all(present[waiting].any(-1)), (~present[waiting].any(-1)).sum()
    assert np.all(block[..., 0][waiting] < 1.0)
    distance = np.where(present, foes[..., 5], 1e9)
    assert np.all(np.diff(distance, axis=-1)[present[..., 1:]] >= 0)
    assert np.all((foes[..., 5][present] >= 0) & (foes[..., 5][present] < 1))
    assert np.all(foes[~present] == 0)

    # The block adds what the K nearest vehicles miss: the foe nearest its cluster is often not
    # among them (ego-frame positions compared to 5 cm).
    k = env.config.num_nearest
    nearest = obs[..., START + conflict_size(m) :].reshape(*obs.shape[:-1], k, VEHICLE_FEATURES)
    foe_xy = foes[..., 0, 1:3] * CONFLICT_RANGE_M
    near_xy = nearest[..., 1:3] * env.config.perception_range_m
    same = np.abs(near_xy - foe_xy[..., None, :]).max(-1) < 0.05
    shown = np.any(same & (nearest[..., 0] > 0), axis=-1)
    missed = int((~shown[waiting]).sum())
    print(f"{scenario}: nearest foe not among the {k} nearest at {missed} of {waiting.sum()} waits")
    assert missed > 0
