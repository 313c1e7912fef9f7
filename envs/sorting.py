"""A stable argsort for the short per-scene arrays of the traffic step.

XLA's CPU sort is a comparison sort that runs element by element; for a scene of M ≤ 256
vehicles it is several times slower than counting, for every element, the elements that come
before it (an (M, M) comparison that vectorises). `stable_argsort` picks the counting form up
to `PAIRWISE_MAX_SIZE` elements and `jnp.argsort` beyond; both give exactly the order of
``jnp.argsort(key, stable=True)``: ascending, ties by index, −0.0 equal to +0.0, NaNs last.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Counting beats the sort on a 2-core CPU up to about this many elements; at 257 the two are
# even (`python -m benchmarks.sorting`, `benchmarks/results/sorting.json`).
PAIRWISE_MAX_SIZE = 256


def _total_order_int(key: jax.Array) -> jax.Array:
    """int32 keys in the order of ``key`` (float32 in IEEE total order, or an integer)."""
    if jnp.issubdtype(key.dtype, jnp.floating):
        key = key.astype(jnp.float32)
        # As jnp.argsort: −0.0 ties with +0.0, and every NaN is one value, sorted last.
        key = jnp.where(key == 0, 0.0, jnp.where(jnp.isnan(key), jnp.nan, key))
        bits = jax.lax.bitcast_convert_type(key, jnp.int32)
        # Negative floats compare in reverse as integers: flipping the magnitude bits fixes it.
        return jnp.where(bits < 0, bits ^ jnp.int32(0x7FFFFFFF), bits)
    if jnp.issubdtype(key.dtype, jnp.integer) and jnp.iinfo(key.dtype).bits <= 32:
        return key
    raise TypeError(f"stable_argsort takes float or integer keys of ≤ 32 bits, got {key.dtype}")


def stable_argsort(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(order, rank)`` of the stable ascending sort of a 1-D ``key``.

    Args:
        key: (M,) float or integer sort keys.

    Returns:
        order: (M,) int32 indices of ``key`` in sorted order, ``jnp.argsort(key, stable=True)``.
        rank: (M,) int32 position of each element in ``order`` (its inverse).
    """
    if key.ndim != 1:
        raise ValueError(f"stable_argsort sorts one axis; got key of shape {key.shape}")
    m = key.shape[0]
    idx = jnp.arange(m, dtype=jnp.int32)
    if m > PAIRWISE_MAX_SIZE:
        order = jnp.argsort(key, stable=True).astype(jnp.int32)
        return order, jnp.zeros((m,), jnp.int32).at[order].set(idx)
    k = _total_order_int(key)
    before = (k[None, :] < k[:, None]) | (
        (k[None, :] == k[:, None]) & (idx[None, :] < idx[:, None])
    )
    rank = jnp.sum(before, axis=1, dtype=jnp.int32)
    return jnp.zeros((m,), jnp.int32).at[rank].set(idx), rank
