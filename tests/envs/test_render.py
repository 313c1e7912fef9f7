"""Tests of the RGB frames, episode files, the BEV channel sheet and the channel-sheet script."""

from __future__ import annotations

import functools
import sys

import imageio.v3 as iio
import jax
import numpy as np
import pytest

from envs import raster, render
from envs.highway.config import HighwayConfig
from experiments import save_bev_channels
from tests.envs.test_raster import ego_to_world, make_state, small_config

CONFIG = HighwayConfig()
# 400 px at 0.25 m/px: pixel centres at (200 - i - 0.5) * 0.25 m.
render_jit = jax.jit(
    render.render_rgb, static_argnums=0, static_argnames=("size_px", "meters_per_px")
)


def colour_at(frame: np.ndarray, r: int, c: int) -> tuple[int, int, int]:
    return tuple(int(v) for v in frame[r, c])


def test_render_rgb_draws_road_lines_traffic_and_ego_where_they_are():
    # Ego at d = 6.1 m on 4 lanes of 4 m; one car 10 m ahead.
    pose = ego_to_world((100.1, 6.1, 0.0), 10.1, 0.1)
    state = make_state(traffic_poses=np.tile([[pose]], (3, 1, 1)))
    frame = np.asarray(render_jit(CONFIG, state))
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    assert colour_at(frame, 200, 200) == render.EGO  # the ego's centre
    assert colour_at(frame, 160, 200) == render.TRAFFIC  # f = 9.875 m, l = -0.125 m
    assert all(colour_at(frame, r, 224) == render.LANE_LINE for r in range(400))  # right edge
    assert colour_at(frame, 300, 212) == render.ROAD  # d = 2.975 m, behind the ego
    assert colour_at(frame, 200, 399) == render.BACKGROUND  # 43 m to the right: off the road
    # The oncoming carriageway beyond the centre line (d = 16 m): lines only, on the background.
    assert all(colour_at(frame, r, 96) == render.LANE_LINE for r in range(400))  # d = 31.975
    assert colour_at(frame, 200, 104) == render.BACKGROUND  # d = 29.975 m, not filled


def test_render_rgb_draws_the_trajectory_over_the_scene():
    state = make_state()
    trajectory = np.array([[100.1 + 5.0 * k, 8.1, 0.0] for k in range(5)], np.float32)
    frame = np.asarray(render_jit(CONFIG, state, trajectory=trajectory))
    is_traj = np.all(frame == np.array(render.TRAJECTORY, np.uint8), axis=-1)
    rows, cols = np.nonzero(is_traj)
    # 2 m left (column 192), from f = 0 (row 200) to f = 20 m (row 120), without gaps.
    assert cols.min() >= 188 and cols.max() <= 196
    assert rows.min() >= 116 and rows.max() <= 203
    assert all(is_traj[r].any() for r in range(120, 200))
    without = np.asarray(render_jit(CONFIG, state))
    assert not np.all(without == np.array(render.TRAJECTORY, np.uint8), axis=-1).any()


def test_render_rgb_rejects_a_trajectory_without_xy_columns():
    with pytest.raises(ValueError, match="trajectory"):
        render.render_rgb(CONFIG, make_state(), trajectory=np.zeros((5,), np.float32))


def test_render_rgb_is_vmappable():
    states = [make_state(ego_pose=(50.0 + 10 * i, 6.1, 0.1 * i)) for i in range(2)]
    batch = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *states)
    fn = functools.partial(render.render_rgb, CONFIG, size_px=64, meters_per_px=0.5)
    batched = np.asarray(jax.jit(jax.vmap(fn))(batch))
    for i, state in enumerate(states):
        np.testing.assert_array_equal(batched[i], np.asarray(jax.jit(fn)(state)))


def test_write_episode_gif_writes_every_frame(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (24, 32, 3), dtype=np.uint8) for _ in range(3)]
    path = render.write_episode_gif(frames, tmp_path / "episode.gif", fps=5)
    back = iio.imread(path, index=None)
    assert back.shape[:3] == (3, 24, 32)


def test_write_episode_gif_rejects_non_image_frames(tmp_path):
    with pytest.raises(ValueError, match="frames"):
        render.write_episode_gif(np.zeros((3, 4)), tmp_path / "bad.gif")


def test_mp4_without_imageio_ffmpeg_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # makes the import fail
    frames = np.zeros((2, 16, 16, 3), np.uint8)
    with pytest.raises(ImportError, match="pip install imageio-ffmpeg"):
        render.write_episode_mp4(frames, tmp_path / "episode.mp4")
    with pytest.raises(ImportError, match="imageio-ffmpeg"):
        render.write_episode_gif(frames, tmp_path / "episode.mp4")


def test_bev_channels_png_saves_five_titled_panels(tmp_path):
    obs = np.asarray(jax.jit(functools.partial(raster.render_bev, small_config()))(make_state()))
    path = render.bev_channels_png(obs, tmp_path / "bev.png", title="test")
    image = iio.imread(path)
    assert image.shape[:2] == (340, 1500)
    assert len(render.BEV_CHANNEL_TITLES) == raster.NUM_CHANNELS
    with pytest.raises(ValueError, match="observation"):
        render.bev_channels_png(obs[:, :, :3], tmp_path / "bad.png")


def test_save_bev_channels_script_writes_the_png(tmp_path, capsys):
    out = tmp_path / "bev.png"
    save_bev_channels.main(["--out", str(out), "--steps", "2", "--size", "32", "--seed", "1"])
    assert out.exists() and iio.imread(out).shape[1] == 1500
    assert "(32, 32, 5) uint8" in capsys.readouterr().out
