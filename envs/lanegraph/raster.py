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
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from envs.lanegraph.bank import MapBank
from envs.lanegraph.geometry import LANE_PAD, LINE_BROKEN, LINE_NONE, pose_xp, project_xp
from envs.lanegraph.network import RoadMap
from envs.raster import LANE_LINE, LINE_WIDTH_M, ROUTE_FILL, pixel_offsets_m

DASH_ON_M = 3.0  # m, painted length of a broken line (MetaDrive's STRIPE_LENGTH)
DASH_PERIOD_M = 5.0  # m, distance between dash starts (MetaDrive's 3 on + 2 off)

LAYER_ROAD, LAYER_LINE, LAYER_ROUTE = 0, 1, 2
NUM_LAYERS = 3
ROAD_BIT, LINE_BIT, ROUTE_BIT, PAINT_BIT = 1, 2, 4, 8
LAYER_BITS = (ROAD_BIT, LINE_BIT, ROUTE_BIT)
LAYER_LEVELS = (ROUTE_FILL, LANE_LINE, ROUTE_FILL)

DEFAULT_RESOLUTION_M_PER_PX = 0.25
DEFAULT_MARGIN_M = 71.0  # half the diagonal of a 100-m window, so crops near the map stay inside
_BBOX_SAMPLES = 33  # points per lane side when bounding a lane
LINE_DIST_STEP_M = 1.0 / 128.0  # m per unit of ``RoadImages.line_dist`` (range 0 to ~2 m)
LINE_DIST_RANGE_M = 2.0  # m, lines farther than this are not recorded in ``line_dist``
LINE_MODES = ("distance", "nearest")


@struct.dataclass
class RoadImages:
    """Pre-rendered road layers of ``M`` maps, stacked and padded to one (H, W).

    Attributes:
        field: (M, H, W) uint8, the layers as bits (``ROAD_BIT | LINE_BIT | ROUTE_BIT``) and
            ``PAINT_BIT`` (the nearest line is painted at that s: solid or on a dash).
        line_dist: (M, H, W) uint8, distance from the pixel centre to the nearest drawn line's
            centre in units of ``LINE_DIST_STEP_M`` (255: 2 m or more).
        origin: (M, 2) float32, world (x, y) in m of each image's lower-left corner.
        extent_px: (M, 2) int32, (H_m, W_m) pixels each map's own image needs (≤ (H, W)).
        resolution: m/px of the world images (static).
    """

    field: jax.Array
    line_dist: jax.Array
    origin: jax.Array
    extent_px: jax.Array
    resolution: float = struct.field(pytree_node=False)

    @property
    def num_maps(self) -> int:
        return int(self.field.shape[0])

    @property
    def shape_px(self) -> tuple[int, int]:
        """(H, W) of the padded world images."""
        return int(self.field.shape[1]), int(self.field.shape[2])

    @property
    def bytes_per_map(self) -> int:
        """Bytes of one map's padded images (``field`` and ``line_dist``, 2 bytes per pixel)."""
        return int(self.field[0].nbytes + self.line_dist[0].nbytes)

    @property
    def nbytes(self) -> int:
        """Total bytes of the arrays."""
        return sum(int(x.nbytes) for x in jax.tree_util.tree_leaves(self))


# --------------------------------------------------------------------------------------------
# Per-lane marks, NumPy or JAX.


def lane_sides_xp(
    xp: Any,
    kind: Any,
    geom: Any,
    length: Any,
    width: Any,
    left_type: Any,
    right_type: Any,
    draw_right: Any,
    xy: Any,
) -> tuple[Any, Any, list[tuple[Any, Any, Any]]]:
    """Lane coordinates of points and, per drawn side, where that line is painted along s.

    Args:
        xp: ``numpy`` or ``jax.numpy``.
        kind: () lane kind (``LANE_PAD`` marks nothing).
        geom: (6,) lane row.
        length: () lane length in m.
        width: () lane width in m.
        left_type, right_type: () line types of the lane's left and right side.
        draw_right: () bool, whether the right side is drawn (the last lane of its road).
        xy: (..., 2) world points in m.

    Returns:
        ``(s, d, sides)``: s and d (...) in m, and for the left then the right side a tuple
        ``(offset, painted, line_type)``: offset (...) m from the line's centre (d ∓ w/2),
        painted (...) bool (drawn, 0 ≤ s < length, on a dash for broken lines), line_type ().
    """
    s, d = project_xp(xp, kind, geom, xy)
    along = (kind != LANE_PAD) & (s >= 0.0) & (s < length)
    on_dash = xp.mod(s, DASH_PERIOD_M) < DASH_ON_M
    half = 0.5 * width
    sides = []
    for offset, line_type, drawn in (
        (d - half, left_type, True),
        (d + half, right_type, draw_right),
    ):
        keep = drawn & (line_type != LINE_NONE) & ((line_type != LINE_BROKEN) | on_dash)
        sides.append((offset, along & keep, line_type))
    return s, d, sides


