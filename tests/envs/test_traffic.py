"""Hand-computed IDM and MOBIL cases and the neighbour search."""

import jax.numpy as jnp
import numpy as np
import pytest

from envs import neighbours as search
from envs import traffic
from envs.highway.config import default_params

IDM = dict(accel_max=3.0, decel_comfort=5.0, min_gap=5.0, time_headway=1.5, delta=4.0)


def test_idm_free_road_at_rest_accelerates_at_full_rate():
    a = traffic.idm_acceleration(0.0, 10.0, jnp.inf, 0.0, **IDM)
    np.testing.assert_allclose(a, 3.0, rtol=1e-6)


def test_idm_free_road_at_desired_speed_is_zero():
    a = traffic.idm_acceleration(10.0, 10.0, jnp.inf, 0.0, **IDM)
    np.testing.assert_allclose(a, 0.0, atol=1e-6)


def test_idm_following_matches_hand_computation():
    # v = 8, v0 = 10, gap 20 m, closing at 2 m/s.
    v, v0, gap, dv = 8.0, 10.0, 20.0, 2.0
    s_star = 5.0 + 8.0 * 1.5 + 8.0 * 2.0 / (2 * np.sqrt(15.0))
    expected = 3.0 * (1 - (0.8) ** 4 - (s_star / gap) ** 2)
    a = traffic.idm_acceleration(v, v0, gap, dv, **IDM)
    np.testing.assert_allclose(a, expected, rtol=1e-5)


def test_idm_desired_gap_never_below_jam_distance_when_opening():
    # Leader much faster: the dynamic term is negative and clipped at zero, s* = s0.
    a = traffic.idm_acceleration(2.0, 10.0, 10.0, -20.0, **IDM)
    expected = 3.0 * (1 - 0.2**4 - (5.0 / 10.0) ** 2)
    np.testing.assert_allclose(a, expected, rtol=1e-5)


def test_idm_brakes_hard_when_too_close():
    a = traffic.idm_acceleration(5.0, 5.0, 1.0, 0.0, **IDM)
    assert a < -50.0


def test_mobil_accepts_only_with_safe_and_sufficient_gain():
    kw = dict(politeness=0.0, gain_threshold=0.2, safe_braking=2.0)
    # Gain 0.5 > 0.2, new follower brakes 1 m/s² (safe).
    assert traffic.mobil_accepts(1.0, 0.5, -1.0, 0.0, 0.0, 0.0, **kw)
    # Gain 0.1 < threshold.
    assert not traffic.mobil_accepts(0.6, 0.5, 0.0, 0.0, 0.0, 0.0, **kw)
    # Unsafe: the new follower would brake 3 m/s².
    assert not traffic.mobil_accepts(2.0, 0.0, -3.0, 0.0, 0.0, 0.0, **kw)


def test_mobil_politeness_weighs_the_followers():
    # Own gain 0.5; new follower loses 1.0, old follower gains 0.2: with p = 0.5 the total is 0.1.
    args = (1.0, 0.5, -1.0, 0.0, 0.2, 0.0)
    assert traffic.mobil_accepts(*args, politeness=0.0, gain_threshold=0.2, safe_braking=2.0)
    assert not traffic.mobil_accepts(*args, politeness=0.5, gain_threshold=0.2, safe_braking=2.0)


def _links(s, present, lane, num_lanes=2):
    occupied = (lane[:, None] == jnp.arange(num_lanes)[None, :]) & present[:, None]
    order, rank = search.sort_by_position(s, present)
    return search.lane_links(order, rank, occupied)


def test_neighbours_finds_nearest_leader_and_follower_per_lane():
    s = jnp.array([0.0, 10.0, 30.0, 15.0])
    length = jnp.full((4,), 4.0)
    present = jnp.ones((4,), bool)
    lane = jnp.array([0, 0, 0, 1])
    nb = search.neighbours(_links(s, present, lane), s, length, lane)
    np.testing.assert_array_equal(nb.leader, [1, 2, -1, -1])
    np.testing.assert_array_equal(nb.follower, [-1, 0, 1, -1])
    np.testing.assert_allclose(nb.leader_gap[:2], [6.0, 16.0])
    np.testing.assert_allclose(nb.follower_gap[1:3], [6.0, 16.0])
    # Looking into the other lane: vehicle 3 (s = 15) leads 0 and 1 and follows nobody there.
    other = search.neighbours(_links(s, present, lane), s, length, jnp.array([1, 1, 1, 0]))
    np.testing.assert_array_equal(other.leader, [3, 3, -1, 2])
    np.testing.assert_array_equal(other.follower, [-1, -1, 3, 1])


def test_neighbours_ignore_absent_vehicles():
    s = jnp.array([0.0, 10.0, 20.0])
    length = jnp.full((3,), 4.0)
    present = jnp.array([True, False, True])
    lane = jnp.zeros((3,), jnp.int32)
    nb = search.neighbours(_links(s, present, lane), s, length, lane)
    assert int(nb.leader[0]) == 2 and int(nb.follower[2]) == 0


def test_neighbours_agree_with_a_brute_force_search():
    rng = np.random.default_rng(0)
    m, num_lanes = 30, 4
    s = jnp.asarray(rng.uniform(0, 200, m), jnp.float32)
    present = jnp.asarray(rng.uniform(size=m) < 0.8)
    lane = jnp.asarray(rng.integers(0, num_lanes, m), jnp.int32)
    query = jnp.asarray(rng.integers(0, num_lanes, m), jnp.int32)
    length = jnp.full((m,), 4.0)
    nb = search.neighbours(_links(s, present, lane, num_lanes), s, length, query)
    s_np, p_np, l_np = np.asarray(s), np.asarray(present), np.asarray(lane)
    for i in range(m):
        if not p_np[i]:
            continue  # absent vehicles are sorted last and have no neighbours of interest
        cand = [j for j in range(m) if j != i and p_np[j] and l_np[j] == int(query[i])]
        ahead = [j for j in cand if s_np[j] > s_np[i]]
        behind = [j for j in cand if s_np[j] < s_np[i]]
        lead = min(ahead, key=lambda j: s_np[j]) if ahead else -1
        foll = max(behind, key=lambda j: s_np[j]) if behind else -1
        assert int(nb.leader[i]) == lead and int(nb.follower[i]) == foll


def test_default_params_are_highway_env_idm_mobil():
    p = default_params()
    assert float(p.idm_accel_max) == 3.0 and float(p.idm_decel_comfort) == 5.0
    assert float(p.idm_time_headway) == 1.5 and float(p.idm_delta) == 4.0
    assert float(p.mobil_gain_threshold) == pytest.approx(0.2)
    assert float(p.mobil_safe_braking) == 2.0
