"""Bird's-eye-view (BEV) raster of one highway scene, pure JAX.

``render_bev(config, state)`` returns the agent's (S, S, 5) uint8 observation: the original
ASAP-RL layout (``reference/asaprl-original.md`` §5) rendered analytically instead of through a
pygame canvas and a resampling step.

Image geometry. The window is ego-centred with the ego heading pointing up and the ego's left on
the image left. Pixel (r, c) has its centre at

    forward f = (S/2 - r - 0.5) * m_per_px,    left l = (S/2 - c - 0.5) * m_per_px

in the ego frame, so row 0 is the farthest ahead and the image centre is the ego's centre. A pixel
takes a shape's value when its centre lies inside the shape (closed boundaries).

Channels and uint8 levels (the original's grey levels ×255, rounded):

    0  road and route: ``OFF_ROAD`` 0 outside the road, ``ROUTE_FILL`` 128 on the road (every
       lane of the straight highway is a route lane), ``LANE_LINE`` 70 on the lane lines drawn on
       top: 0.5 m wide, the two road edges solid (the left one is MetaDrive's yellow centre
       line), the inner separators broken as MetaDrive draws them, 3-m dashes every 5 m
       (3 m on / 2 m off) with the phase fixed to each road segment's start. With
       ``bev.draw_oncoming`` (the default, as MetaDrive) the oncoming carriageway beyond the
       centre line (same lane count and width) adds its broken separators and its solid far
       edge; it gets lines only, no fill, since MetaDrive fills route lanes only.
    1  ego history: ``EGO_DOT`` 255 at each of the last ``ego_history_len`` ego positions (one pixel
       each, drawn at ``bev.ego_history_px_per_m`` when set); ``EGO_FOOTPRINT`` 128 for the ego's
       own body when ``bev.draw_ego``.
    2-4 traffic footprints (filled rotated rectangles, ``TRAFFIC`` 176) at t, t - dt, t - 2 dt from
       ``state.traffic_history``; a pose draws only where ``state.traffic_history_valid`` is set.

Method. The road layer is computed per pixel in closed form (pixel -> world -> Frenet via
``envs.road``). Each vehicle is rasterised into a small K×K window around its centre (K from the
largest footprint at this resolution) and the windows are scattered into the image with a max, so
the cost grows with N·K² rather than N·S². ``draw_boxes_dense`` (every pixel against every
vehicle) is kept as the reference and for ``benchmarks/bev_throughput.py``, which measures both:
with 64 vehicle slots × 3 frames at 200 px the window scatter is about 8× faster at batch 1 and
about 40× faster at batch 16-64 on 2 CPU cores.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from envs import road as road_lib
from envs.highway.config import VEHICLE_TYPES, HighwayConfig
from envs.highway.state import EnvState

NUM_CHANNELS = 5

OFF_ROAD = 0
ROUTE_FILL = 128
LANE_LINE = 70
EGO_DOT = 255
EGO_FOOTPRINT = 128
TRAFFIC = 176

LINE_WIDTH_M = 0.5  # m, lane-line width (the original's)
# Broken lines as MetaDrive draws them (``LaneGraphics.STRIPE_LENGTH`` 3, ``STRIPE_SPACING`` 5): a
# 3-m dash starts every 5 m of the lane's own arc length, 3 m on and 2 m off. The lane-graph
# raster (``envs.lanegraph.road_images``) defines the same two values; it imports this module, so
# it cannot be the single source without an import cycle.
DASH_ON_M = 3.0  # m, painted length of a broken line
DASH_PERIOD_M = 5.0  # m, distance between the starts of consecutive dashes
DASH_OFF_M = DASH_PERIOD_M - DASH_ON_M  # m, gap of a broken line (2 m)
# MetaDrive's first block is two roads, a 10-m entrance (``FirstPGBlock.ENTRANCE_LENGTH``) and the
# rest of the block; each road's lanes start their own arc length, hence their own dash phase.
FIRST_BLOCK_ENTRANCE_M = 10.0


def pixel_offsets_m(size_px: int, meters_per_px: float) -> np.ndarray:
    """Ego-frame offset of each row's (forward) or column's (left) pixel centre.

    Args:
        size_px: image side S in pixels.
        meters_per_px: ground resolution, m/px.

    Returns:
        (S,) float32 numpy array, entry i = (S/2 - i - 0.5) * meters_per_px in m.
    """
    return ((size_px / 2 - np.arange(size_px) - 0.5) * meters_per_px).astype(np.float32)


def world_to_ego(ego_xy: jax.Array, ego_heading: jax.Array, xy: jax.Array) -> jax.Array:
    """World positions into the ego frame.

    Args:
        ego_xy: (2,) ego centre in world m.
        ego_heading: () ego heading in rad.
        xy: (..., 2) world positions in m.

    Returns:
        (..., 2) [forward, left] in m.
    """
    c, s = jnp.cos(ego_heading), jnp.sin(ego_heading)
    dx = xy[..., 0] - ego_xy[0]
    dy = xy[..., 1] - ego_xy[1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def segment_bounds(road: road_lib.Road, arc: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Start and end (m along s) of the MetaDrive road segment that contains each arc length.

    The segments are the first block's 10-m entrance (``FIRST_BLOCK_ENTRANCE_M``), the rest of the
    first block, then one segment per straight block (``road.block_ends``). Each segment's lanes
    have their own arc length in MetaDrive, which fixes where their dashes fall.

    Args:
        road: the episode's road.
        arc: (...) arc lengths in m.

    Returns:
        ``(start, end)``, each (...) m; arcs before 0 or past the road's end get the first or
        last segment.
    """
    entrance = jnp.minimum(FIRST_BLOCK_ENTRANCE_M, road.block_ends[0])
    bounds = jnp.concatenate([jnp.zeros((1,)), entrance[None], road.block_ends])
    # A static chain of compares and selects (the block count is a shape): it fuses into one
    # elementwise loop, about 3x faster on CPU than a searchsorted and two per-pixel gathers.
    start = jnp.zeros_like(arc)
    end = jnp.broadcast_to(bounds[1], arc.shape)
    for i in range(1, bounds.shape[0] - 1):
        past = arc >= bounds[i]
        start = jnp.where(past, bounds[i], start)
        end = jnp.where(past, bounds[i + 1], end)
    return start, end