def lane_marks_xp(
    xp: Any,
    kind: Any,
    geom: Any,
    length: Any,
    width: Any,
    left_type: Any,
    right_type: Any,
    draw_right: Any,
    xy: Any,
    line_width_m: float = LINE_WIDTH_M,
) -> tuple[Any, Any]:
    """Whether points lie inside one lane and on its drawn lines (arguments as ``lane_sides_xp``).

    Args:
        line_width_m: painted line width in m.

    Returns:
        ``(inside, line)``: (...) bool and (...) int line type (``LINE_NONE`` where no line).
    """
    s, d, sides = lane_sides_xp(
        xp, kind, geom, length, width, left_type, right_type, draw_right, xy
    )
    half = 0.5 * width
    inside = (kind != LANE_PAD) & (s >= 0.0) & (s < length) & (d >= -half) & (d < half)
    hw = 0.5 * line_width_m
    line = LINE_NONE
    for offset, painted, line_type in reversed(sides):  # the left side wins where both hit
        on = painted & (offset >= -hw) & (offset < hw)
        line = xp.where(on, line_type, line)
    return inside, line


# --------------------------------------------------------------------------------------------
# Host side: world images.


def _map_lanes(source: MapBank | Sequence[RoadMap], i: int) -> dict[str, np.ndarray]:
    """Map ``i``'s valid lanes as float64/int NumPy arrays, plus per-lane draw flags."""
    if isinstance(source, MapBank):
        n = int(source.num_lanes[i])
        get = lambda name: np.asarray(getattr(source, name)[i])[:n]
        road_n = np.asarray(source.road_n[i])
        route = np.asarray(source.ego_route[i])[: int(source.ego_route_num[i])]
    else:
        m = source[i]
        get = lambda name: np.asarray(getattr(m, name))
        road_n = np.asarray(m.road_n)
        route = np.asarray(m.ego_route)
    lane_road, lane_idx = get("lane_road"), get("lane_idx")
    lines = get("lane_lines").astype(np.int64)
    return dict(
        kind=get("lane_kind").astype(np.int64),
        geom=get("lane_geom").astype(np.float64),
        length=get("lane_len").astype(np.float64),
        width=get("lane_width").astype(np.float64),
        left_type=lines[:, 0],
        right_type=lines[:, 1],
        draw_right=lane_idx == road_n[lane_road] - 1,
        on_route=np.isin(lane_road, route),
    )


def _num_maps(source: MapBank | Sequence[RoadMap]) -> int:
    return source.num_maps if isinstance(source, MapBank) else len(source)


def _lane_boxes(lanes: dict[str, np.ndarray], pad_m: float) -> np.ndarray:
    """(L, 4) world bounding boxes (x0, y0, x1, y1) in m of each lane widened by ``pad_m``."""
    t = np.linspace(0.0, 1.0, _BBOX_SAMPLES)
    s = lanes["length"][:, None] * t[None, :]
    pts = []
    for sign in (-1.0, 1.0):
        d = np.broadcast_to(sign * (0.5 * lanes["width"][:, None] + pad_m), s.shape)
        xy, _ = pose_xp(np, lanes["kind"][:, None], lanes["geom"][:, None, :], s, d)
        pts.append(xy)
    pts = np.concatenate(pts, axis=1)  # (L, 2 * samples, 2)
    # Chords of an arc between samples stay within r(1 - cos(dphi/2)) of it; one extra metre
    # covers every arc of these maps (radius < 100 m, sweep ≤ 90°).
    return np.concatenate([pts.min(axis=1) - 1.0, pts.max(axis=1) + 1.0], axis=-1)


