"""Reference semantics: the released code's skill generator, test vectors and NumPy parity."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.skills import reference
from asap_jax.testing import numpy_reference


@functools.cache
def _batched(horizon: int):
    return jax.jit(jax.vmap(functools.partial(reference.generate, horizon=horizon)))


@pytest.mark.parametrize(
    ("action", "v0", "expected_end", "end_speed"),
    [
        ((0.0, 0.0, 0.0), 5.0, (5.0, 0.0), 5.0),
        ((1.0, 0.0, 0.0), 5.0, (4.9825, 0.3680), None),
        ((0.0, 0.0, 1.0), 0.0, (0.9259, 0.0), 2.374),
        ((0.0, 0.0, -1.0), 10.0, (9.0741, 0.0), 7.626),
        ((0.5, 0.2, 0.6), 6.0, (6.1822, 0.1684), 6.475),
    ],
)
def test_generator_reproduces_the_original_test_vectors(action, v0, expected_end, end_speed):
    params = reference.action_to_params(jnp.asarray(action))
    traj = np.asarray(
        _batched(10)(params[None, 0], params[None, 1], jnp.array([v0]), params[None, 2])[0]
    )
    chex.assert_shape(traj, (11, 4))
    np.testing.assert_allclose(traj[0, :2], 0.0, atol=1e-6)
    np.testing.assert_allclose(traj[-1, :2], expected_end, atol=1e-4)
    if end_speed is not None:
        # The vectors are quoted to 3 decimals.
        np.testing.assert_allclose(traj[-1, 2], end_speed, atol=6e-4)
    if action == (0.0, 0.0, 0.0):
        np.testing.assert_allclose(traj[:, 0], np.arange(11) * 0.5, atol=1e-5)
        np.testing.assert_allclose(traj[:, 2], 5.0, atol=1e-4)
        np.testing.assert_allclose(traj[:, 3], 0.0, atol=1e-6)
    if action == (1.0, 0.0, 0.0):
        np.testing.assert_allclose(traj[-1, 3], 7.95, atol=5e-3)
    if action == (0.5, 0.2, 0.6):
        np.testing.assert_allclose(params, [2.5, 6.0, 8.0], atol=1e-6)


@pytest.mark.parametrize("horizon", [1, 3, 5, 10, 15, 20])
def test_generator_matches_a_numpy_transcription_on_random_cases(horizon):
    rng = np.random.default_rng(horizon)
    n = 16
    lat = rng.uniform(-5, 5, n)
    yaw = rng.uniform(-30, 30, n)
    v0 = rng.uniform(0, 10, n)
    v1 = rng.uniform(0, 10, n)
    with jax.enable_x64(True):
        ours = np.asarray(_batched(horizon)(lat, yaw, v0, v1))
    expected = np.stack(
        [numpy_reference.generate(*c, horizon) for c in zip(lat, yaw, v0, v1, strict=True)]
    )
    chex.assert_shape(ours, (n, horizon + 1, 4))
    np.testing.assert_allclose(ours, expected, atol=1e-5)


def test_float32_generator_stays_within_test_vector_precision_of_float64():
    rng = np.random.default_rng(7)
    args = [rng.uniform(lo, hi, 32) for lo, hi in ((-5, 5), (-30, 30), (0, 10), (0, 10))]
    ours = np.asarray(_batched(10)(*(a.astype(np.float32) for a in args)))
    expected = np.stack([numpy_reference.generate(*c, 10) for c in zip(*args, strict=True)])
    np.testing.assert_allclose(ours, expected, atol=1e-4)


def test_dynamic_constraint_bites_at_short_horizons():
    # Horizon 1 bounds v1 to v0 ± 2 m/s, so 0 -> 10 m/s behaves like 0 -> 2 m/s.
    fast = _batched(1)(jnp.zeros(1), jnp.zeros(1), jnp.zeros(1), jnp.array([10.0]))
    capped = _batched(1)(jnp.zeros(1), jnp.zeros(1), jnp.zeros(1), jnp.array([2.0]))
    np.testing.assert_allclose(fast, capped, atol=1e-6)


def test_action_mapping_clips_and_inverts():
    params = reference.action_to_params(jnp.array([0.3, -0.5, 0.2]))
    np.testing.assert_allclose(params, [1.5, -15.0, 6.0], atol=1e-6)
    np.testing.assert_allclose(reference.params_to_action(params), [0.3, -0.5, 0.2], atol=1e-6)
    clipped = reference.action_to_params(jnp.array([2.0, -2.0, -3.0]))
    np.testing.assert_allclose(clipped, [5.0, -30.0, 0.0], atol=1e-6)


def test_gradients_are_finite_when_standing_still():
    def end_x(v1):
        return reference.generate(0.0, 0.0, 0.0, v1, 10)[:, 2].sum()

    grad = jax.jit(jax.grad(end_x))(jnp.asarray(0.0))
    assert np.isfinite(float(grad))


def test_bad_horizon_raises():
    with pytest.raises(ValueError, match="horizon"):
        reference.generate(0.0, 0.0, 5.0, 5.0, horizon=0)


def test_batched_parameters_are_rejected_with_a_hint_to_vmap():
    with pytest.raises(AssertionError, match="vmap"):
        reference.generate(jnp.zeros(3), 0.0, 5.0, 5.0)
    with pytest.raises(AssertionError, match="vmap"):
        reference.action_to_params(jnp.zeros((2, 3)))


def test_reference_cost_matches_the_numpy_transcription():
    rng = np.random.default_rng(3)
    generated, window = rng.normal(size=(2, 11, 4))
    expected = numpy_reference.l1_cost(generated, window)
    with jax.enable_x64(True):
        ours = float(reference.reference_cost(generated, window))
    np.testing.assert_allclose(ours, expected, rtol=1e-12)