def road_masks(
    road: road_lib.Road,
    ego_xy: jax.Array,
    ego_heading: jax.Array,
    size_px: int,
    meters_per_px: float,
    *,
    draw_oncoming: bool = True,
    past_end: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """Per-pixel road and lane-line masks of an ego-centred window.

    Lines sit at d = k·w. k = 0 (the right road edge) and k = n (the left road edge, MetaDrive's
    yellow centre line) are solid; 0 < k < n are the ego carriageway's broken separators. With
    ``draw_oncoming`` the oncoming carriageway (MetaDrive's adverse road: the ego carriageway
    mirrored across the centre line, same lane count and width) adds broken separators at
    n < k < 2n and its solid far edge at k = 2n. It draws lines only: it is not part of
    ``on_road``. A broken line is painted where the arc length of its lane, counted from the
    start of its road segment (``segment_bounds``) in the lane's driving direction, satisfies
    ``arc mod DASH_PERIOD_M < DASH_ON_M``; oncoming lanes run backwards, from the segment's end.

    Args:
        road: the episode's road.
        ego_xy: (2,) ego centre in world m.
        ego_heading: () ego heading in rad.
        size_px: image side S.
        meters_per_px: ground resolution, m/px.
        draw_oncoming: also draw the oncoming carriageway's lines (static).
        past_end: the road goes on past ``s = length`` (``BEVConfig.draw_past_end``; static):
            every ``s < length`` below becomes no bound at all.

    Returns:
        ``(on_road, on_line)``, each (S, S) bool. ``on_road``: 0 <= s < length and
        0 <= d < road width. ``on_line``: within ±``LINE_WIDTH_M``/2 (half-open, so a line
        aligned with the pixel grid is exactly one pixel wide at 0.5 m/px) of a lane line, inside
        0 <= s < length, with the broken lines kept only on their painted dashes.
    """
    offsets = jnp.asarray(pixel_offsets_m(size_px, meters_per_px))
    fwd = offsets[:, None]  # (S, 1) forward of each row
    left = offsets[None, :]  # (1, S) left of each column
    c, s = jnp.cos(ego_heading), jnp.sin(ego_heading)
    x = ego_xy[0] + fwd * c - left * s
    y = ego_xy[1] + fwd * s + left * c
    arc, lat = road_lib.to_frenet(road, jnp.stack([x, y], axis=-1))

    lane_width = road.lane_width
    lanes = road.num_lanes
    along = arc >= 0.0 if past_end else (arc >= 0.0) & (arc < road.length)
    right_edge, left_edge = road_lib.edges(road)
    on_road = along & (lat >= right_edge) & (lat < left_edge)

    last_line = 2 * lanes if draw_oncoming else lanes
    nearest = jnp.clip(jnp.round(lat / lane_width), 0, last_line)
    offset = lat - nearest * lane_width
    near_line = (offset >= -0.5 * LINE_WIDTH_M) & (offset < 0.5 * LINE_WIDTH_M)
    broken = (nearest > 0) & (nearest < last_line) & (nearest != lanes)
    start, end = segment_bounds(road, arc)
    lane_arc = jnp.where(nearest > lanes, end - arc, arc - start) if draw_oncoming else arc - start
    # lane_arc mod DASH_PERIOD_M via floor: XLA's CPU float remainder by a divisor that is not a
    # power of two costs about 100x more than this and dominated the whole render.
    phase = lane_arc - DASH_PERIOD_M * jnp.floor(lane_arc * (1.0 / DASH_PERIOD_M))
    painted = phase < DASH_ON_M
    on_line = along & near_line & (~broken | painted)
    return on_road, on_line


def road_layer(
    road: road_lib.Road,
    ego_xy: jax.Array,
    ego_heading: jax.Array,
    size_px: int,
    meters_per_px: float,
    *,
    draw_oncoming: bool = True,
    past_end: bool = False,
) -> jax.Array:
    """Channel 0: (S, S) uint8 with ``OFF_ROAD``, ``ROUTE_FILL`` and ``LANE_LINE`` on top.

    Arguments as ``road_masks``.
    """
    on_road, on_line = road_masks(
        road,
        ego_xy,
        ego_heading,
        size_px,
        meters_per_px,
        draw_oncoming=draw_oncoming,
        past_end=past_end,
    )
    level = jnp.where(on_road, ROUTE_FILL, OFF_ROAD)
    return jnp.where(on_line, LANE_LINE, level).astype(jnp.uint8)


def window_px(max_length_m: float, max_width_m: float, meters_per_px: float) -> int:
    """Side K of the local window that holds any footprint up to the given size, any rotation.

    A pixel centre inside the footprint is at most half the diagonal R from the vehicle centre;
    the window is centred on the pixel nearest the centre (at most half a pixel away), so it
    spans R/m + 0.5 pixels on each side.
    """
    half_diag_px = 0.5 * math.hypot(max_length_m, max_width_m) / meters_per_px
    return 2 * math.ceil(half_diag_px + 0.5) + 1


def _inside_box(
    df: jax.Array, dl: jax.Array, heading: jax.Array, length: jax.Array, width: jax.Array
) -> jax.Array:
    """Whether offsets (df, dl) in m from a box centre lie in the box (closed boundary)."""
    c, s = jnp.cos(heading), jnp.sin(heading)
    along = df * c + dl * s
    across = -df * s + dl * c
    return (jnp.abs(along) <= 0.5 * length) & (jnp.abs(across) <= 0.5 * width)


def draw_boxes(
    centres: jax.Array,
    headings: jax.Array,
    lengths: jax.Array,
    widths: jax.Array,
    valid: jax.Array,
    size_px: int,
    meters_per_px: float,
    window: int,
    value: int,
) -> jax.Array:
    """Filled rotated rectangles, each rasterised in a K×K window and max-scattered.

    Args:
        centres: (N, 2) box centres [forward, left] in the ego frame, m.
        headings: (N,) box headings relative to the ego heading, rad.
        lengths: (N,) box lengths, m (at most what ``window`` was sized for).
        widths: (N,) box widths, m.
        valid: (N,) bool; invalid boxes draw nothing.
        size_px: image side S.
        meters_per_px: ground resolution, m/px.
        window: K from ``window_px``; parts of larger boxes beyond the window are not drawn.
        value: uint8 level of covered pixels.

    Returns:
        (S, S) uint8, ``value`` where a box covers the pixel centre, else 0.
    """
    half = window // 2
    # Nearest pixel to each centre (continuous index of a pixel centre: S/2 - 0.5 - offset / m).
    row = jnp.round(size_px / 2 - 0.5 - centres[:, 0] / meters_per_px).astype(jnp.int32)
    col = jnp.round(size_px / 2 - 0.5 - centres[:, 1] / meters_per_px).astype(jnp.int32)
    top, left = row - half, col - half  # (N,) window origin in image pixels

    steps = jnp.arange(window) * meters_per_px
    win_f = (size_px / 2 - top[:, None] - 0.5) * meters_per_px - steps  # (N, K) row forwards
    win_l = (size_px / 2 - left[:, None] - 0.5) * meters_per_px - steps  # (N, K) column lefts
    inside = _inside_box(
        win_f[:, :, None] - centres[:, 0, None, None],
        win_l[:, None, :] - centres[:, 1, None, None],
        headings[:, None, None],
        lengths[:, None, None],
        widths[:, None, None],
    )  # (N, K, K)

    # Scatter onto a canvas padded by K on every side, so that a window hanging over the image
    # border stays in bounds and its outside part is cropped rather than wrapped or dropped.
    padded = size_px + 2 * window
    start_r, start_c = top + window, left + window
    visible = (
        valid
        & (start_r >= 0)
        & (start_r <= padded - window)
        & (start_c >= 0)
        & (start_c <= padded - window)
    )
    starts = jnp.stack([jnp.where(visible, start_r, 0), jnp.where(visible, start_c, 0)], axis=-1)
    updates = jnp.where(inside & visible[:, None, None], jnp.uint8(value), jnp.uint8(0))
    canvas = lax.scatter_max(
        jnp.zeros((padded, padded), jnp.uint8),
        starts,
        updates,
        lax.ScatterDimensionNumbers(
            update_window_dims=(1, 2),
            inserted_window_dims=(),
            scatter_dims_to_operand_dims=(0, 1),
        ),
        mode=lax.GatherScatterMode.FILL_OR_DROP,
    )
    return canvas[window : window + size_px, window : window + size_px]


def draw_boxes_dense(
    centres: jax.Array,
    headings: jax.Array,
    lengths: jax.Array,
    widths: jax.Array,
    valid: jax.Array,
    size_px: int,
    meters_per_px: float,
    value: int,
) -> jax.Array:
    """The same image as ``draw_boxes``, testing every pixel against every box (O(N·S²))."""
    offsets = jnp.asarray(pixel_offsets_m(size_px, meters_per_px))
    inside = _inside_box(
        offsets[None, :, None] - centres[:, 0, None, None],
        offsets[None, None, :] - centres[:, 1, None, None],
        headings[:, None, None],
        lengths[:, None, None],
        widths[:, None, None],
    )  # (N, S, S)
    covered = jnp.any(inside & valid[:, None, None], axis=0)
    return jnp.where(covered, jnp.uint8(value), jnp.uint8(0))


def draw_dots(points: jax.Array, size_px: int, px_per_m: float, value: int) -> jax.Array:
    """One pixel per point: the pixel whose cell contains the point; points outside draw nothing.

    Args:
        points: (P, 2) [forward, left] in the ego frame, m.
        size_px: image side S.
        px_per_m: resolution of this drawing, px/m.
        value: uint8 level.

    Returns:
        (S, S) uint8.
    """
    row = jnp.floor(size_px / 2 - points[:, 0] * px_per_m).astype(jnp.int32)
    col = jnp.floor(size_px / 2 - points[:, 1] * px_per_m).astype(jnp.int32)
    inside = (row >= 0) & (row < size_px) & (col >= 0) & (col < size_px)
    # Index S is out of bounds and dropped; negative indices would wrap around instead.
    row = jnp.where(inside, row, size_px)
    col = jnp.where(inside, col, size_px)
    image = jnp.zeros((size_px, size_px), jnp.uint8)
    return image.at[row, col].max(jnp.uint8(value), mode="drop")


def ego_footprint_mask(
    length_m: float, width_m: float, size_px: int, meters_per_px: float
) -> np.ndarray:
    """(S, S) bool numpy mask of the ego body at the image centre, heading up (a constant)."""
    offsets = pixel_offsets_m(size_px, meters_per_px)
    return (np.abs(offsets)[:, None] <= 0.5 * length_m) & (
        np.abs(offsets)[None, :] <= 0.5 * width_m
    )


def max_footprint_m(config: HighwayConfig) -> tuple[float, float]:
    """Largest (length, width) in m that a vehicle of this config can have."""
    length = max([t[0] for t in VEHICLE_TYPES] + [config.ego_length_m])
    width = max([t[1] for t in VEHICLE_TYPES] + [config.ego_width_m])
    return length, width


def render_bev(
    config: HighwayConfig,
    state: EnvState,
    *,
    method: str = "window",
    road_plane: jax.Array | None = None,
) -> jax.Array:
    """The 5-channel BEV observation of one scene.

    Args:
        config: static configuration (a Python value; ``config.bev`` fixes size and scales).
        state: one (unbatched) environment state; vmap for batches.
        method: "window" (local windows, scattered) or "dense" (every pixel against every
            vehicle); both give the same image.
        road_plane: channel 0, (S, S) uint8, when the scene's road is not the highway's
            ``state.road`` (the lane-graph scenarios crop it from their road images).

    Returns:
        (S, S, 5) uint8 with S = ``config.bev.size_px``; channels and levels in the module doc.
    """
    if method not in ("window", "dense"):
        raise ValueError(f"render_bev: method must be 'window' or 'dense', got {method!r}.")
    bev = config.bev
    size, mpp = bev.size_px, bev.meters_per_px
    ego_xy = jnp.stack([state.ego.x, state.ego.y])
    ego_heading = state.ego.heading

    if road_plane is None:
        road = road_layer(
            state.road,
            ego_xy,
            ego_heading,
            size,
            mpp,
            draw_oncoming=bev.draw_oncoming,
            past_end=bev.draw_past_end,
        )
    else:
        road = road_plane

    history_ppm = bev.ego_history_px_per_m or 1.0 / mpp
    history = draw_dots(
        world_to_ego(ego_xy, ego_heading, state.ego_history), size, history_ppm, EGO_DOT
    )
    if bev.draw_ego:
        body = ego_footprint_mask(config.ego_length_m, config.ego_width_m, size, 1.0 / history_ppm)
        history = jnp.maximum(history, jnp.where(jnp.asarray(body), jnp.uint8(EGO_FOOTPRINT), 0))

    poses = state.traffic_history  # (3, N, 3) world [x, y, heading]
    centres = world_to_ego(ego_xy, ego_heading, poses[..., :2])  # (3, N, 2)
    headings = poses[..., 2] - ego_heading
    lengths = jnp.broadcast_to(state.traffic.length, headings.shape)
    widths = jnp.broadcast_to(state.traffic.width, headings.shape)
    if method == "window":
        k = window_px(*max_footprint_m(config), mpp)
        draw = lambda c, h, ln, w, v: draw_boxes(c, h, ln, w, v, size, mpp, k, TRAFFIC)
    else:
        draw = lambda c, h, ln, w, v: draw_boxes_dense(c, h, ln, w, v, size, mpp, TRAFFIC)
    traffic = jax.vmap(draw)(centres, headings, lengths, widths, state.traffic_history_valid)

    planes = jnp.concatenate([road[None], history[None], traffic], axis=0)  # (5, S, S)
    # Materialise the planes before the channel-last transpose: fused into one loop, the
    # interleaved uint8 writes cost more on CPU than the whole traffic raster.
    planes = lax.optimization_barrier(planes)
    return planes.transpose(1, 2, 0)
