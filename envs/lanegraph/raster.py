"""Static road layers of the bird's-eye view (BEV) for lane-graph maps.

The road layers of a lane-graph map are drawn once per map on the host (``render_road_images``:
a world image at ``resolution`` m/px covering the map plus a margin) and cropped per observation
by a rotated nearest-pixel gather (``road_layers``). ``road_layers_analytic`` evaluates the same
layers in closed form at the output pixel centres, as the reference for the gather.

**Layers.** Three layers, in this order, with the uint8 levels of the highway raster
(``envs.raster``):

    ``LAYER_ROAD`` (0)   drivable road: ``ROUTE_FILL`` inside any lane of any road, else 0.
    ``LAYER_LINE`` (1)   lane lines: ``LANE_LINE`` on a painted line, else 0.
    ``LAYER_ROUTE`` (2)  route fill: ``ROUTE_FILL`` inside any lane of an ``ego_route`` road.

``road_channel`` composes BEV channel 0 from them as the highway does: ``LANE_LINE`` on lines,
drawn on top of ``ROUTE_FILL`` on route roads, 0 elsewhere (off-route road included).

**Drawing rules (per lane, in its (s, d) coordinates).** A point is inside a lane when
0 ≤ s < length and −w/2 ≤ d < w/2. Every lane draws its left line and the last lane of a road
(index n − 1) also its right line; a line is the band −``LINE_WIDTH_M``/2 ≤ d ∓ w/2 <
``LINE_WIDTH_M``/2 over 0 ≤ s < length. ``LINE_NONE`` sides are not drawn, continuous and side
(curb) lines are solid, broken lines are kept where ``s mod DASH_PERIOD_M < DASH_ON_M`` (3-m dashes
every 5 m along the lane's own arc length). Oncoming and unused roads get lines and road, but no
route fill. The same function (``lane_marks_xp``) draws the host image (NumPy, float64 for
``RoadMap`` input) and the analytic renderer (JAX, float32).

**World image.** ``RoadImages.field[m, iy, ix]`` packs the three layers as bits (``ROAD_BIT``,
``LINE_BIT``, ``ROUTE_BIT``) of one uint8 per pixel. Pixel (iy, ix) of map m has its centre at
``origin[m] + ((ix + 0.5)·res, (iy + 0.5)·res)`` in world m (rows run along +y). Maps are padded
to one static (H, W); pixels outside a map's own extent are 0.

**Crop.** Output pixel (r, c) has its centre at forward ``(S/2 − r − 0.5)·mpp`` and left
``(S/2 − c − 0.5)·mpp`` in the ego frame, as in ``envs.raster.road_masks`` (ego heading up, the
ego's left on the image left). It takes the world pixel that contains its centre (nearest
neighbour: the highway raster is binary, sampled at pixel centres, so nearest keeps that look;
MetaDrive's box-filtered grey edges are not reproduced). Pixels beyond the world image are 0.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from envs.lanegraph.bank import MapBank
from envs.lanegraph.geometry import LINE_NONE
from envs.lanegraph.road_images import (  # noqa: F401  (re-exported)
    DASH_ON_M,
    DASH_PERIOD_M,
    DEFAULT_MARGIN_M,
    DEFAULT_RESOLUTION_M_PER_PX,
    LANE_ARGS,
    LAYER_BITS,
    LAYER_LEVELS,
    LAYER_LINE,
    LAYER_ROAD,
    LAYER_ROUTE,
    LINE_BIT,
    LINE_DIST_RANGE_M,
    LINE_DIST_STEP_M,
    LINE_MODES,
    NUM_LAYERS,
    PAINT_BIT,
    ROAD_BIT,
    ROUTE_BIT,
    RoadImages,
    lane_marks_xp,
    lane_sides_xp,
    map_extent,
    map_lanes,
    rasterize_lanes,
    render_road_images,
)
from envs.raster import LANE_LINE, LINE_WIDTH_M, ROUTE_FILL, pixel_offsets_m


def _pixel_world_xy(
    ego_xy: jax.Array, ego_heading: jax.Array, size_px: int, meters_per_px: float
) -> tuple[jax.Array, jax.Array]:
    """World x and y (S, S) in m of the output pixel centres (``envs.raster`` pixel mapping)."""
    offsets = jnp.asarray(pixel_offsets_m(size_px, meters_per_px))
    fwd = offsets[:, None]
    left = offsets[None, :]
    c, s = jnp.cos(ego_heading), jnp.sin(ego_heading)
    x = ego_xy[0] + fwd * c - left * s
    y = ego_xy[1] + fwd * s + left * c
    return x, y


def bits_to_layers(bits: jax.Array) -> jax.Array:
    """Decode packed bits (...) uint8 into layers (..., ``NUM_LAYERS``) uint8 at their levels."""
    # A table lookup (one gather with 3-byte slices) writes channel-last directly; elementwise
    # decoding plus a transpose lets XLA fuse and repeat the whole crop per layer (5-7x slower
    # on CPU).
    return jnp.asarray(_LAYER_TABLE)[bits & jnp.uint8(ROAD_BIT | LINE_BIT | ROUTE_BIT)]


_LAYER_TABLE = np.array(
    [
        [level if code & bit else 0 for bit, level in zip(LAYER_BITS, LAYER_LEVELS, strict=True)]
        for code in range(8)
    ],
    np.uint8,
)  # (8, NUM_LAYERS): packed bits -> layer levels


def _check_line_mode(line_mode: str) -> None:
    if line_mode not in LINE_MODES:
        raise ValueError(f"line_mode must be one of {LINE_MODES}, got {line_mode!r}.")


def road_bits(
    images: RoadImages,
    map_id: jax.typing.ArrayLike,
    ego_xy: jax.Array,
    ego_heading: jax.Array,
    size_px: int = 200,
    meters_per_px: float = 0.5,
    line_mode: str = "distance",
) -> jax.Array:
    """Packed layer bits (S, S) uint8 (``ROAD_BIT | LINE_BIT | ROUTE_BIT``) of the crop.

    Road and route take the world pixel containing each output pixel centre (nearest). Lines:
    ``line_mode="distance"`` thresholds the bilinearly interpolated ``line_dist`` at half the
    line width where the nearest pixel has ``PAINT_BIT`` (sub-pixel line edges across the line,
    nearest-pixel dash ends); ``"nearest"`` takes the nearest pixel's ``LINE_BIT``.
    """
    _check_line_mode(line_mode)
    num_maps, h, w = images.field.shape
    x, y = _pixel_world_xy(ego_xy, ego_heading, size_px, meters_per_px)
    origin = images.origin[map_id]
    u = (x - origin[0]) / images.resolution  # continuous pixel coordinates, centres at i + 0.5
    v = (y - origin[1]) / images.resolution
    base = jnp.asarray(map_id, jnp.int32) * (h * w)

    def flat(iy, ix):
        return base + jnp.clip(iy, 0, h - 1) * w + jnp.clip(ix, 0, w - 1)

    # Flat gathers from the shared images: index by map_id, never slice a per-env copy.
    ix = jnp.floor(u).astype(jnp.int32)
    iy = jnp.floor(v).astype(jnp.int32)
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    bits = jnp.where(inside, images.field.reshape(-1)[flat(iy, ix)], jnp.uint8(0))
    if line_mode == "nearest":
        return bits & jnp.uint8(ROAD_BIT | LINE_BIT | ROUTE_BIT)

    u0, v0 = u - 0.5, v - 0.5
    jx = jnp.floor(u0)
    jy = jnp.floor(v0)
    fx, fy = u0 - jx, v0 - jy
    jx, jy = jx.astype(jnp.int32), jy.astype(jnp.int32)
    dist = images.line_dist.reshape(-1)
    q = lambda dy, dx: dist[flat(jy + dy, jx + dx)].astype(jnp.float32)
    top = q(0, 0) * (1.0 - fx) + q(0, 1) * fx
    bottom = q(1, 0) * (1.0 - fx) + q(1, 1) * fx
    d_m = (top * (1.0 - fy) + bottom * fy) * LINE_DIST_STEP_M
    line = ((bits & PAINT_BIT) != 0) & (d_m < 0.5 * LINE_WIDTH_M)
    fill = bits & jnp.uint8(ROAD_BIT | ROUTE_BIT)
    return fill | jnp.where(line, jnp.uint8(LINE_BIT), jnp.uint8(0))


def road_layers(
    images: RoadImages,
    map_id: jax.typing.ArrayLike,
    ego_xy: jax.Array,
    ego_heading: jax.Array,
    size_px: int = 200,
    meters_per_px: float = 0.5,
    line_mode: str = "distance",
) -> jax.Array:
    """Ego-centred, heading-up crop of the road layers by a rotated gather.

    Jittable and vmappable (``in_axes=(None, 0, 0, 0)`` for per-env maps); reads
    ``images.field`` and ``images.line_dist`` by index only.

    Args:
        images: ``render_road_images`` output.
        map_id: () int, the map.
        ego_xy: (2,) ego centre in world m.
        ego_heading: () ego heading in rad.
        size_px: output side S (static).
        meters_per_px: output resolution in m/px (static).
        line_mode: "distance" (default) or "nearest" lines (``road_bits``; static).

    Returns:
        (S, S, ``NUM_LAYERS``) uint8: road, lines, route at their levels (module doc).
    """
    bits = road_bits(images, map_id, ego_xy, ego_heading, size_px, meters_per_px, line_mode)
    return bits_to_layers(bits)


def road_channel_from_layers(layers: jax.Array) -> jax.Array:
    """BEV channel 0 (..., S, S) uint8: ``LANE_LINE`` on lines over ``ROUTE_FILL`` route fill."""
    return jnp.where(
        layers[..., LAYER_LINE] != 0, layers[..., LAYER_LINE], layers[..., LAYER_ROUTE]
    )


def road_channel(
    images: RoadImages,
    map_id: jax.typing.ArrayLike,
    ego_xy: jax.Array,
    ego_heading: jax.Array,
    size_px: int = 200,
    meters_per_px: float = 0.5,
    line_mode: str = "distance",
) -> jax.Array:
    """BEV channel 0 (S, S) uint8 of a lane-graph map, as ``envs.raster.road_layer`` for the
    highway: ``LANE_LINE`` on lines, ``ROUTE_FILL`` on route roads, 0 elsewhere (arguments as
    ``road_layers``)."""
    bits = road_bits(images, map_id, ego_xy, ego_heading, size_px, meters_per_px, line_mode)
    level = jnp.where((bits & ROUTE_BIT) != 0, jnp.uint8(ROUTE_FILL), jnp.uint8(0))
    return jnp.where((bits & LINE_BIT) != 0, jnp.uint8(LANE_LINE), level)


def road_layers_analytic(
    bank: MapBank,
    map_id: jax.typing.ArrayLike,
    ego_xy: jax.Array,
    ego_heading: jax.Array,
    size_px: int = 200,
    meters_per_px: float = 0.5,
) -> jax.Array:
    """The ``road_layers`` crop computed in closed form at the output pixel centres.

    Loops over the bank's ``L`` padded lanes (``lax.fori_loop``), projecting all S² pixel
    centres onto each: O(L·S²), for tests and small banks.

    Args:
        bank: the ``MapBank`` the images were rendered from.
        map_id: () int, the map.
        ego_xy: (2,) ego centre in world m.
        ego_heading: () ego heading in rad.
        size_px: output side S (static).
        meters_per_px: output resolution in m/px (static).

    Returns:
        (S, S, ``NUM_LAYERS``) uint8, as ``road_layers``.
    """
    x, y = _pixel_world_xy(ego_xy, ego_heading, size_px, meters_per_px)
    xy = jnp.stack([x, y], axis=-1)
    route = bank.ego_route[map_id]
    route = jnp.where(jnp.arange(route.shape[0]) < bank.ego_route_num[map_id], route, -2)

    def body(j, bits):
        road = bank.lane_road[map_id, j]
        lines = bank.lane_lines[map_id, j].astype(jnp.int32)
        draw_right = bank.lane_idx[map_id, j] == bank.road_n[map_id, road] - 1
        inside, line = lane_marks_xp(
            jnp,
            bank.lane_kind[map_id, j],
            bank.lane_geom[map_id, j],
            bank.lane_len[map_id, j],
            bank.lane_width[map_id, j],
            lines[0],
            lines[1],
            draw_right,
            xy,
        )
        on_route = jnp.any(route == road)
        new = (
            jnp.where(inside, ROAD_BIT, 0)
            | jnp.where(line != LINE_NONE, LINE_BIT, 0)
            | jnp.where(inside & on_route, ROUTE_BIT, 0)
        )
        return bits | new.astype(jnp.uint8)

    bits = lax.fori_loop(0, bank.lane_kind.shape[1], body, jnp.zeros((size_px, size_px), jnp.uint8))
    return bits_to_layers(bits)


def world_window_m(size_px: int, meters_per_px: float) -> float:
    """Half the diagonal in m of an S-pixel window: the margin that keeps crops in the image."""
    return 0.5 * math.sqrt(2.0) * size_px * meters_per_px
