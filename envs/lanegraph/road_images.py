"""Host-side world images of lane-graph road layers (``render_road_images``) and the drawing
rule shared with the JAX crop and the closed-form renderer (``lane_marks_xp``).

See `envs.lanegraph.raster` for the layers, the drawing rules and the image layout.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.lanegraph.bank import MapBank
from envs.lanegraph.geometry import LANE_PAD, LINE_BROKEN, LINE_NONE, pose_xp, project_xp
from envs.lanegraph.network import RoadMap
from envs.raster import LANE_LINE, LINE_WIDTH_M, ROUTE_FILL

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


def map_lanes(source: MapBank | Sequence[RoadMap], i: int) -> dict[str, np.ndarray]:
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
        lanes: ``map_lanes`` arrays of one map.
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
        args = [lanes[k][j] for k in LANE_ARGS]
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


LANE_ARGS = ("kind", "geom", "length", "width", "left_type", "right_type", "draw_right")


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
    lanes = [map_lanes(maps_or_bank, i) for i in range(_num_maps(maps_or_bank))]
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
