"""envs.sorting.stable_argsort gives exactly jnp.argsort(stable=True), on both of its paths."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.sorting import PAIRWISE_MAX_SIZE, stable_argsort

# Sizes on the counting path (1 … PAIRWISE_MAX_SIZE) and one on the argsort path.
SIZES = (1, 2, 65, PAIRWISE_MAX_SIZE, PAIRWISE_MAX_SIZE + 1)


def _check(key: np.ndarray) -> None:
    order, rank = jax.jit(stable_argsort)(jnp.asarray(key))
    expected = np.asarray(jnp.argsort(jnp.asarray(key), stable=True))
    np.testing.assert_array_equal(order, expected)
    np.testing.assert_array_equal(np.asarray(order)[np.asarray(rank)], np.arange(key.shape[0]))
    assert order.dtype == rank.dtype == jnp.int32


@pytest.mark.parametrize("size", SIZES)
def test_floats_with_ties_infinities_nans_and_signed_zeros(size):
    # jnp.argsort ties -0.0 with +0.0 and sorts every NaN last, ties by index.
    rng = np.random.default_rng(size)
    # Few distinct values, so ties are common, plus every special value.
    pool = np.array([-np.inf, -3.5, -0.0, 0.0, 1e-30, 2.0, 7.25, np.inf, np.nan], np.float32)
    key = rng.choice(pool, size=size).astype(np.float32)
    if size > 4:
        key[:4] = rng.normal(size=4) * 100  # and some unique values
        key[-1] = -np.nan  # a NaN with its sign bit set sorts last too
    _check(key)


@pytest.mark.parametrize("size", SIZES)
def test_integers(size):
    key = np.random.default_rng(size).integers(-5, 5, size=size, dtype=np.int32)
    key[0] = np.iinfo(np.int32).min
    _check(key)


def test_vmapped_scenes_match_argsort():
    key = jax.random.normal(jax.random.key(0), (8, 33)).round(1)  # rounded: ties
    order, rank = jax.vmap(stable_argsort)(key)
    np.testing.assert_array_equal(order, jnp.argsort(key, axis=1, stable=True))
    inverse = jnp.take_along_axis(order, rank, axis=1)
    np.testing.assert_array_equal(inverse, jnp.broadcast_to(jnp.arange(33), (8, 33)))


@pytest.mark.parametrize(
    "key, error, match",
    [
        (jnp.zeros((2, 3)), ValueError, "one axis"),
        (jnp.zeros((3,), bool), TypeError, "float or integer"),
    ],
)
def test_bad_keys_are_refused(key, error, match):
    with pytest.raises(error, match=match):
        stable_argsort(key)
