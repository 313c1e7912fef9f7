"""A materialisation point for XLA's CPU fusion (``materialize``).

XLA fuses elementwise code into its consumers and, when every consumer of a value can fuse it,
duplicates the value's whole producer chain into each of them instead of writing it once. A
step whose outputs all feed fusible consumers (the per-leaf ``jnp.where`` that freezes a finished
episode, the events computed from the new scene) then recomputes its long tail of gathers and
poses once per output leaf. Materialising the graph traffic step's result and the junction's
new state made auto-resetting rollouts of 256 envs on 2 CPU cores 1.8× (roundabout, 2,234 →
4,018 steps/s) and 1.36× (intersection, 4,550 → 6,206) faster
(``python -m benchmarks.env_throughput --scenario S --num-envs 256 --steps 50``, back to back).
``jax.lax.optimization_barrier`` does not prevent the duplication on XLA CPU (measured: it is
gone from the optimised HLO).
"""

from __future__ import annotations

from typing import TypeVar

import jax

T = TypeVar("T")


def materialize(tree: T) -> T:
    """``tree`` unchanged, each array leaf of rank ≥ 1 computed once into its own buffer.

    Every such leaf is updated in place at its first element with that element's own value (a
    ``dynamic-update-slice``, which needs its operand in a buffer), so XLA evaluates the leaf's
    producer once instead of fusing it into every consumer. Scalars pass through.

    Args:
        tree: a pytree of arrays.

    Returns:
        The same values, bit for bit.
    """

    def one(leaf):
        if getattr(leaf, "ndim", 0) == 0:
            return leaf
        first = (0,) * leaf.ndim
        return leaf.at[first].set(leaf[first])

    return jax.tree.map(one, tree)
