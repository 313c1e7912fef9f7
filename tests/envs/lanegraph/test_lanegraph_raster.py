"""BEV road layers of lane-graph maps: gather vs closed form, rotation, route fill, dashes, vmap."""

from __future__ import annotations

import math

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from envs.lanegraph import LANE_STRAIGHT, LINE_BROKEN, BankConfig, generate_maps, pack_bank
from envs.lanegraph import raster as lr
from envs.lanegraph.geometry import pose_xp
from envs.lanegraph.render import ROUTE, render_map_rgb, road_rgb

SIZE = 200
MPP = 0.5
IN_AXES = (None, 0, 0, 0)


def _setup(scenario: str):
    config = BankConfig(scenario=scenario, num_maps=3, seed=0)
    maps = generate_maps(config)
    bank = pack_bank(maps, config)
    return maps, bank, lr.render_road_images(bank)


@pytest.fixture(scope="module", params=["roundabout", "intersection"])
def scene(request):
    return _setup(request.param)


@pytest.fixture(scope="module")
def roundabout():
    return _setup("roundabout")


def lane_poses(bank, n: int, seed: int):
    """Random (map ids, ego xy, headings): lane midpoints, headings uniform."""
    rng = np.random.default_rng(seed)
    maps = rng.integers(0, bank.num_maps, n)
    xy = []
    for m in maps:
        lane = rng.integers(0, int(bank.num_lanes[m]))
        p, _ = pose_xp(
            np,
            np.asarray(bank.lane_kind[m, lane]),
            np.asarray(bank.lane_geom[m, lane], np.float64),
            0.5 * float(bank.lane_len[m, lane]),
            0.0,
        )
        xy.append(p)
    heading = rng.uniform(-math.pi, math.pi, n)
    return (
        jnp.asarray(maps, jnp.int32),
        jnp.asarray(np.array(xy), jnp.float32),
        jnp.asarray(heading, jnp.float32),
    )


def on_edge(reference: np.ndarray) -> np.ndarray:
    """(..., S, S) bool: a pixel of the 3×3 neighbourhood has another value in ``reference``."""
    pad = [(0, 0)] * (reference.ndim - 2) + [(1, 1), (1, 1)]
    r = np.pad(reference, pad, mode="edge")
    c = r[..., 1:-1, 1:-1]
    size = reference.shape[-1]
    edge = np.zeros(c.shape, bool)
    for dr in range(3):
        for dc in range(3):
            edge |= r[..., dr : dr + size, dc : dc + size] != c
    return edge


def test_gather_matches_analytic(scene):
    _, bank, images = scene
    ids, xy, heading = lane_poses(bank, 6, seed=1)
    gather = np.asarray(
        jax.jit(jax.vmap(lr.road_layers, in_axes=IN_AXES))(images, ids, xy, heading)
    )
    exact = np.asarray(
        jax.jit(jax.vmap(lr.road_layers_analytic, in_axes=IN_AXES))(bank, ids, xy, heading)
    )
    assert gather.shape == exact.shape == (6, SIZE, SIZE, lr.NUM_LAYERS)
    assert gather.dtype == exact.dtype == np.uint8
    assert set(np.unique(exact[..., lr.LAYER_LINE])) <= {0, lr.LANE_LINE}
    assert (exact[..., lr.LAYER_ROUTE] > 0).any() and (exact[..., lr.LAYER_LINE] > 0).any()
    assert (gather == exact).all(axis=-1).mean() >= 0.995
    for k in range(lr.NUM_LAYERS):
        differ = gather[..., k] != exact[..., k]
        assert differ.mean() < 0.003, k
        assert on_edge(exact[..., k])[differ].all(), f"layer {k} differs off an edge"
    # Nearest-pixel lines: coarser line edges, still only on edges.
    nearest = np.asarray(
        jax.jit(jax.vmap(lambda *a: lr.road_layers(*a, line_mode="nearest"), in_axes=IN_AXES))(
            images, ids, xy, heading
        )
    )
    differ = nearest[..., lr.LAYER_LINE] != exact[..., lr.LAYER_LINE]
    assert differ.mean() < 0.02
    assert on_edge(exact[..., lr.LAYER_LINE])[differ].all()


def test_rotation(roundabout):
    _, bank, images = roundabout
    ids, xy, heading = lane_poses(bank, 3, seed=2)
    crop = jax.jit(jax.vmap(lr.road_layers, in_axes=IN_AXES))
    before = np.asarray(crop(images, ids, xy, heading))
    after = np.asarray(crop(images, ids, xy, heading + jnp.float32(0.5 * math.pi)))
    # Turning the ego 90° left turns the scene 90° clockwise in the image.
    rotated = np.rot90(before, k=-1, axes=(1, 2))
    assert (after == rotated).all(axis=-1).mean() >= 0.99