def rasterize_lanes(
    lanes: dict[str, np.ndarray],
    origin: np.ndarray,
    shape_px: tuple[int, int],
    resolution: float,
    line_width_m: float = LINE_WIDTH_M,
) -> dict[str, np.ndarray]:
    """Draw one map's lanes on a world grid (host, NumPy, vectorised over each lane's pixels).

    Args:
        lanes: ``_map_lanes`` arrays of one map.
        origin: (2,) world (x, y) in m of the grid's lower-left corner.
        shape_px: (H, W) grid size.
        resolution: m/px.
        line_width_m: painted line width in m.

    Returns:
        (H, W) arrays at the pixel centres: ``road`` and ``route`` bool; ``line`` uint8 line type
        (the highest type code where several overlap, ``LINE_NONE`` = no line); ``line_dist``
        float32 lateral distance in m to the nearest drawn line's centre over 0 ≤ s < length
        (``inf`` beyond ``LINE_DIST_RANGE_M``); ``paint`` bool, whether that nearest line is
        painted there (solid, or on a dash).
    """
    h, w = shape_px
    out = dict(
        road=np.zeros((h, w), bool),
        route=np.zeros((h, w), bool),
        line=np.zeros((h, w), np.uint8),
        line_dist=np.full((h, w), np.inf, np.float32),
        paint=np.zeros((h, w), bool),
    )
    pad = max(line_width_m, LINE_DIST_RANGE_M)
    boxes = _lane_boxes(lanes, pad)
    lo = np.clip(np.floor((boxes[:, :2] - origin) / resolution).astype(np.int64), 0, [w, h])
    hi = np.clip(np.ceil((boxes[:, 2:] - origin) / resolution).astype(np.int64), 0, [w, h])
    hw = 0.5 * line_width_m
    for j in range(lanes["kind"].shape[0]):
        (x0, y0), (x1, y1) = lo[j], hi[j]
        if x1 <= x0 or y1 <= y0:
            continue
        xs = origin[0] + (np.arange(x0, x1) + 0.5) * resolution
        ys = origin[1] + (np.arange(y0, y1) + 0.5) * resolution
        xy = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1)
        args = [lanes[k][j] for k in _LANE_ARGS]
        s, d, sides = lane_sides_xp(np, *args, xy)
        length, half = lanes["length"][j], 0.5 * lanes["width"][j]
        window = (slice(y0, y1), slice(x0, x1))
        inside = (s >= 0.0) & (s < length) & (d >= -half) & (d < half)
        out["road"][window] |= inside
        if lanes["on_route"][j]:
            out["route"][window] |= inside
        along = (s >= 0.0) & (s < length)
        for (offset, painted, line_type), drawn in zip(
            sides, (True, lanes["draw_right"][j]), strict=True
        ):
            if not drawn or line_type == LINE_NONE:
                continue
            on = painted & (offset >= -hw) & (offset < hw)
            line = out["line"][window]
            line[on] = np.maximum(line[on], line_type)
            dist = np.where(along & (np.abs(offset) < LINE_DIST_RANGE_M), np.abs(offset), np.inf)
            dist = dist.astype(np.float32)
            best, paint = out["line_dist"][window], out["paint"][window]
            # PAINT_BIT follows the nearest line (either of two equally near ones).
            paint[:] = np.where(dist < best, painted, paint | (painted & (dist == best)))
            np.minimum(best, dist, out=best)
    return out


_LANE_ARGS = ("kind", "geom", "length", "width", "left_type", "right_type", "draw_right")


def map_extent(lanes: dict[str, np.ndarray], margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Lower-left and upper-right world corners (2,) in m of a map's lanes plus ``margin_m``."""
    boxes = _lane_boxes(lanes, LINE_WIDTH_M)
    return boxes[:, :2].min(axis=0) - margin_m, boxes[:, 2:].max(axis=0) + margin_m


def render_road_images(
    maps_or_bank: MapBank | Sequence[RoadMap],
    resolution_m_per_px: float = DEFAULT_RESOLUTION_M_PER_PX,
    margin_m: float = DEFAULT_MARGIN_M,
) -> RoadImages:
    """Pre-render every map's road layers onto a world image (host, once per bank).

    Args:
        maps_or_bank: a ``MapBank`` or the host ``RoadMap`` list it was packed from (same map
            order, so ``map_id`` indexes both).
        resolution_m_per_px: world image resolution in m/px.
        margin_m: margin around the lanes' bounding box in m (71 m: a 100-m window centred on a
            point of the road stays inside the image at any heading).

    Returns:
        ``RoadImages`` with ``field`` (M, H, W) uint8, one byte per pixel for all three layers.
    """
    if resolution_m_per_px <= 0 or margin_m < 0:
        raise ValueError(
            "render_road_images: resolution_m_per_px must be > 0 and margin_m >= 0, got "
            f"{resolution_m_per_px} and {margin_m}."
        )
    res = float(resolution_m_per_px)
    lanes = [_map_lanes(maps_or_bank, i) for i in range(_num_maps(maps_or_bank))]
    origins, extents = [], []
    for lane in lanes:
        lo, hi = map_extent(lane, margin_m)
        origins.append(lo)
        extents.append(np.ceil((hi - lo) / res).astype(np.int64)[::-1])  # (H, W)
    h, w = (int(v) for v in np.max(extents, axis=0))
    field = np.zeros((len(lanes), h, w), np.uint8)
    line_dist = np.full((len(lanes), h, w), 255, np.uint8)
    for i, lane in enumerate(lanes):
        out = rasterize_lanes(lane, origins[i], (h, w), res)
        field[i] = (
            out["road"] * ROAD_BIT
            + (out["line"] != LINE_NONE) * LINE_BIT
            + out["route"] * ROUTE_BIT
            + out["paint"] * PAINT_BIT
        )
        q = np.round(np.minimum(out["line_dist"], 255 * LINE_DIST_STEP_M) / LINE_DIST_STEP_M)
        line_dist[i] = q.astype(np.uint8)
    return RoadImages(
        field=jnp.asarray(field),
        line_dist=jnp.asarray(line_dist),
        origin=jnp.asarray(np.stack(origins), jnp.float32),
        extent_px=jnp.asarray(np.stack(extents), jnp.int32),
        resolution=res,
    )


# --------------------------------------------------------------------------------------------
# JAX side: ego-centred crops.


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
