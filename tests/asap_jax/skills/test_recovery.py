"""Skill recovery: round trips for both semantics, segmentation, shapes, retracing, validation."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax import skills
from asap_jax.skills import reference
from asap_jax.skills.reference import REFERENCE_HIGH, REFERENCE_LOW

SPACE = skills.SkillSpace()
CONFIG = skills.RecoveryConfig()
BATCH = 16  # every paper-semantics call below uses (BATCH, T, C) so one program serves them all


def _recover_padded(segments, v0, a0, key):
    """skills.recover on a batch padded to BATCH by repeating the last segment."""
    n = segments.shape[0]
    pad = BATCH - n
    segments = np.concatenate([segments, np.repeat(segments[-1:], pad, axis=0)])
    v0 = np.concatenate([v0, np.repeat(v0[-1:], pad)])
    a0 = np.concatenate([a0, np.repeat(a0[-1:], pad)])
    result = skills.recover(SPACE, segments, v0, a0, key=key)
    return jax.tree.map(lambda x: x[:n], result)


_generate_batch = jax.jit(jax.vmap(skills.generate, in_axes=(None, 0, 0, 0)), static_argnums=0)


@pytest.fixture(scope="module")
def generated():
    key = jax.random.key(42)
    k_u, k_v, k_a = jax.random.split(key, 3)
    batch = 64
    action = jax.random.uniform(k_u, (batch, 4), minval=-1.0, maxval=1.0)
    theta = jax.vmap(lambda a: skills.to_physical(SPACE, a))(action)
    v0 = jax.random.uniform(k_v, (batch,), minval=0.0, maxval=10.0)
    a0 = jax.random.uniform(k_a, (batch,), minval=-2.0, maxval=2.0)
    return theta, v0, a0, _generate_batch(SPACE, theta, v0, a0)


@pytest.fixture(scope="module")
def recovered(generated):
    _, v0, a0, traj = generated
    chunks = [
        skills.recover(
            SPACE,
            traj[i : i + BATCH, :, :4],
            v0[i : i + BATCH],
            a0[i : i + BATCH],
            key=jax.random.key(i),
            config=CONFIG,
        )
        for i in range(0, traj.shape[0], BATCH)
    ]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *chunks)


def test_round_trip_recovers_generated_skills_to_under_a_centimetre(generated, recovered):
    _, v0, a0, traj = generated
    chex.assert_shape(recovered.theta, (64, 4))
    chex.assert_shape(recovered.action, (64, 4))
    chex.assert_shape(recovered.error, (64,))
    chex.assert_shape(recovered.trajectory, (64, SPACE.horizon, 5))
    regenerated = _generate_batch(SPACE, recovered.theta, v0, a0)
    error = np.linalg.norm(np.asarray(regenerated[..., :2] - traj[..., :2]), axis=-1).mean(-1)
    assert np.median(error) < 0.01
    np.testing.assert_allclose(recovered.error, error, atol=1e-5)
    assert np.percentile(error, 95) < 0.05


def test_recovered_parameters_respect_the_bounds(recovered):
    theta = np.asarray(recovered.theta)
    assert (theta >= SPACE.low - 1e-6).all() and (theta <= SPACE.high + 1e-6).all()
    assert (np.abs(np.asarray(recovered.action)) <= 1.0).all()
    np.testing.assert_allclose(
        jax.vmap(lambda u: skills.to_physical(SPACE, u))(recovered.action), theta, atol=1e-5
    )


def test_positions_only_segments_are_recovered_with_an_adam_phase(generated):
    _, v0, a0, traj = generated
    # This program is compiled anyway (two columns), so it also exercises the Adam phase.
    config = skills.RecoveryConfig(adam_steps=10)
    result = skills.recover(
        SPACE, traj[:BATCH, :, :2], v0[:BATCH], a0[:BATCH], key=jax.random.key(1), config=config
    )
    assert np.median(np.asarray(result.error)) < 0.01
    assert (np.abs(np.asarray(result.action)) <= 1.0).all()


def test_single_example_recovery_has_unbatched_shapes(generated):
    _, v0, a0, traj = generated
    one = jax.eval_shape(
        lambda *args: skills.recover_one(SPACE, CONFIG, *args),
        traj[3, :, :4],
        v0[3],
        a0[3],
        jax.random.key(0),
    )
    chex.assert_shape([one.theta, one.action], (4,))
    chex.assert_shape([one.error, one.loss], ())
    chex.assert_shape(one.trajectory, (SPACE.horizon, 5))


def test_repeated_calls_do_not_retrace(generated, recovered):
    _, v0, a0, traj = generated
    recover_batch = skills.make_recovery(SPACE, CONFIG)
    size = recover_batch._cache_size()
    assert size >= 1  # the fixture already compiled it through skills.recover
    first = recover_batch(traj[:BATCH, :, :4], v0[:BATCH], a0[:BATCH], jax.random.key(7))
    second = recover_batch(
        traj[BATCH:, :, :4][:BATCH], v0[BATCH:][:BATCH], a0[BATCH:][:BATCH], jax.random.key(8)
    )
    jax.block_until_ready((first, second))
    assert recover_batch._cache_size() == size
    assert skills.make_recovery(SPACE, CONFIG) is recover_batch


def test_off_manifold_input_gives_finite_in_bounds_results():
    rng = np.random.default_rng(0)
    segments = rng.normal(0.0, 3.0, (BATCH, SPACE.horizon, 4)).astype(np.float32)
    zeros = np.zeros(BATCH, np.float32)
    result = skills.recover(SPACE, segments, zeros, zeros, key=jax.random.key(2))
    for leaf in jax.tree.leaves(result):
        assert np.isfinite(np.asarray(leaf)).all()
    assert (np.abs(np.asarray(result.action)) <= 1.0).all()


def test_segment_demonstration_cuts_a_straight_constant_speed_track():
    speed, heading, horizon = 6.0, 0.7, 10
    t = np.arange(35) * 0.1
    states = np.stack(
        [
            3.0 + speed * t * math.cos(heading),
            -2.0 + speed * t * math.sin(heading),
            np.full_like(t, heading),
            np.full_like(t, speed),
        ],
        axis=1,
    )
    segments, v0, a0, origins = skills.segment_demonstration(
        jnp.asarray(states, jnp.float32), horizon
    )
    chex.assert_shape(segments, (3, horizon, 4))
    k = np.arange(1, horizon + 1) * 0.1
    for m in range(3):
        np.testing.assert_allclose(segments[m, :, 0], speed * k, atol=1e-4)
        np.testing.assert_allclose(segments[m, :, 1:3], 0.0, atol=1e-4)
        np.testing.assert_allclose(segments[m, :, 3], speed, atol=1e-6)
        np.testing.assert_allclose(origins[m], states[m * horizon, :3], atol=1e-5)
    np.testing.assert_allclose(v0, speed)
    np.testing.assert_allclose(a0, 0.0, atol=1e-5)
    result = _recover_padded(
        np.asarray(segments), np.asarray(v0), np.asarray(a0), jax.random.key(3)
    )
    np.testing.assert_allclose(result.theta, np.tile([0.0, 0.0, speed, 0.0], (3, 1)), atol=1e-3)
    assert float(result.error.max()) < 1e-3


def test_segment_demonstration_rejects_too_short_tracks():
    with pytest.raises(ValueError, match="at least"):
        skills.segment_demonstration(jnp.zeros((5, 4)), 10)


@pytest.fixture(scope="module")
def reference_case():
    rng = np.random.default_rng(5)
    n = 32
    params = np.stack(
        [rng.uniform(lo, hi, n) for lo, hi in zip(REFERENCE_LOW, REFERENCE_HIGH, strict=True)],
        axis=1,
    ).astype(np.float32)
    v0 = rng.uniform(0.1, 9.9, n).astype(np.float32)
    windows = jax.jit(jax.vmap(reference.generate))(params[:, 0], params[:, 1], v0, params[:, 2])
    return params, v0, windows


def test_reference_recovery_round_trip_reaches_near_zero_cost(reference_case):
    params, v0, windows = reference_case
    found, cost = skills.recover_reference(windows, v0)
    chex.assert_shape(found, (32, 3))
    chex.assert_shape(cost, (32,))
    assert np.median(np.asarray(cost)) < 1e-2
    assert np.median(np.abs(np.asarray(found[:, 0]) - params[:, 0])) < 0.05
    assert np.median(np.abs(np.asarray(found[:, 2]) - params[:, 2])) < 0.01
    assert (np.asarray(found) >= REFERENCE_LOW - 1e-5).all()
    assert (np.asarray(found) <= REFERENCE_HIGH + 1e-5).all()


def test_reference_recovery_reports_the_true_l1_cost_with_derived_v0(reference_case):
    _, _, windows = reference_case
    found, cost = skills.recover_reference(windows)
    v0 = np.clip(np.hypot(windows[:, 0, 2], windows[:, 0, 3]), 0.1, 9.9).astype(np.float32)
    regen = jax.jit(jax.vmap(reference.generate))(found[:, 0], found[:, 1], v0, found[:, 2])
    expected = jax.jit(jax.vmap(skills.reference_cost))(regen, windows)
    np.testing.assert_allclose(cost, expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"num_refine": 0}, "num_refine"),
        ({"num_grid_lateral": -1}, "num_grid_lateral"),
        ({"lm_steps": 2.5}, "lm_steps"),
        ({"lm_jacobian_every": 0}, "lm_jacobian_every"),
        ({"adam_learning_rate": 0.0}, "adam_learning_rate"),
        ({"speed_weight_s": -1.0}, "speed_weight_s"),
        (
            {"analytic_start": False, "num_grid_lateral": 0, "num_random_starts": 0},
            "no starts",
        ),
    ],
)
def test_bad_recovery_config_raises_a_clear_value_error(overrides, message):
    with pytest.raises(ValueError, match=message):
        skills.RecoveryConfig(**overrides)


def test_segments_of_the_wrong_shape_are_rejected():
    with pytest.raises(ValueError, match="horizon"):
        skills.recover(SPACE, np.zeros((2, 7, 4)), np.zeros(2), np.zeros(2), key=jax.random.key(0))
    with pytest.raises(ValueError, match="windows"):
        skills.recover_reference(np.zeros((2, 11, 3)))


def test_start_states_that_do_not_match_the_batch_are_rejected_before_tracing_the_solver():
    segments = np.zeros((BATCH, SPACE.horizon, 4), np.float32)
    with pytest.raises(AssertionError, match=r"\(B,\)"):
        skills.make_recovery(SPACE, CONFIG)(
            segments, np.zeros(3), np.zeros(BATCH), jax.random.key(0)
        )
    with pytest.raises(AssertionError, match=r"\(B,\)"):
        skills.recover(
            SPACE, segments, np.zeros((BATCH, 1)), np.zeros(BATCH), key=jax.random.key(0)
        )
