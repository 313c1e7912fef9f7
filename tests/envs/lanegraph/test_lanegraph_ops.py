"""Closed-form lane operations on a map bank: round trips, headings, jit/vmap over map ids."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.lanegraph import (
    LANE_ARC,
    LANE_STRAIGHT,
    build_bank,
    lane_heading,
    lane_pose,
    lane_project,
)

PAD_LANES = 331  # a size no other axis has, to spot per-env copies of the bank in the jaxpr
BATCH = (None, 0, 0, 0, 0)


@pytest.fixture(scope="module")
def bank():
    return build_bank("roundabout", num_maps=3, seed=1, pad_lanes=PAD_LANES)


@pytest.fixture(scope="module")
def ops():
    pose = jax.jit(jax.vmap(lane_pose, in_axes=BATCH))
    project = jax.jit(jax.vmap(lane_project, in_axes=(None, 0, 0, 0)))
    heading = jax.jit(jax.vmap(lane_heading, in_axes=(None, 0, 0, 0)))
    return pose, project, heading


def random_points(bank, n: int, beyond_m: float, seed: int = 0):
    """Random (map, lane, s, d): s up to ``beyond_m`` past either lane end, |d| ≤ w/2."""
    rng = np.random.default_rng(seed)
    maps = rng.integers(0, bank.num_maps, n)
    lanes = (rng.random(n) * np.asarray(bank.num_lanes)[maps]).astype(np.int32)
    length = np.asarray(bank.lane_len)[maps, lanes]
    width = np.asarray(bank.lane_width)[maps, lanes]
    s = rng.uniform(-beyond_m, length + beyond_m)
    d = rng.uniform(-0.5, 0.5, n) * width
    return [jnp.asarray(x) for x in (maps.astype(np.int32), lanes, s.astype(np.float32))] + [
        jnp.asarray(d.astype(np.float32))
    ]


def test_world_to_lane_to_world_round_trips_on_straights_and_arcs_of_both_signs(bank, ops):
    pose, project, _ = ops
    maps, lanes, s, d = random_points(bank, 3000, beyond_m=3.0)
    kind = np.asarray(bank.lane_kind)[maps, lanes]
    delta = np.asarray(bank.lane_geom)[maps, lanes, 4]
    for group in (
        kind == LANE_STRAIGHT,
        (kind == LANE_ARC) & (delta > 0),
        (kind == LANE_ARC) & (delta < 0),
    ):
        assert group.sum() > 200
    xy, _ = pose(bank, maps, lanes, s, d)
    s2, d2 = project(bank, maps, lanes, xy)
    xy2, _ = pose(bank, maps, lanes, s2, d2)
    assert float(jnp.max(jnp.linalg.norm(xy2 - xy, axis=-1))) < 1e-4
    np.testing.assert_allclose(s2, s, atol=1e-3)
    np.testing.assert_allclose(d2, d, atol=1e-3)


def test_projection_is_continuous_just_past_arc_ends(bank, ops):
    pose, project, _ = ops
    arcs = np.argwhere(np.asarray(bank.lane_kind) == LANE_ARC)[:50]
    maps, lanes = jnp.asarray(arcs[:, 0]), jnp.asarray(arcs[:, 1])
    length = bank.lane_len[maps, lanes]
    for s in (-5.0 * jnp.ones_like(length), length + 5.0):
        xy, _ = pose(bank, maps, lanes, s, jnp.zeros_like(s))
        s2, d2 = project(bank, maps, lanes, xy)
        np.testing.assert_allclose(s2, s, atol=1e-3)
        np.testing.assert_allclose(d2, 0.0, atol=1e-3)


def test_lane_heading_is_the_direction_of_lane_pose(bank, ops):
    pose, _, heading = ops
    maps, lanes, s, _ = random_points(bank, 2000, beyond_m=1.0, seed=1)
    zero = jnp.zeros_like(s)
    h = 0.5  # a central chord of a circle or a line is parallel to the tangent at its middle
    ahead, _ = pose(bank, maps, lanes, s + h, zero)
    behind, _ = pose(bank, maps, lanes, s - h, zero)
    chord = ahead - behind
    fd = jnp.arctan2(chord[:, 1], chord[:, 0])
    got = heading(bank, maps, lanes, s)
    _, pose_heading = pose(bank, maps, lanes, s, zero)
    err = jnp.abs(jnp.remainder(got - fd + jnp.pi, 2 * jnp.pi) - jnp.pi)
    assert float(err.max()) < 1e-4
    np.testing.assert_allclose(pose_heading, got, atol=1e-6)
    assert float(jnp.abs(got).max()) <= np.pi + 1e-6  # wrapped (float32 π is a bit above π)


def test_vmapped_lane_ops_over_mixed_map_ids_equal_one_by_one_calls(bank, ops):
    pose, project, heading = ops
    maps, lanes, s, d = random_points(bank, 6, beyond_m=1.0, seed=2)
    assert len(set(np.asarray(maps).tolist())) > 1
    batched = pose(bank, maps, lanes, s, d)
    one_pose = jax.jit(lane_pose)
    one_project = jax.jit(lane_project)
    singles = [one_pose(bank, maps[i], lanes[i], s[i], d[i]) for i in range(6)]
    chex.assert_trees_all_close(batched, jax.tree.map(lambda *x: jnp.stack(x), *singles), atol=1e-6)
    sd = project(bank, maps, lanes, batched[0])
    singles = [one_project(bank, maps[i], lanes[i], batched[0][i]) for i in range(6)]
    chex.assert_trees_all_close(sd, jax.tree.map(lambda *x: jnp.stack(x), *singles), atol=1e-5)
    chex.assert_shape(heading(bank, maps, lanes, s), (6,))


def test_vmapped_lane_pose_gathers_rows_without_copying_the_bank_per_env(bank):
    fn = jax.vmap(lane_pose, in_axes=BATCH)
    maps, lanes, s, d = random_points(bank, 7, beyond_m=0.0)
    jaxpr = jax.make_jaxpr(fn)(bank, maps, lanes, s, d).jaxpr
    shapes = [v.aval.shape for eqn in jaxpr.eqns for v in eqn.outvars]
    assert shapes and not any(PAD_LANES in shape for shape in shapes)
