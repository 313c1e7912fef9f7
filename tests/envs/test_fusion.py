"""``envs.fusion.materialize`` changes nothing but where XLA writes values."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from envs.fusion import materialize


def test_materialize_returns_every_leaf_bit_for_bit_under_jit_and_vmap():
    key = jax.random.key(0)
    tree = {
        "x": jax.random.normal(key, (4, 7)),
        "lane": jnp.arange(7, dtype=jnp.int32) - 3,
        "valid": jnp.array([True, False, True]),
        "step": jnp.int32(5),
        "nested": (jnp.full((2, 3, 2), jnp.nan), jnp.float32(-0.0)),
    }
    chex.assert_trees_all_equal(materialize(tree), tree)
    chex.assert_trees_all_equal(jax.jit(materialize)(tree), tree)
    batched = jax.tree.map(lambda a: jnp.stack([a, a]), tree)
    chex.assert_trees_all_equal(jax.vmap(materialize)(batched), batched)
    # Dtypes and the sign of zero survive.
    out = jax.jit(materialize)(tree)
    assert out["lane"].dtype == jnp.int32 and out["valid"].dtype == jnp.bool_
    assert np.signbit(np.asarray(out["nested"][1]))


def test_materialize_passes_gradients_through():
    f = lambda x: jnp.sum(materialize(x * x))
    np.testing.assert_allclose(jax.grad(f)(jnp.arange(3.0)), [0.0, 2.0, 4.0])
