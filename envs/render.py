"""Pictures of highway scenes: RGB frames (JAX), episode GIF/MP4 files and BEV channel sheets.

``render_rgb`` is pure JAX and jittable (``config``, ``size_px`` and ``meters_per_px`` static), so a
whole episode of frames can be rendered inside a scan or under ``vmap``. It reuses the raster's
geometry (``envs.raster``): ego-centred, heading up, the ego's left on the image left. The file
writers are host-side NumPy / imageio / matplotlib code.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import raster
from envs.highway.config import HighwayConfig
from envs.highway.state import EnvState

# RGB colours of ``render_rgb``.
BACKGROUND = (196, 212, 186)
ROAD = (110, 110, 110)
LANE_LINE = (255, 255, 255)
TRAFFIC = (70, 140, 235)
EGO = (139, 18, 18)
TRAJECTORY = (20, 40, 190)

TRAJECTORY_SAMPLES_PER_SEGMENT = 32  # dots per trajectory segment, so the polyline reads as a line
TRAJECTORY_LINE_RADIUS_PX = 1  # polyline drawn (2r+1) px thick
TRAJECTORY_POINT_RADIUS_PX = 2  # waypoints drawn as (2r+1)-px squares

BEV_CHANNEL_TITLES = (
    "0: road & route",
    "1: ego history",
    "2: traffic t",
    "3: traffic t - 0.1 s",
    "4: traffic t - 0.2 s",
)


def _stamp(points: jax.Array, size_px: int, meters_per_px: float, radius_px: int) -> jax.Array:
    """(S, S) bool, a (2r+1)² square of pixels around each ego-frame point (P, 2) in m."""
    row = jnp.floor(size_px / 2 - points[:, 0] / meters_per_px).astype(jnp.int32)
    col = jnp.floor(size_px / 2 - points[:, 1] / meters_per_px).astype(jnp.int32)
    offsets = jnp.arange(-radius_px, radius_px + 1)
    rows = (row[:, None, None] + offsets[None, :, None]).repeat(offsets.size, axis=2)
    cols = (col[:, None, None] + offsets[None, None, :]).repeat(offsets.size, axis=1)
    inside = (rows >= 0) & (rows < size_px) & (cols >= 0) & (cols < size_px)
    # Out-of-image pixels go to index S, which is dropped; negative indices would wrap around.
    rows = jnp.where(inside, rows, size_px).ravel()
    cols = jnp.where(inside, cols, size_px).ravel()
    return jnp.zeros((size_px, size_px), bool).at[rows, cols].set(True, mode="drop")


def _paint(image: jax.Array, mask: jax.Array, colour: tuple[int, int, int]) -> jax.Array:
    return jnp.where(mask[..., None], jnp.asarray(colour, jnp.uint8), image)


def render_rgb(
    config: HighwayConfig,
    state: EnvState,
    *,
    trajectory: jax.Array | None = None,
    size_px: int = 400,
    meters_per_px: float = 0.25,
    road_image: jax.Array | None = None,
) -> jax.Array:
    """Top-down RGB frame of one scene, ego-centred with its heading up.

    Pure JAX; jit with ``jax.jit(render_rgb, static_argnums=0,
    static_argnames=("size_px", "meters_per_px"))`` or close over the static arguments.

    Args:
        config: static configuration (ego body size).
        state: one (unbatched) environment state.
        trajectory: optional (T, >=2) planned trajectory, columns 0 and 1 world x, y in m; drawn
            as a polyline with a square at each waypoint, over everything else.
        size_px: image side in pixels.
        meters_per_px: ground resolution, m/px (the default 400 px × 0.25 m/px spans 100 m, the
            BEV's window).
        road_image: (size_px, size_px, 3) uint8 background and road already drawn, for scenes
            whose road is not the highway's ``state.road`` (the lane-graph scenarios).

    Returns:
        (size_px, size_px, 3) uint8: background, grey road, white lane lines (edges solid,
        separators dashed), blue traffic at t, the ego in dark red, the trajectory in dark blue.
    """
    if trajectory is not None:
        trajectory = jnp.asarray(trajectory, jnp.float32)
        if trajectory.ndim != 2 or trajectory.shape[1] < 2:
            raise ValueError(
                f"render_rgb: trajectory must have shape (T, >=2) with world x, y in its first "
                f"two columns; got shape {trajectory.shape}."
            )
    ego_xy = jnp.stack([state.ego.x, state.ego.y])
    heading = state.ego.heading
    if road_image is None:
        on_road, on_line = raster.road_masks(state.road, ego_xy, heading, size_px, meters_per_px)

    traffic = state.traffic
    centres = raster.world_to_ego(ego_xy, heading, jnp.stack([traffic.x, traffic.y], axis=-1))
    window = raster.window_px(*raster.max_footprint_m(config), meters_per_px)
    cars = raster.draw_boxes(
        centres,
        traffic.heading - heading,
        traffic.length,
        traffic.width,
        traffic.valid,
        size_px,
        meters_per_px,
        window,
        1,
    )
    ego_body = raster.ego_footprint_mask(
        config.ego_length_m, config.ego_width_m, size_px, meters_per_px
    )

    if road_image is None:
        image = jnp.broadcast_to(jnp.asarray(BACKGROUND, jnp.uint8), (size_px, size_px, 3))
        image = _paint(image, on_road, ROAD)
        image = _paint(image, on_line, LANE_LINE)
    else:
        image = jnp.asarray(road_image, jnp.uint8)
    image = _paint(image, cars > 0, TRAFFIC)
    image = _paint(image, jnp.asarray(ego_body), EGO)

    if trajectory is not None:
        points = raster.world_to_ego(ego_xy, heading, trajectory[:, :2])  # (T, 2)
        t = jnp.linspace(0.0, 1.0, TRAJECTORY_SAMPLES_PER_SEGMENT, endpoint=False)[None, :, None]
        line = points[:-1, None, :] + t * (points[1:, None, :] - points[:-1, None, :])
        line = jnp.concatenate([line.reshape(-1, 2), points[-1:]], axis=0)
        image = _paint(
            image, _stamp(line, size_px, meters_per_px, TRAJECTORY_LINE_RADIUS_PX), TRAJECTORY
        )
        image = _paint(
            image, _stamp(points, size_px, meters_per_px, TRAJECTORY_POINT_RADIUS_PX), TRAJECTORY
        )
    return image


def _as_frames(frames: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] not in (1, 3, 4) or len(frames) == 0:
        raise ValueError(
            "frames must be a non-empty sequence of (H, W, 3) uint8 images (or an array "
            f"(T, H, W, 3)); got an array of shape {frames.shape}."
        )
    return frames.astype(np.uint8)


def write_episode_gif(
    frames: Sequence[np.ndarray] | np.ndarray, path: str | os.PathLike, fps: float = 10.0
) -> str:
    """Write frames as a looping GIF.

    Args:
        frames: T frames (H, W, 3) uint8, e.g. from ``render_rgb`` (a (T, H, W, 3) array works).
        path: output file; a path ending in ``.mp4`` is written by ``write_episode_mp4``.
        fps: frames per second (the env's 0.1 s step plays in real time at 10).

    Returns:
        The path written, as a string. The file is replaced atomically.
    """
    import imageio.v3 as iio

    path = os.fspath(path)
    if path.lower().endswith(".mp4"):
        return write_episode_mp4(frames, path, fps)
    from asap_jax.io import write_bytes_atomic

    # Encoded in memory and renamed into place: a kill mid-write leaves the old file or none.
    data = iio.imwrite(
        "<bytes>", _as_frames(frames), extension=".gif", duration=1000.0 / fps, loop=0
    )
    write_bytes_atomic(path, data)
    return path


def write_episode_mp4(
    frames: Sequence[np.ndarray] | np.ndarray, path: str | os.PathLike, fps: float = 10.0
) -> str:
    """Write frames as an H.264 MP4 (needs ``imageio-ffmpeg``).

    Raises:
        ImportError: ``imageio-ffmpeg`` is not installed; the message says how to install it.
    """
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError as err:
        raise ImportError(
            "Writing MP4 needs imageio-ffmpeg, which is not installed: `pip install "
            "imageio-ffmpeg` (or `pip install asap-jax[video]`), or write a GIF with "
            "write_episode_gif(frames, 'episode.gif')."
        ) from err
    import imageio.v2 as iio2

    path = os.fspath(path)
    # libx264 needs even sides; macro_block_size=2 pads to the next even size at most.
    iio2.mimwrite(path, list(_as_frames(frames)), fps=fps, macro_block_size=2)
    return path


def bev_channels_png(
    obs: np.ndarray | jax.Array, path: str | os.PathLike, *, title: str | None = None
) -> str:
    """Save the five BEV channels side by side, each with its title (as the paper's Fig. 4).

    Args:
        obs: (S, S, 5) uint8 BEV observation from ``envs.raster.render_bev``.
        path: output PNG path.
        title: optional figure title.

    Returns:
        The path written, as a string.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    obs = np.asarray(obs)
    if obs.ndim != 3 or obs.shape[-1] != raster.NUM_CHANNELS:
        raise ValueError(
            f"bev_channels_png expects one (S, S, {raster.NUM_CHANNELS}) observation; "
            f"got shape {obs.shape}."
        )
    fig = Figure(figsize=(3.0 * raster.NUM_CHANNELS, 3.4), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, raster.NUM_CHANNELS)
    for ch, ax in enumerate(axes):
        ax.imshow(obs[:, :, ch], cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        ax.set_title(BEV_CHANNEL_TITLES[ch], fontsize=11)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = os.fspath(path)
    fig.savefig(path)
    return path
