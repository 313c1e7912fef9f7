"""The shared solver and kernels: exact small solves, cumulative sums, box-constrained LM."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.skills import numerics, solver


@pytest.mark.parametrize("size", [2, 3, 4])
def test_spd_solve_agrees_with_numpy(size):
    rng = np.random.default_rng(size)
    m = rng.normal(size=(size, size))
    a = m @ m.T + size * np.eye(size)
    b = rng.normal(size=size)
    with jax.enable_x64(True):
        x = np.asarray(solver.spd_solve(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-10)


def test_lstsq2_agrees_with_numpy_least_squares():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(10, 2))
    b = rng.normal(size=10)
    with jax.enable_x64(True):
        coef = np.asarray(solver.lstsq2(jnp.asarray(a), jnp.asarray(b), 0.0))
    np.testing.assert_allclose(coef, np.linalg.lstsq(a, b, rcond=None)[0], rtol=1e-10)


def test_cumsum_and_chord_distance_agree_with_numpy():
    rng = np.random.default_rng(1)
    values = rng.normal(size=12)
    xy = np.cumsum(rng.normal(size=(7, 2)), axis=0)
    with jax.enable_x64(True):
        np.testing.assert_allclose(numerics.cumsum(jnp.asarray(values)), np.cumsum(values))
        steps = np.linalg.norm(np.diff(np.vstack([np.zeros(2), xy]), axis=0), axis=1)
        np.testing.assert_allclose(numerics.chord_distance(jnp.asarray(xy)), np.cumsum(steps))


def test_safe_sqrt_has_a_finite_gradient_at_zero():
    grad = jax.grad(lambda x: numerics.safe_sqrt(x**2))(0.0)
    assert float(grad) == 0.0
    np.testing.assert_allclose(numerics.safe_sqrt(jnp.asarray(4.0)), 2.0)


def test_grid_and_random_starts_fill_the_unit_box():
    config = solver.RecoveryConfig(num_grid_lateral=3, num_grid_heading=2, num_grid_speed=1)
    starts = np.asarray(solver.grid_and_random(jax.random.key(0), config, 4))
    assert starts.shape == (config.num_grid + config.num_random_starts, 4)
    assert (np.abs(starts) <= 0.9).all()
    np.testing.assert_array_equal(starts[: config.num_grid, 3], 0.0)


def test_multistart_lm_lands_on_the_bound_nearest_an_outside_target():
    target = jnp.asarray([0.3, 1.7, -2.0])
    objective = solver.Objective(
        residual=lambda u: u - target, weights=None, loss=lambda e: jnp.sum(e**2)
    )
    starts = jnp.asarray([[0.0, 0.0, 0.0], [0.5, -0.5, 0.5]])
    config = solver.RecoveryConfig(lm_steps=8, lm_jacobian_every=1)
    u, loss = jax.jit(lambda s: solver.multistart_minimise(objective, s, config))(starts)
    np.testing.assert_allclose(u, [0.3, 1.0, -1.0], atol=1e-5)
    np.testing.assert_allclose(loss, 0.7**2 + 1.0**2, atol=1e-4)
