"""Pictures of lane-graph maps: a whole map as an RGB image (host, NumPy) and one PNG per bank map,
plus the ego-centred RGB road frame (JAX) for episode videos.

``render_map_rgb`` draws with ``envs.lanegraph.raster.rasterize_lanes`` (the same drawing rules as
the BEV road layers) and the colours of ``envs.render``; north (+y) is up. No matplotlib.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np

from envs import render as highway_render
from envs.lanegraph import raster
from envs.lanegraph.bank import BankConfig, MapBank, Scenario, generate_maps
from envs.lanegraph.geometry import LINE_BROKEN, LINE_CONTINUOUS, LINE_SIDE, pose_xp
from envs.lanegraph.network import RoadMap

BACKGROUND = highway_render.BACKGROUND
ROAD = highway_render.ROAD
ROUTE = (104, 132, 112)  # route roads (green-grey: traffic is blue)
BROKEN_LINE = highway_render.LANE_LINE
CONTINUOUS_LINE = (240, 196, 40)  # yellow centre and island lines
SIDE_LINE = (230, 230, 230)  # curbs
EGO_SPAWN = (200, 30, 30)
DESTINATION = (30, 160, 60)
LINE_COLOURS = {LINE_BROKEN: BROKEN_LINE, LINE_CONTINUOUS: CONTINUOUS_LINE, LINE_SIDE: SIDE_LINE}

MAP_RESOLUTION_M_PER_PX = 0.4
MAP_LINE_WIDTH_M = 0.8  # wider than the BEV's 0.5 m so lines stay visible at map scale
MAP_MARGIN_M = 10.0
MARKER_RADIUS_M = 2.5


def render_map_rgb(
    maps_or_bank: MapBank | Sequence[RoadMap],
    map_id: int,
    resolution_m_per_px: float = MAP_RESOLUTION_M_PER_PX,
    margin_m: float = MAP_MARGIN_M,
    line_width_m: float = MAP_LINE_WIDTH_M,
) -> np.ndarray:
    """A whole map as an RGB image: road grey, route roads blue, lines by type, +y up.

    Lines: broken white, continuous yellow, side (curb) light grey. A red disc marks the ego
    spawn point and a green disc the end of the final lane (the destination).

    Args:
        maps_or_bank: a ``MapBank`` or a list of host ``RoadMap``.
        map_id: which map.
        resolution_m_per_px: image resolution in m/px.
        margin_m: margin around the lanes in m.
        line_width_m: drawn line width in m.

    Returns:
        (H, W, 3) uint8 image; row 0 is the map's top (largest y).
    """
    lanes = raster.map_lanes(maps_or_bank, map_id)
    lo, hi = raster.map_extent(lanes, margin_m)
    w, h = (int(v) for v in np.ceil((hi - lo) / resolution_m_per_px))
    out = raster.rasterize_lanes(lanes, lo, (h, w), resolution_m_per_px, line_width_m)
    image = np.empty((h, w, 3), np.uint8)
    image[:] = BACKGROUND
    image[out["road"]] = ROAD
    image[out["route"]] = ROUTE
    for line_type, colour in LINE_COLOURS.items():
        image[out["line"] == line_type] = colour

    spawn, final_end = _markers(maps_or_bank, map_id)
    ys = lo[1] + (np.arange(h) + 0.5) * resolution_m_per_px
    xs = lo[0] + (np.arange(w) + 0.5) * resolution_m_per_px
    for point, colour in ((spawn, EGO_SPAWN), (final_end, DESTINATION)):
        disc = np.hypot(xs[None, :] - point[0], ys[:, None] - point[1]) < MARKER_RADIUS_M
        image[disc] = colour
    return image[::-1]


def _markers(maps_or_bank: MapBank | Sequence[RoadMap], i: int) -> tuple[np.ndarray, np.ndarray]:
    """World points (2,) in m of the ego spawn and of the final lane's end."""
    if isinstance(maps_or_bank, MapBank):
        b = maps_or_bank
        spawn_lane, final_lane = int(b.ego_spawn_lane[i]), int(b.final_lane[i])
        spawn_s = float(b.ego_spawn_s[i])
        kind, geom, length = (np.asarray(x[i]) for x in (b.lane_kind, b.lane_geom, b.lane_len))
    else:
        m = maps_or_bank[i]
        spawn_lane, final_lane, spawn_s = m.ego_spawn_lane, m.final_lane, m.ego_spawn_s
        kind, geom, length = m.lane_kind, m.lane_geom, m.lane_len
    spawn, _ = pose_xp(np, kind[spawn_lane], geom[spawn_lane].astype(np.float64), spawn_s, 0.0)
    end, _ = pose_xp(
        np, kind[final_lane], geom[final_lane].astype(np.float64), float(length[final_lane]), 0.0
    )
    return spawn, end


def save_map_pngs(
    scenario: Scenario, out_dir: str, num_maps: int = 5, seed: int = 0, **render_kwargs
) -> list[str]:
    """Write ``{scenario}_map{i}.png`` for every map of the scenario's default bank.

    Args:
        scenario: "roundabout" or "intersection".
        out_dir: output folder (created if missing).
        num_maps: maps in the bank.
        seed: bank seed.
        **render_kwargs: passed to ``render_map_rgb``.

    Returns:
        The written paths.
    """
    config = BankConfig(scenario=scenario, num_maps=num_maps, seed=seed)
    maps = generate_maps(config)
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for i in range(len(maps)):
        path = os.path.join(out_dir, f"{scenario}_map{i}.png")
        iio.imwrite(path, render_map_rgb(maps, i, **render_kwargs), compress_level=9)
        paths.append(path)
    return paths


def road_rgb(
    images: raster.RoadImages,
    map_id: jax.typing.ArrayLike,
    ego_xy: jax.Array,
    ego_heading: jax.Array,
    size_px: int = 200,
    meters_per_px: float = 0.5,
) -> jax.Array:
    """Ego-centred RGB road frame (S, S, 3) uint8 (JAX; geometry of ``raster.road_layers``).

    Background, road (off-route roads included), route roads and lane lines (one colour) in
    the colours of ``render_map_rgb``; traffic and ego are drawn on top by the caller.
    """
    bits = raster.road_bits(images, map_id, ego_xy, ego_heading, size_px, meters_per_px)
    table = np.empty((8, 3), np.uint8)
    for code in range(8):
        colour = BACKGROUND
        if code & raster.ROAD_BIT:
            colour = ROAD
        if code & raster.ROUTE_BIT:
            colour = ROUTE
        if code & raster.LINE_BIT:
            colour = BROKEN_LINE
        table[code] = colour
    return jnp.asarray(table)[bits & jnp.uint8(7)]


def save_bank_pngs(bank: MapBank, out_dir: str, prefix: str = "map", **render_kwargs) -> list[str]:
    """Write ``{prefix}{i}.png`` for every map of an existing bank; returns the paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for i in range(bank.num_maps):
        path = os.path.join(out_dir, f"{prefix}{i}.png")
        iio.imwrite(path, render_map_rgb(bank, i, **render_kwargs), compress_level=9)
        paths.append(path)
    return paths
