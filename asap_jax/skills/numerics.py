"""Small array kernels shared by the skill generators and their inverses (one example each)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["chord_distance", "cumsum", "safe_sqrt"]


def cumsum(values: jax.Array) -> jax.Array:
    """Cumulative sum of a short vector as a product with a constant triangular matrix.

    For the few dozen entries used here this is one small fused multiply-and-reduce, which XLA
    compiles and runs faster (especially under vmap and inside Jacobians) than a generic scan.

    Args:
        values: (n,) entries.

    Returns:
        (n,) running sums, out[i] = Σ_{j ≤ i} values[j].
    """
    n = values.shape[-1]
    return values @ jnp.asarray(np.triu(np.ones((n, n))), values.dtype)


def safe_sqrt(sq: jax.Array) -> jax.Array:
    """sqrt(sq) for sq ≥ 0 whose gradient stays finite (zero) where sq = 0.

    The inner ``where`` keeps sqrt's infinite derivative at 0 out of the backward pass.
    """
    return jnp.where(sq > 0.0, jnp.sqrt(jnp.where(sq > 0.0, sq, 1.0)), 0.0)


def chord_distance(xy: jax.Array) -> jax.Array:
    """Cumulative polyline distance from the origin through K positions.

    Args:
        xy: (K, 2) positions in m after the origin (0, 0).

    Returns:
        (K,) distance in m travelled from the origin to each position along the polyline.
    """
    pts = jnp.concatenate([jnp.zeros((1, 2), xy.dtype), xy], axis=0)
    sq = jnp.sum(jnp.diff(pts, axis=0) ** 2, axis=-1)
    return cumsum(safe_sqrt(sq))
