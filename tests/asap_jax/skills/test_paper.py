"""Paper-semantics skills: parameter mapping, generation, frames, gradients, validation."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax import skills

SPACE = skills.SkillSpace()
_generate = jax.jit(skills.generate, static_argnums=0)
_jac_generate = jax.jit(
    jax.jacfwd(lambda th, v, a: skills.generate(SPACE, th, v, a), argnums=(0, 1, 2))
)
_generate_batch = jax.jit(jax.vmap(skills.generate, in_axes=(None, 0, 0, 0)), static_argnums=0)


def _random_batch(key, batch, space=SPACE):
    k_u, k_v, k_a = jax.random.split(key, 3)
    action = jax.random.uniform(k_u, (batch, 4), minval=-1.0, maxval=1.0)
    theta = jax.vmap(lambda a: skills.to_physical(space, a))(action)
    v0 = jax.random.uniform(k_v, (batch,), minval=0.0, maxval=space.max_speed_mps)
    a0 = jax.random.uniform(k_a, (batch,), minval=-2.0, maxval=2.0)
    return theta, v0, a0


def test_default_space_has_the_paper_ranges():
    np.testing.assert_allclose(SPACE.low, [-5.0, -math.radians(30), 0.0, -2.0])
    np.testing.assert_allclose(SPACE.high, [5.0, math.radians(30), 10.0, 2.0])
    assert SPACE.horizon == 10 and SPACE.dt == 0.1 and SPACE.max_speed_mps == 10.0
    assert hash(SPACE) == hash(skills.SkillSpace())


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"horizon": 0}, "horizon"),
        ({"horizon": 2.5}, "horizon"),
        ({"dt": 0.0}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"lateral_range_m": (1.0, 1.0)}, "empty"),
        ({"speed_range_mps": (0.0, 20.0)}, "max_speed_mps"),
        ({"heading_range_rad": (-2.0, 2.0)}, "pi/2"),
        ({"accel_range_mps2": (0.0, float("inf"))}, "finite"),
        ({"min_path_length_m": 0.0}, "min_path_length_m"),
        ({"num_path_samples": 1}, "num_path_samples"),
    ],
)
def test_bad_skill_space_raises_a_clear_value_error(overrides, message):
    with pytest.raises(ValueError, match=message):
        skills.SkillSpace(**overrides)


def test_unit_and_physical_mappings_are_inverse_and_clip():
    action = jnp.array([-1.0, -0.25, 0.5, 1.0])
    theta = skills.to_physical(SPACE, action)
    np.testing.assert_allclose(theta, [-5.0, -math.radians(7.5), 7.5, 2.0], rtol=1e-6)
    np.testing.assert_allclose(skills.to_unit(SPACE, theta), action, atol=1e-6)
    wild = skills.to_physical(SPACE, jnp.array([3.0, -7.0, jnp.nan, jnp.inf]))
    np.testing.assert_allclose(wild, [5.0, -math.radians(30), 5.0, 0.0], atol=1e-6)


def test_straight_constant_speed_skill_matches_hand_computation():
    traj = _generate(SPACE, jnp.array([0.0, 0.0, 5.0, 0.0]), 5.0, 0.0)
    chex.assert_shape(traj, (SPACE.horizon, 5))
    t = np.arange(1, 11) * 0.1
    np.testing.assert_allclose(traj[:, 0], 5.0 * t, atol=1e-5)
    np.testing.assert_allclose(traj[:, 1:3], 0.0, atol=1e-6)
    np.testing.assert_allclose(traj[:, 3], 5.0, atol=1e-5)
    np.testing.assert_allclose(traj[:, 4], 0.0, atol=1e-4)


def test_speed_profile_meets_its_boundary_conditions_and_integrates_exactly():
    # 3 -> 6 m/s with a0 = 1, a_e = -1: never clamped, so S is the exact quartic.
    speed, accel, dist = jax.jit(skills.speed_profile, static_argnums=0)(SPACE, 3.0, 1.0, 6.0, -1.0)
    np.testing.assert_allclose([speed[-1], accel[-1]], [6.0, -1.0], atol=1e-5)
    T = 1.0
    dv, da = 6.0 - 3.0 - 1.0 * T, -1.0 - 1.0
    b3, b2 = (da * T - 2 * dv) / T**3, (3 * dv - da * T) / T**2
    t = np.arange(1, 11) * 0.1
    exact = 3.0 * t + 0.5 * t**2 + b2 * t**3 / 3 + b3 * t**4 / 4
    np.testing.assert_allclose(dist, exact, atol=1e-5)


def test_path_meets_its_boundary_conditions():
    y_e, phi_e, x_e = 2.0, 0.3, 7.0
    c2, c3 = np.asarray(skills.path_coefficients(y_e, math.tan(phi_e), x_e))
    np.testing.assert_allclose(c2 * x_e**2 + c3 * x_e**3, y_e, rtol=1e-6)
    np.testing.assert_allclose(2 * c2 * x_e + 3 * c3 * x_e**2, math.tan(phi_e), rtol=1e-6)


def test_default_path_ends_at_the_reach_of_the_speed_limit():
    assert SPACE.min_path_length_m == pytest.approx(10.0)  # 10 m/s for 1 s
    slow = np.asarray(skills.generate(SPACE, jnp.array([5.0, 0.0, 1.0, 0.0]), 1.0, 0.0))
    # At 1 m/s the vehicle covers the first metre of a 10-m lane-change path: a gentle turn.
    assert np.max(np.abs(slow[:, 2])) < math.radians(15.0)


def test_trajectory_lies_on_the_path_at_the_travelled_arc_length():
    space = skills.SkillSpace(min_path_length_m=1.0)  # x_e = S(T): the travelled distance
    with jax.enable_x64(True):
        theta = jnp.array([3.0, 0.4, 8.0, 1.0])
        traj = np.asarray(jax.jit(skills.generate, static_argnums=0)(space, theta, 6.0, 0.0))
        _, _, dist = jax.jit(skills.speed_profile, static_argnums=0)(space, 6.0, 0.0, 8.0, 1.0)
        x_e = float(dist[-1])
        c2, c3 = np.asarray(skills.path_coefficients(3.0, math.tan(0.4), x_e))
    np.testing.assert_allclose(traj[:, 1], c2 * traj[:, 0] ** 2 + c3 * traj[:, 0] ** 3, atol=1e-9)
    np.testing.assert_allclose(np.tan(traj[:, 2]), 2 * c2 * traj[:, 0] + 3 * c3 * traj[:, 0] ** 2)
    # Arc length from the origin to each state, by dense quadrature, equals the distance.
    xs = np.linspace(0.0, traj[-1, 0], 200001)
    ds = np.sqrt(1 + (2 * c2 * xs + 3 * c3 * xs**2) ** 2)
    arc = np.concatenate([[0], np.cumsum(0.5 * (ds[1:] + ds[:-1]) * np.diff(xs))])
    np.testing.assert_allclose(arc[-1], np.asarray(dist)[-1], atol=1e-6)
    assert traj[-1, 0] <= x_e


@pytest.mark.parametrize(
    ("theta", "v0", "a0"),
    [
        ([0.0, 0.0, 0.0, 0.0], 0.0, 0.0),  # standing still
        ([5.0, math.radians(30), 0.0, -2.0], 0.0, 0.0),  # still, extreme path
        ([-5.0, -math.radians(30), 0.0, -2.0], 10.0, -2.0),  # hard stop inside the window
        ([5.0, math.radians(30), 10.0, 2.0], 10.0, 2.0),  # clamped at v_max
        ([0.0, 0.0, 10.0, 0.0], 0.0, 0.0),  # straight, from rest
        ([-5.0, math.radians(30), 0.0, 2.0], 0.5, -2.0),  # short steep path
    ],
)
def test_edge_cases_have_finite_states_and_gradients(theta, v0, a0):
    theta = jnp.asarray(theta)
    traj = _generate(SPACE, theta, v0, a0)
    assert np.isfinite(np.asarray(traj)).all()
    speed = np.asarray(traj[:, 3])
    assert (speed >= 0).all() and (speed <= SPACE.max_speed_mps + 1e-6).all()
    steps = np.linalg.norm(np.diff(np.concatenate([[[0, 0]], traj[:, :2]]), axis=0), axis=1)
    # The vehicle never moves farther than its speed allows (distance is non-decreasing).
    assert (steps <= SPACE.max_speed_mps * SPACE.dt + 1e-5).all()
    grads = _jac_generate(theta, jnp.asarray(v0), jnp.asarray(a0))
    for g in grads:
        assert np.isfinite(np.asarray(g)).all()


def test_gradients_match_central_finite_differences():
    with jax.enable_x64(True):
        theta = jnp.array([2.0, -0.2, 7.0, 0.5])
        v0, a0 = jnp.asarray(4.0), jnp.asarray(0.3)

        def f(x):
            return skills.generate(SPACE, x[:4], x[4], x[5]).reshape(-1)

        x = jnp.concatenate([theta, jnp.stack([v0, a0])])
        jac = np.asarray(jax.jit(jax.jacfwd(f))(x))
        jac_rev = np.asarray(jax.jit(jax.jacrev(f))(x))
        eps = 1e-6
        probes = jnp.concatenate([x + eps * jnp.eye(6), x - eps * jnp.eye(6)])
        values = np.asarray(jax.jit(jax.vmap(f))(probes))
        fd = ((values[:6] - values[6:]) / (2 * eps)).T
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jac_rev, jac, rtol=1e-10, atol=1e-10)


def test_vmap_over_a_batch_equals_single_calls():
    theta, v0, a0 = _random_batch(jax.random.key(0), 8)
    batch = _generate_batch(SPACE, theta, v0, a0)
    chex.assert_shape(batch, (8, SPACE.horizon, 5))
    for i in range(8):
        np.testing.assert_allclose(batch[i], _generate(SPACE, theta[i], v0[i], a0[i]), atol=1e-5)
    assert np.isfinite(np.asarray(batch)).all()


def test_other_horizons_generate_their_own_shape():
    space = skills.SkillSpace(horizon=3)
    traj = _generate(space, jnp.array([1.0, 0.1, 6.0, 0.0]), 5.0, 0.0)
    chex.assert_shape(traj, (3, 5))
    np.testing.assert_allclose(traj[-1, 3], 6.0, atol=1e-5)


def test_world_and_ego_frames_are_inverse():
    theta, v0, a0 = _random_batch(jax.random.key(1), 1)
    ego = _generate(SPACE, theta[0], v0[0], a0[0])
    origin, heading = jnp.array([12.0, -3.0]), jnp.asarray(2.5)
    world = skills.to_world(ego, origin, heading)
    np.testing.assert_allclose(skills.to_ego(world, origin, heading), ego, atol=1e-4)
    # A pure rotation by +90° maps the ego x axis to world +y.
    quarter = skills.to_world(jnp.array([[1.0, 0.0, 0.0, 3.0, 0.0]]), jnp.zeros(2), math.pi / 2)
    np.testing.assert_allclose(quarter[0, :4], [0.0, 1.0, math.pi / 2, 3.0], atol=1e-6)


def test_batched_inputs_are_rejected_with_a_hint_to_vmap():
    with pytest.raises(AssertionError, match="vmap"):
        skills.generate(SPACE, jnp.zeros((2, 4)), 5.0, 0.0)
    with pytest.raises(AssertionError, match="vmap"):
        skills.generate(SPACE, jnp.zeros(4), jnp.zeros(2), 0.0)
    with pytest.raises(AssertionError, match="vmap"):
        skills.to_physical(SPACE, jnp.zeros((3, 4)))


def test_frame_maps_reject_integer_states_and_bad_origins():
    with pytest.raises(AssertionError, match="floating-point"):
        skills.to_world(jnp.zeros((3, 5), jnp.int32), jnp.zeros(2), 0.0)
    with pytest.raises(AssertionError, match="origin_xy"):
        skills.to_ego(jnp.zeros((3, 5)), jnp.zeros(3), 0.0)