def test_route_fill_only_on_route_roads(scene):
    maps, bank, images = scene
    field = np.asarray(images.field)
    origin = np.asarray(images.origin, np.float64)
    res = images.resolution
    unused_exit_seen = False
    for i, m in enumerate(maps):
        lanes = lr.map_lanes(bank, i)

        def bits_at(points, i=i):
            idx = np.floor((points - origin[i]) / res).astype(np.int64)
            return field[i, idx[:, 1], idx[:, 0]]

        def inside_any(points, which, lanes=lanes):
            hit = np.zeros(len(points), bool)
            for j in np.flatnonzero(which):
                inside, _ = lr.lane_marks_xp(np, *[lanes[k][j] for k in lr.LANE_ARGS], points)
                hit |= inside
            return hit

        # Every lane's midpoint is road; route iff it lies in a lane of an ego-route road.
        mid, _ = pose_xp(np, m.lane_kind, m.lane_geom, 0.5 * m.lane_len, 0.0 * m.lane_len)
        bits = bits_at(mid)
        assert (bits & lr.ROAD_BIT).all()
        on_route = np.isin(m.lane_road, m.ego_route)
        assert (bits[on_route] & lr.ROUTE_BIT).all()
        centre = origin[i] + (np.floor((mid - origin[i]) / res) + 0.5) * res  # their pixel centres
        expect = inside_any(centre, lanes["on_route"])
        assert ((bits & lr.ROUTE_BIT) != 0).tolist() == expect.tolist()
        unused_exit_seen |= bool((~expect & ~on_route).any())

        # Random pixel centres: the route bit is exactly "inside some route lane".
        rng = np.random.default_rng(i)
        h, w = np.asarray(images.extent_px[i])
        pix = np.stack([rng.integers(0, w, 20000), rng.integers(0, h, 20000)], axis=-1)
        points = origin[i] + (pix + 0.5) * res
        got = (field[i, pix[:, 1], pix[:, 0]] & lr.ROUTE_BIT) != 0
        assert got.tolist() == inside_any(points, lanes["on_route"]).tolist()

        # Roundabout islands: one lane width left of every ring lane 0 is neither road nor route.
        ring = [r for r, t in enumerate(m.road_tags) if t[:1] in "CR" and t[1:].isdigit()]
        if m.scenario == "roundabout":
            assert ring
        for r in ring:
            lane = m.road_lanes[r, 0]
            s = np.linspace(0.0, m.lane_len[lane], 9)[1:-1]
            p, _ = pose_xp(np, m.lane_kind[lane], m.lane_geom[lane], s, m.lane_width[lane] + 0 * s)
            assert (bits_at(p) & (lr.ROAD_BIT | lr.ROUTE_BIT) == 0).all()
    assert unused_exit_seen


def test_broken_line_duty_cycle(roundabout):
    maps, bank, images = roundabout
    field = np.asarray(images.field)
    origin = np.asarray(images.origin, np.float64)
    m = maps[0]
    lanes = np.flatnonzero(
        (m.lane_kind == LANE_STRAIGHT) & (m.lane_lines[:, 0] == LINE_BROKEN) & (m.lane_len > 40)
    )
    assert lanes.size
    lane = lanes[np.argmax(m.lane_len[lanes])]
    length = m.lane_len[lane]
    s = np.arange(0.05, length - 0.05, 0.05)
    p, _ = pose_xp(np, m.lane_kind[lane], m.lane_geom[lane], s, 0.5 * m.lane_width[lane] + 0 * s)
    idx = np.floor((p - origin[0]) / images.resolution).astype(np.int64)
    painted = (field[0, idx[:, 1], idx[:, 0]] & lr.LINE_BIT) != 0
    phase = np.mod(s, lr.DASH_PERIOD_M)
    full = s < lr.DASH_PERIOD_M * np.floor(length / lr.DASH_PERIOD_M)
    assert abs(painted[full].mean() - lr.DASH_ON_M / lr.DASH_PERIOD_M) < 0.02
    clear = (np.abs(phase - lr.DASH_ON_M) > 0.3) & (phase > 0.3) & (phase < lr.DASH_PERIOD_M - 0.3)
    assert (painted[clear] == (phase[clear] < lr.DASH_ON_M)).all()


def test_vmap_mixed_maps_equal_one_by_one(roundabout):
    _, bank, images = roundabout
    ids, xy, heading = lane_poses(bank, 4, seed=3)
    ids = jnp.asarray([0, 2, 1, 0], jnp.int32)
    batched = np.asarray(
        jax.jit(jax.vmap(lr.road_layers, in_axes=IN_AXES))(images, ids, xy, heading)
    )
    single = jax.jit(lr.road_layers)
    for b in range(4):
        np.testing.assert_array_equal(
            batched[b], np.asarray(single(images, ids[b], xy[b], heading[b]))
        )
    channel = np.asarray(jax.vmap(lr.road_channel, in_axes=IN_AXES)(images, ids, xy, heading))
    np.testing.assert_array_equal(channel, np.asarray(lr.road_channel_from_layers(batched)))
    assert set(np.unique(channel)) <= {0, lr.LANE_LINE, lr.ROUTE_FILL}


def _avals(jaxpr):
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            yield v.aval
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from _avals(sub)


def test_no_per_env_image_copy(roundabout):
    _, bank, images = roundabout
    batch = 5  # not the bank's 3 maps, so a per-env copy has another size than the shared image
    ids, xy, heading = lane_poses(bank, batch, seed=4)
    h, w = images.shape_px
    shared = images.num_maps * h * w
    for fn in (lr.road_layers, lr.road_channel):
        jaxpr = jax.make_jaxpr(jax.vmap(fn, in_axes=IN_AXES))(images, ids, xy, heading)
        for aval in _avals(jaxpr.jaxpr):
            size = math.prod(getattr(aval, "shape", ()))
            # Only the shared images themselves (flattened for the gather) are image-sized.
            assert size < h * w or size == shared, aval


def test_memory_and_rgb(roundabout):
    _, bank, images = roundabout
    h, w = images.shape_px
    assert images.field.dtype == images.line_dist.dtype == jnp.uint8
    assert images.bytes_per_map == 2 * h * w
    rgb = render_map_rgb(bank, 0, resolution_m_per_px=1.0)
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[-1] == 3
    assert (rgb == np.asarray(ROUTE, np.uint8)).all(-1).any()
    ids, xy, heading = lane_poses(bank, 2, seed=5)
    frame = jax.vmap(road_rgb, in_axes=IN_AXES)(images, ids, xy, heading)
    assert frame.shape == (2, SIZE, SIZE, 3) and frame.dtype == jnp.uint8
