"""Tests of the BEV raster: hand-computed pixels, a NumPy per-pixel reference, options, vmap."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import raster
from envs.highway.config import BEVConfig, HighwayConfig
from envs.highway.state import Ego, EnvState, Traffic
from envs.road import Road

S = 64  # small image: pixel centres at 15.75 - 0.5 i m (forward for rows, left for columns)
MPP = 0.5


def small_config(**bev_overrides) -> HighwayConfig:
    bev = {"size_px": S, "meters_per_px": MPP, **bev_overrides}
    return HighwayConfig(bev=BEVConfig(**bev))


def make_state(
    *,
    ego_pose=(100.1, 6.1, 0.0),
    traffic_poses=None,
    traffic_valid=None,
    lengths=None,
    widths=None,
    ego_history=None,
    num_lanes: int = 4,
    lane_width: float = 4.0,
    road_length: float = 500.0,
    block_ends=None,
    history_len: int = 10,
) -> EnvState:
    """A hand-made ``EnvState``.

    Args:
        ego_pose: (x, y, heading) of the ego, world m / rad.
        traffic_poses: (3, N, 3) world [x, y, heading] at t, t - dt, t - 2 dt; default one
            vehicle far behind the window.
        traffic_valid: (3, N) bool; default all valid.
        lengths, widths: (N,) m; default 4.0 × 2.0.
        ego_history: (H, 2) world positions, oldest first; default all at the ego.
        block_ends: end of each block along s in m; default ``[70, road_length]``.
    """
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    if traffic_poses is None:
        traffic_poses = np.tile(np.array([[[-500.0, 0.0, 0.0]]]), (3, 1, 1))
    traffic_poses = np.asarray(traffic_poses, np.float32)
    n = traffic_poses.shape[1]
    if traffic_valid is None:
        traffic_valid = np.ones((3, n), bool)
    lengths = np.full(n, 4.0) if lengths is None else np.asarray(lengths)
    widths = np.full(n, 2.0) if widths is None else np.asarray(widths)
    if ego_history is None:
        ego_history = np.tile(np.array(ego_pose[:2]), (history_len, 1))
    zeros = jnp.zeros(n, jnp.float32)
    traffic = Traffic(
        s=f32(traffic_poses[0, :, 0]),
        d=f32(traffic_poses[0, :, 1]),
        x=f32(traffic_poses[0, :, 0]),
        y=f32(traffic_poses[0, :, 1]),
        heading=f32(traffic_poses[0, :, 2]),
        speed=zeros,
        accel=zeros,
        length=f32(lengths),
        width=f32(widths),
        target_speed=zeros,
        lane=jnp.zeros(n, jnp.int32),
        decision_timer=zeros,
        valid=jnp.asarray(traffic_valid[0]),
        seen_ahead=jnp.zeros(n, bool),
        passed=jnp.zeros(n, bool),
    )
    ex, ey, eh = ego_pose
    ego = Ego(x=f32(ex), y=f32(ey), heading=f32(eh), speed=f32(0), accel=f32(0), steer=f32(0))
    road = Road(
        num_lanes=jnp.asarray(num_lanes, jnp.int32),
        lane_width=f32(lane_width),
        length=f32(road_length),
        block_ends=f32([70.0, road_length] if block_ends is None else block_ends),
    )
    return EnvState(
        road=road,
        lane_speeds=jnp.zeros(6, jnp.float32),
        traffic=traffic,
        ego=ego,
        ego_history=f32(ego_history),
        traffic_history=f32(traffic_poses),
        traffic_history_valid=jnp.asarray(traffic_valid),
        step=jnp.asarray(0, jnp.int32),
        time_limit=jnp.asarray(100, jnp.int32),
        start_s=f32(ex),
        progress_units=jnp.asarray(0, jnp.int32),
        passed_count=jnp.asarray(0, jnp.int32),
        speed_sum=f32(0),
        crashed=jnp.asarray(False),
        out_of_road=jnp.asarray(False),
        arrived=jnp.asarray(False),
        done=jnp.asarray(False),
    )


@functools.cache
def jitted(config: HighwayConfig, method: str = "window"):
    return jax.jit(functools.partial(raster.render_bev, config, method=method))


def ego_to_world(ego_pose, forward: float, left: float, heading: float = 0.0):
    ex, ey, eh = ego_pose
    c, s = np.cos(eh), np.sin(eh)
    return [ex + forward * c - left * s, ey + forward * s + left * c, eh + heading]


def one_vehicle(forward, left, heading=0.0, ego_pose=(100.1, 6.1, 0.0), **kw) -> EnvState:
    pose = ego_to_world(ego_pose, forward, left, heading)
    return make_state(ego_pose=ego_pose, traffic_poses=np.tile([[pose]], (3, 1, 1)), **kw)


def covered(channel: np.ndarray) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in zip(*np.nonzero(channel), strict=True)}


def box(rows: range, cols: range) -> set[tuple[int, int]]:
    return {(r, c) for r in rows for c in cols}


# ---------------------------------------------------------------------------------------------
# NumPy reference: every pixel tested on its own, in world coordinates, float64.


def reference_bev(config: HighwayConfig, state: EnvState) -> np.ndarray:
    """Each pixel centre taken to world coordinates (float64) and tested against every shape."""
    bev = config.bev
    size, mpp = bev.size_px, bev.meters_per_px
    ex, ey, eh = (float(state.ego.x), float(state.ego.y), float(state.ego.heading))
    fwd = np.array([np.cos(eh), np.sin(eh)])
    lft = np.array([-np.sin(eh), np.cos(eh)])
    rows, cols = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    f = (size / 2 - rows - 0.5) * mpp
    left = (size / 2 - cols - 0.5) * mpp
    world = np.array([ex, ey]) + f[..., None] * fwd + left[..., None] * lft  # (S, S, 2)
    s, d = world[..., 0], world[..., 1]
    out = np.zeros((size, size, 5), np.uint8)

    num_lanes = int(state.road.num_lanes)
    w = float(state.road.lane_width)
    along = (s >= 0) & (s < float(state.road.length))
    out[..., 0] = np.where(along & (d >= 0) & (d < num_lanes * w), 128, 0)
    # MetaDrive's road segments: the first block's 10-m entrance, its rest, then each block. A
    # lane's dashes start every 5 m of its own arc length: from the segment's start for the ego
    # carriageway, from its end for the oncoming one (lines k = n+1 .. 2n, not filled).
    block_ends = np.asarray(state.road.block_ends, np.float64)
    bounds = np.concatenate([[0.0, min(10.0, block_ends[0])], block_ends])
    index = np.clip(np.searchsorted(bounds, s, side="right"), 1, len(bounds) - 1)
    start, end = bounds[index - 1], bounds[index]
    last = 2 * num_lanes if bev.draw_oncoming else num_lanes
    for k in range(last + 1):
        line = along & (d - k * w >= -0.25) & (d - k * w < 0.25)
        if 0 < k < num_lanes:
            line &= np.mod(s - start, 5.0) < 3.0
        elif num_lanes < k < last:
            line &= np.mod(end - s, 5.0) < 3.0
        out[..., 0][line] = 70

    hist_ppm = bev.ego_history_px_per_m or 1.0 / mpp
    if bev.draw_ego:
        hf = (size / 2 - rows - 0.5) / hist_ppm
        hl = (size / 2 - cols - 0.5) / hist_ppm
        body = (np.abs(hf) <= config.ego_length_m / 2) & (np.abs(hl) <= config.ego_width_m / 2)
        out[..., 1][body] = 128
    for x, y in np.asarray(state.ego_history, np.float64):
        rel = np.array([x - ex, y - ey])
        r = int(np.floor(size / 2 - rel @ fwd * hist_ppm))
        c = int(np.floor(size / 2 - rel @ lft * hist_ppm))
        if 0 <= r < size and 0 <= c < size:
            out[r, c, 1] = 255

    poses = np.asarray(state.traffic_history, np.float64)
    valid = np.asarray(state.traffic_history_valid)
    lens = np.asarray(state.traffic.length, np.float64)
    wids = np.asarray(state.traffic.width, np.float64)
    for t in range(3):
        for n in range(poses.shape[1]):
            if not valid[t, n]:
                continue
            vx, vy, vh = poses[t, n]
            rel = world - np.array([vx, vy])
            u = rel @ np.array([np.cos(vh), np.sin(vh)])
            v = rel @ np.array([-np.sin(vh), np.cos(vh)])
            inside = (np.abs(u) <= lens[n] / 2) & (np.abs(v) <= wids[n] / 2)
            out[..., 2 + t][inside] = 176
    return out


def random_scene(seed: int, n: int = 24) -> EnvState:
    rng = np.random.default_rng(seed)
    ego = (rng.uniform(20, 200), rng.uniform(1.0, 15.0), rng.uniform(-0.6, 0.6))
    xy = np.array(ego[:2]) + rng.uniform(-22, 22, size=(3, n, 2))
    heading = rng.uniform(-np.pi, np.pi, size=(3, n, 1))
    poses = np.concatenate([xy, heading], axis=-1)
    valid = rng.uniform(size=(3, n)) < 0.8
    lengths = rng.uniform(3.5, 5.8, size=n)
    widths = rng.uniform(1.5, 2.3, size=n)
    history = np.array(ego[:2]) - np.outer(np.arange(9, -1, -1), rng.uniform(0.2, 1.5, size=2))
    return make_state(
        ego_pose=ego,
        traffic_poses=poses,
        traffic_valid=valid,
        lengths=lengths,
        widths=widths,
        ego_history=history,
        num_lanes=int(rng.integers(3, 7)),
        lane_width=float(rng.uniform(3.0, 4.5)),
        road_length=float(rng.uniform(100.0, 400.0)),
    )


# ---------------------------------------------------------------------------------------------


def test_render_bev_has_the_configured_shape_and_dtype():
    config = small_config()
    obs = jitted(config)(make_state())
    assert obs.shape == (S, S, raster.NUM_CHANNELS)
    assert obs.dtype == jnp.uint8


def test_a_vehicle_covers_exactly_the_hand_computed_pixels():
    # Box forward in [8.1, 12.1] m holds pixel-centre rows 8..15; left in [-0.9, 1.1] m holds
    # columns 30..33.
    obs = np.asarray(jitted(small_config())(one_vehicle(10.1, 0.1)))
    for t in range(3):
        assert covered(obs[:, :, 2 + t]) == box(range(8, 16), range(30, 34))
        assert set(np.unique(obs[:, :, 2 + t])) == {0, raster.TRAFFIC}


def test_a_vehicle_rotated_by_a_right_angle_swaps_its_extent():
    # Pointing to the ego's left: the 4 m length spans columns 28..35, the 2 m width rows 10..13.
    obs = np.asarray(jitted(small_config())(one_vehicle(10.1, 0.1, heading=np.pi / 2)))
    assert covered(obs[:, :, 2]) == box(range(10, 14), range(28, 36))


def test_a_diagonal_vehicle_matches_a_point_in_polygon_count():
    state = one_vehicle(-5.1, 3.3, heading=np.deg2rad(37.0))
    obs = np.asarray(jitted(small_config())(state))
    corners = np.array([[2.0, 1.0], [-2.0, 1.0], [-2.0, -1.0], [2.0, -1.0]])
    a = np.deg2rad(37.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    poly = corners @ rot.T + np.array([-5.1, 3.3])  # [forward, left] corners
    expected = set()
    for r in range(S):
        for c in range(S):
            p = np.array([(S / 2 - r - 0.5) * MPP, (S / 2 - c - 0.5) * MPP])
            edges = np.roll(poly, -1, axis=0) - poly
            cross = edges[:, 0] * (p - poly)[:, 1] - edges[:, 1] * (p - poly)[:, 0]
            if np.all(cross >= 0) or np.all(cross <= 0):
                expected.add((r, c))
    assert abs(len(expected) - 32) <= 4  # 8 m² at 0.25 m² per pixel
    assert covered(obs[:, :, 2]) == expected


def test_ahead_is_up_and_left_is_left_whatever_the_ego_heading():
    config = small_config()
    for ego_heading in (0.0, 0.7, -2.5):
        ego_pose = (100.1, 6.1, ego_heading)
        ahead = np.asarray(jitted(config)(one_vehicle(10.1, 0.1, ego_pose=ego_pose)))
        assert covered(ahead[:, :, 2]) == box(range(8, 16), range(30, 34))
        left = np.asarray(jitted(config)(one_vehicle(0.1, 8.1, np.pi / 2, ego_pose=ego_pose)))
        rows, cols = np.nonzero(left[:, :, 2])
        assert cols.max() < S // 2 and abs(rows.mean() - (S / 2 - 0.5)) < 1.0


def test_invalid_poses_draw_nothing_and_each_frame_uses_its_own_validity():
    pose = ego_to_world((100.1, 6.1, 0.0), 10.1, 0.1)
    valid = np.array([[True], [False], [True]])
    state = make_state(traffic_poses=np.tile([[pose]], (3, 1, 1)), traffic_valid=valid)
    obs = np.asarray(jitted(small_config())(state))
    assert obs[:, :, 2].any() and not obs[:, :, 3].any() and obs[:, :, 4].any()


def test_vehicles_outside_the_window_draw_nothing_and_never_wrap_around():
    config = small_config()
    for forward, left in (
        (40.0, 0.0),
        (-40.0, 0.0),
        (0.0, 30.0),
        (0.0, -30.0),
        (-20.0, -20.0),
        (0.0, 17.2),
        (0.0, -17.2),
        (18.3, 0.0),
        (-18.3, 0.0),
    ):
        obs = np.asarray(jitted(config)(one_vehicle(forward, left)))
        assert not obs[:, :, 2:].any(), (forward, left)
    # Straddling the lower-right corner: only the part inside the image, at the lower right.
    obs = np.asarray(jitted(config)(one_vehicle(-16.1, -16.2)))
    assert covered(obs[:, :, 2]) == box(range(60, 64), range(62, 64))


def test_the_three_traffic_channels_come_from_the_three_history_frames():
    poses = [ego_to_world((100.1, 6.1, 0.0), f, 0.1) for f in (10.1, 8.1, 6.1)]
    state = make_state(traffic_poses=np.array(poses)[:, None, :])
    obs = np.asarray(jitted(small_config())(state))
    for t, first_row in enumerate((8, 12, 16)):
        assert covered(obs[:, :, 2 + t]) == box(range(first_row, first_row + 8), range(30, 34))


def interior_runs(painted: np.ndarray) -> tuple[list[int], list[int]]:
    """Lengths in pixels of the painted and of the clear runs of a 1-D mask, minus the two ends."""
    painted = np.asarray(painted, bool)
    edges = np.flatnonzero(np.diff(painted.astype(int))) + 1
    starts = np.concatenate([[0], edges])
    lengths = np.diff(np.concatenate([starts, [painted.size]]))
    values = painted[starts]
    inner = slice(1, -1)  # the first and last runs are cut by the image border
    return lengths[inner][values[inner]].tolist(), lengths[inner][~values[inner]].tolist()


def test_road_channel_has_fill_solid_edges_and_dashed_separators():
    # Ego at d = 6.1 m on 4 lanes of 4 m: lines at d = 0, 4, 8, 12, 16 fall on columns
    # 44, 36, 28, 20, 12; the road (d in [0, 16)) spans columns 12..43. Beyond the centre line
    # (d = 16) the oncoming carriageway's first separator (d = 20) falls on column 4.
    obs = np.asarray(jitted(small_config())(make_state()))
    road = obs[:, :, 0]
    assert set(np.unique(road)) == {raster.OFF_ROAD, raster.LANE_LINE, raster.ROUTE_FILL}
    assert (road[:, 44] == raster.LANE_LINE).all() and (road[:, 12] == raster.LANE_LINE).all()
    assert (road[:, 45:] == raster.OFF_ROAD).all()
    assert (np.delete(road[:, :12], 4, axis=1) == raster.OFF_ROAD).all()
    assert set(road[:, 4]) == {raster.LANE_LINE, raster.OFF_ROAD}
    fill_cols = [c for c in range(13, 44) if c not in (20, 28, 36)]
    assert (road[:, fill_cols] == raster.ROUTE_FILL).all()
    for col in (20, 28, 36):
        assert set(road[:, col]) == {raster.LANE_LINE, raster.ROUTE_FILL}
        # Interior runs alternate 3 m on (6 px) and 2 m off (4 px).
        on, off = interior_runs(road[:, col] == raster.LANE_LINE)
        assert set(on) == {6} and set(off) == {4}
    # The separators' dashes are in phase along s for every lane.
    assert (road[:, 20] == road[:, 28]).all() and (road[:, 28] == road[:, 36]).all()


@pytest.mark.parametrize("mpp", [0.5, 0.25])
def test_broken_lines_are_3_m_on_and_2_m_off_at_the_raster_resolution(mpp):
    # Ego 0.5 px left of the separator d = 8 m, so the centre column holds it, heading along
    # the road; a window of 60 m along s inside one segment [70, 500) m.
    size = round(60.0 / mpp)
    config = HighwayConfig(bev=BEVConfig(size_px=size, meters_per_px=mpp))
    state = make_state(ego_pose=(130.0, 8.0 + 0.5 * mpp, 0.0))
    road = np.asarray(jitted(config)(state))[:, :, 0]
    column = road[:, size // 2]  # centre at d = 8 m exactly
    on, off = interior_runs(column == raster.LANE_LINE)
    assert len(on) >= 10
    assert {n * mpp for n in on} == {3.0} and {n * mpp for n in off} == {2.0}
    assert raster.DASH_ON_M == 3.0 and raster.DASH_OFF_M == 2.0 and raster.DASH_PERIOD_M == 5.0


def test_dash_phase_restarts_at_each_road_segment():
    # Segments [70, 134) and [134, 500) m. Pixel rows have s = 148.85 - 0.5 r at ego x = 133.1.
    # Ego carriageway (d = 4, column 36): dashes from each segment's start, so s in [130, 133)
    # then [134, 137): a 1-m gap just before the boundary. Oncoming (d = 20, column 4): from
    # each segment's end, 134 - s and 500 - s.
    state = make_state(ego_pose=(133.1, 6.1, 0.0), block_ends=[70.0, 134.0, 500.0])
    road = np.asarray(jitted(small_config())(state))[:, :, 0]
    s = 148.85 - 0.5 * np.arange(S)
    ego_side = np.where(s < 134.0, np.mod(s - 70.0, 5.0), np.mod(s - 134.0, 5.0)) < 3.0
    oncoming = np.where(s < 134.0, np.mod(134.0 - s, 5.0), np.mod(500.0 - s, 5.0)) < 3.0
    np.testing.assert_array_equal(road[:, 36] == raster.LANE_LINE, ego_side)
    np.testing.assert_array_equal(road[:, 4] == raster.LANE_LINE, oncoming)
    assert not ego_side[(s >= 133.0) & (s < 134.0)].any() and ego_side[np.isclose(s, 134.35)].all()


def test_oncoming_carriageway_draws_lines_only_beyond_the_centre_line():
    # Ego at d = 12.1 m, the left edge of 4 lanes of 3 m; column c holds d = 27.85 - 0.5 c.
    # Centre line d = 12 -> column 32; oncoming separators d = 15, 18, 21 -> columns 26, 20, 14;
    # its far edge d = 24 -> column 8; d = 27 (column 2) is no line.
    state = make_state(ego_pose=(100.1, 12.1, 0.0), lane_width=3.0)
    road = np.asarray(jitted(small_config())(state))[:, :, 0]
    for col in (32, 8):
        assert (road[:, col] == raster.LANE_LINE).all()
    for col in (26, 20, 14):
        assert set(road[:, col]) == {raster.LANE_LINE, raster.OFF_ROAD}
        on, off = interior_runs(road[:, col] == raster.LANE_LINE)
        assert set(on) == {6} and set(off) == {4}
    # Not filled: every other pixel left of the centre line is off-road.
    others = [c for c in range(32) if c not in (26, 20, 14, 8)]
    assert (road[:, others] == raster.OFF_ROAD).all()
    # The oncoming separators share one phase (from the segment's end), and differ from the
    # ego carriageway's (from the segment's start) here: 500 - s vs s - 70.
    assert (road[:, 26] == road[:, 20]).all() and (road[:, 20] == road[:, 14]).all()
    assert (road[:, 26] != road[:, 38]).any()

    # draw_oncoming=False: only the ego carriageway, the same pixels right of the centre line.
    without = np.asarray(jitted(small_config(draw_oncoming=False))(state))[:, :, 0]
    assert (without[:, :32] == raster.OFF_ROAD).all()
    np.testing.assert_array_equal(without[:, 32:], road[:, 32:])


def test_draw_oncoming_must_be_a_bool():
    with pytest.raises((TypeError, ValueError), match="draw_oncoming"):
        BEVConfig(draw_oncoming="yes")


def test_road_channel_ends_where_the_road_ends():
    obs = np.asarray(jitted(small_config())(make_state(ego_pose=(5.1, 6.1, 0.0))))
    # Rows with forward < -5.1 m lie before s = 0: rows whose centre f = 15.75 - 0.5 r < -5.1.
    assert (obs[42:, :, 0] == 0).all() and (obs[:42, 12:45, 0] > 0).all()


def test_draw_past_end_continues_the_road_beyond_its_end_and_nothing_else():
    # The road ends 10.1 m ahead of the ego: rows whose centre f = 15.75 - 0.5 r >= 10.1 (r <= 11).
    state = make_state(ego_pose=(489.9, 6.1, 0.0))
    ends = np.asarray(jitted(small_config())(state))
    goes_on = np.asarray(jitted(small_config(draw_past_end=True))(state))
    assert (ends[:12, :, 0] == raster.OFF_ROAD).all() and (ends[12:, 12:45, 0] > 0).all()
    # Past the end the road looks as it does before it: rows 0-11 as rows 20-31 (10 m = 20 rows
    # before them, the dash period's multiple), fill and lines alike.
    np.testing.assert_array_equal(goes_on[:12, :, 0], goes_on[20:32, :, 0])
    np.testing.assert_array_equal(goes_on[12:], ends[12:])
    np.testing.assert_array_equal(goes_on[..., 1:], ends[..., 1:])
    with pytest.raises((TypeError, ValueError), match="draw_past_end"):
        BEVConfig(draw_past_end=1)


def test_ego_history_dots_and_footprint_at_the_image_centre():
    history = np.array([[100.1 - 1.02 * k, 6.1] for k in range(9, -1, -1)])
    obs = np.asarray(jitted(small_config())(make_state(ego_history=history)))
    channel = obs[:, :, 1]
    dots = {(32 + 2 * k, 32) for k in range(10)}
    assert covered(channel == raster.EGO_DOT) == dots
    # Body 4.51 × 1.852 m: rows 27..36, columns 30..33, minus the dots drawn over it.
    assert covered(channel == raster.EGO_FOOTPRINT) == box(range(27, 37), range(30, 34)) - dots


def test_original_quirks_history_at_4_px_per_m_and_no_ego_body():
    history = np.array([[100.1 - 1.02 * k, 6.1] for k in range(9, -1, -1)])
    config = small_config(ego_history_px_per_m=4.0, draw_ego=False)
    obs = np.asarray(jitted(config)(make_state(ego_history=history)))
    # 1 m back = 4 rows; rows 64 and 68 fall outside the 64-pixel image.
    assert covered(obs[:, :, 1]) == {(32 + 4 * k, 32) for k in range(8)}
    assert set(np.unique(obs[:, :, 1])) == {0, raster.EGO_DOT}
    assert (obs[:, :, 0] == np.asarray(jitted(small_config())(make_state()))[:, :, 0]).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_the_numpy_per_pixel_reference_on_random_scenes(seed):
    config = small_config()
    state = random_scene(seed)
    obs = np.asarray(jitted(config)(state))
    expected = reference_bev(config, state)
    for ch in range(raster.NUM_CHANNELS):
        agreement = np.mean(obs[:, :, ch] == expected[:, :, ch])
        assert agreement >= 0.995, (ch, agreement)
    assert expected[:, :, 2:].any()  # the scene does put vehicles in the window


def test_window_and_dense_methods_give_the_same_image():
    config = small_config()
    for seed in (3, 4):
        state = random_scene(seed, n=40)
        window = np.asarray(jitted(config, "window")(state))
        dense = np.asarray(jitted(config, "dense")(state))
        np.testing.assert_array_equal(window, dense)


def test_quirk_options_match_the_reference():
    config = small_config(ego_history_px_per_m=4.0, draw_ego=False)
    state = random_scene(5)
    obs = np.asarray(jitted(config)(state))
    expected = reference_bev(config, state)
    assert np.mean(obs[:, :, 1] == expected[:, :, 1]) >= 0.995


@pytest.mark.parametrize("draw_oncoming", [True, False])
def test_road_channel_matches_the_reference_near_the_centre_line_and_block_ends(draw_oncoming):
    # Ego by the centre line, rotated, with the window over two block ends and the 10-m
    # entrance, so that the oncoming lines and every segment's dash phase are in view.
    config = small_config(draw_oncoming=draw_oncoming)
    for ego_pose in ((30.3, 11.2, 0.4), (95.7, 13.9, -0.3)):
        state = make_state(ego_pose=ego_pose, lane_width=3.3, block_ends=[70.0, 83.7, 111.2, 500.0])
        road = np.asarray(jitted(config)(state))[:, :, 0]
        expected = reference_bev(config, state)[:, :, 0]
        assert np.mean(road == expected) >= 0.995
        ego_only = reference_bev(small_config(draw_oncoming=False), state)[:, :, 0]
        assert (expected != ego_only).any() == draw_oncoming  # the oncoming lines are in view


def test_vmapped_render_equals_unbatched_renders():
    config = small_config()
    states = [random_scene(seed) for seed in (6, 7, 8)]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
    batched = np.asarray(jax.jit(jax.vmap(functools.partial(raster.render_bev, config)))(batch))
    for i, state in enumerate(states):
        np.testing.assert_array_equal(batched[i], np.asarray(jitted(config)(state)))


def test_the_window_holds_the_largest_footprint_at_any_rotation():
    config = small_config()
    length, width = raster.max_footprint_m(config)
    for heading in np.linspace(0.0, np.pi, 7):
        state = one_vehicle(3.37, -2.11, heading, lengths=[length], widths=[width])
        window = np.asarray(jitted(config, "window")(state))
        dense = np.asarray(jitted(config, "dense")(state))
        np.testing.assert_array_equal(window[:, :, 2], dense[:, :, 2])


def test_render_bev_rejects_an_unknown_method():
    with pytest.raises(ValueError, match="method"):
        raster.render_bev(small_config(), make_state(), method="fast")


# ---------------------------------------------------------------------------------------------
# With the real environment.


def test_highway_bev_observation_is_200_by_200_by_5_uint8():
    import envs

    env, params = envs.make("highway", observation="bev")
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    assert env.observation_shape == (200, 200, 5) and env.observation_dtype == jnp.uint8
    assert obs.shape == (200, 200, 5) and obs.dtype == jnp.uint8
    np.testing.assert_array_equal(obs, jitted(env.config)(state))
    # At reset the three traffic frames are the same pose.
    assert obs[:, :, 2].any()
    assert (obs[:, :, 2] == obs[:, :, 3]).all() and (obs[:, :, 3] == obs[:, :, 4]).all()


def test_traffic_channels_shift_by_one_frame_per_env_step():
    import envs

    env, params = envs.make("highway", observation="bev", bev={"size_px": S})
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(1), params)
    step = jax.jit(env.step)
    brake = jnp.array([0.0, -1.0])  # the ego starts at rest and stays there: the window is fixed
    changed = False
    for i in range(4):
        new_obs, new_state, *_ = step(jax.random.PRNGKey(i), state, brake, params)
        assert float(new_state.ego.x) == float(state.ego.x)
        new_obs, obs = np.asarray(new_obs), np.asarray(obs)
        np.testing.assert_array_equal(new_obs[:, :, 3], obs[:, :, 2])
        np.testing.assert_array_equal(new_obs[:, :, 4], obs[:, :, 3])
        changed |= bool((new_obs[:, :, 2] != obs[:, :, 2]).any())
        obs, state = new_obs, new_state
    assert changed  # the traffic did move, so the check above compared different frames
