"""Static configuration and traced parameters of the highway environment.

``HighwayConfig`` fixes everything that decides a shape or a code path (lanes, vehicle slots,
observation size, dt). It is hashable and validated at construction. ``EnvParams`` holds the values
that may be traced, vmapped or randomised (IDM/MOBIL gains, speeds, reward weights).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax.numpy as jnp
from flax import struct

KMH = 1.0 / 3.6  # m/s per km/h

# The original's traffic vehicle types (length, width) in m and their spawn probabilities.
VEHICLE_TYPES = ((4.25, 1.7), (4.4, 1.85), (4.5, 1.86), (5.8, 2.3))
VEHICLE_TYPE_PROBS = (0.2, 0.3, 0.3, 0.2)

ObservationMode = Literal["vector", "bev", "both"]


@dataclasses.dataclass(frozen=True)
class BEVConfig:
    """Bird's-eye-view raster geometry.

    Attributes:
        size_px: image height = width in pixels.
        meters_per_px: ground resolution of the road and traffic channels (m/px).
        ego_history_px_per_m: resolution of the ego-history channel; ``None`` draws it at the same
            scale as the other channels (the original draws it at 4 px/m: see ``reference``).
        draw_ego: draw the ego footprint in the history channel (the original never does).
    """

    size_px: int = 200
    meters_per_px: float = 0.5
    ego_history_px_per_m: float | None = None
    draw_ego: bool = True

    def __post_init__(self):
        if self.size_px < 8:
            raise ValueError(f"BEVConfig.size_px must be >= 8, got {self.size_px}.")
        if not self.meters_per_px > 0:
            raise ValueError(f"BEVConfig.meters_per_px must be > 0, got {self.meters_per_px}.")
        if self.ego_history_px_per_m is not None and not self.ego_history_px_per_m > 0:
            raise ValueError(
                "BEVConfig.ego_history_px_per_m must be > 0 or None, "
                f"got {self.ego_history_px_per_m}."
            )

    @property
    def range_m(self) -> float:
        """Side length of the square window in m."""
        return self.size_px * self.meters_per_px


@dataclasses.dataclass(frozen=True)
class HighwayConfig:
    """Static configuration of the highway (shapes, code paths, episode generation).

    Attributes:
        lane_counts: lane counts drawn uniformly per episode (the original: 4, 5 or 6).
        lane_width_range_m: lane width drawn uniformly per episode, (low, high) in m.
        first_block_m: length of the first block in m (the original's 70 m).
        num_blocks: straight blocks after the first one.
        block_length_range_m: each block's length, uniform (low, high) in m.
        num_maps: 0 draws a fresh road every episode; N > 0 draws every episode's road from a
            fixed set of N roads generated from ``map_seed`` (the original uses 5).
        map_seed: seed of the fixed map set.
        max_vehicles: traffic slots (padded arrays with a ``valid`` mask).
        traffic_density: fraction of spawn slots that receive a vehicle.
        spawn_range_m: traffic spawns in [spawn_start_m, spawn_range_m) along the road.
        spawn_start_m: first spawn slot position (the original skips the first 15 m).
        slot_spacing_m: spacing of spawn slots along each lane.
        dt: simulation step in s.
        ego_spawn_lane: lane index of the ego at reset; -1 draws it uniformly per episode.
        ego_spawn_s_m: longitudinal spawn position of the ego in m.
        ego_length_m, ego_width_m: ego body in m.
        wheelbase_m: ego kinematic-bicycle wheelbase in m.
        max_steer_rad: steering angle limit in rad.
        steer_gain_rad: steering angle per unit of the steer action (rad).
        accel_gain: acceleration per unit of the accel action (m/s²).
        ego_max_speed: ego speed limit in m/s.
        arrival_margin_m: the ego arrives when within this distance of the road end.
        time_limit_speed: the time limit is route length / this speed (m/s).
        timeout_is_terminal: report the time limit as ``terminated`` (the original's choice)
            instead of ``truncated``.
        ego_history_len: number of past ego positions kept (BEV channel 1).
        observation: "vector", "bev" or "both".
        num_nearest: vehicles in the vector observation.
        bev: raster geometry.
        perception_range_m: vehicles farther than this are not seen by the vector observation
            nor counted by the passed-cars bookkeeping (the original's 50 m lidar).
    """

    lane_counts: tuple[int, ...] = (4, 5, 6)
    lane_width_range_m: tuple[float, float] = (3.0, 4.5)
    first_block_m: float = 70.0
    num_blocks: int = 10
    block_length_range_m: tuple[float, float] = (40.0, 80.0)
    num_maps: int = 0
    map_seed: int = 0
    max_vehicles: int = 64
    traffic_density: float = 0.3
    spawn_range_m: float = 200.0
    spawn_start_m: float = 15.0
    slot_spacing_m: float = 10.0
    dt: float = 0.1
    ego_spawn_lane: int = 2
    ego_spawn_s_m: float = 5.0
    ego_length_m: float = 4.51
    ego_width_m: float = 1.852
    wheelbase_m: float = 2.5
    max_steer_rad: float = 0.5
    steer_gain_rad: float = 0.4
    accel_gain: float = 4.0
    ego_max_speed: float = 10.0
    arrival_margin_m: float = 5.0
    time_limit_speed: float = 4.0
    timeout_is_terminal: bool = False
    ego_history_len: int = 10
    observation: ObservationMode = "vector"
    num_nearest: int = 8
    bev: BEVConfig = BEVConfig()
    perception_range_m: float = 50.0

    def __post_init__(self):
        def fail(msg: str):
            raise ValueError(f"HighwayConfig: {msg}")

        if isinstance(self.bev, dict):
            object.__setattr__(self, "bev", BEVConfig(**self.bev))
        object.__setattr__(self, "lane_counts", tuple(int(n) for n in self.lane_counts))
        if not self.lane_counts or min(self.lane_counts) < 1:
            fail(f"lane_counts must be a non-empty tuple of counts >= 1, got {self.lane_counts}.")
        lo, hi = self.lane_width_range_m
        if not 0 < lo <= hi:
            fail(f"lane_width_range_m must satisfy 0 < low <= high, got {self.lane_width_range_m}.")
        lo, hi = self.block_length_range_m
        if not 0 < lo <= hi:
            fail(
                "block_length_range_m must satisfy 0 < low <= high, "
                f"got {self.block_length_range_m}."
            )
        if (
            self.first_block_m <= self.ego_spawn_s_m + self.arrival_margin_m
            and self.num_blocks == 0
        ):
            fail("the road is too short for the ego to spawn before the arrival zone.")
        if self.num_blocks < 0:
            fail(f"num_blocks must be >= 0, got {self.num_blocks}.")
        if self.first_block_m <= 0:
            fail(f"first_block_m must be > 0, got {self.first_block_m}.")
        if self.num_maps < 0:
            fail(f"num_maps must be >= 0 (0 = a fresh road every episode), got {self.num_maps}.")
        if self.max_vehicles < 1:
            fail(f"max_vehicles must be >= 1, got {self.max_vehicles}.")
        if not 0.0 <= self.traffic_density <= 1.0:
            fail(f"traffic_density must be in [0, 1], got {self.traffic_density}.")
        if self.slot_spacing_m <= 0:
            fail(f"slot_spacing_m must be > 0, got {self.slot_spacing_m}.")
        if self.spawn_range_m < self.spawn_start_m:
            fail(
                f"spawn_range_m ({self.spawn_range_m}) must be >= spawn_start_m "
                f"({self.spawn_start_m})."
            )
        if not self.dt > 0 or not math.isfinite(self.dt):
            fail(f"dt must be a finite number > 0 s, got {self.dt}.")
        if self.ego_spawn_lane < -1 or self.ego_spawn_lane >= min(self.lane_counts):
            fail(
                f"ego_spawn_lane must be -1 (random) or in [0, {min(self.lane_counts) - 1}] "
                f"(the smallest lane count is {min(self.lane_counts)}), got {self.ego_spawn_lane}."
            )
        for name in (
            "ego_length_m",
            "ego_width_m",
            "wheelbase_m",
            "ego_max_speed",
            "time_limit_speed",
            "accel_gain",
            "steer_gain_rad",
            "max_steer_rad",
        ):
            if not getattr(self, name) > 0:
                fail(f"{name} must be > 0, got {getattr(self, name)}.")
        if self.ego_history_len < 1:
            fail(f"ego_history_len must be >= 1, got {self.ego_history_len}.")
        if self.observation not in ("vector", "bev", "both"):
            fail(f"observation must be 'vector', 'bev' or 'both', got {self.observation!r}.")
        if self.num_nearest < 1:
            fail(f"num_nearest must be >= 1, got {self.num_nearest}.")
        if self.max_spawned > self.max_vehicles:
            fail(
                f"up to {self.max_spawned} vehicles can spawn ({self.slots_per_lane} slots per "
                f"lane x {self.max_lanes} lanes x density {self.traffic_density}) but "
                f"max_vehicles is {self.max_vehicles}; raise max_vehicles or lower "
                "traffic_density / spawn_range_m."
            )

    @property
    def max_lanes(self) -> int:
        """Largest lane count that can be drawn (fixes array shapes)."""
        return max(self.lane_counts)

    @property
    def slots_per_lane(self) -> int:
        """Number of spawn slots along one lane."""
        return math.floor((self.spawn_range_m - self.spawn_start_m) / self.slot_spacing_m) + 1

    @property
    def max_spawned(self) -> int:
        """Most vehicles a reset can spawn (on the largest lane count)."""
        return math.floor(self.max_lanes * self.slots_per_lane * self.traffic_density)

    @property
    def max_road_length_m(self) -> float:
        """Upper bound of the road length in m."""
        return self.first_block_m + self.num_blocks * self.block_length_range_m[1]

    def replace(self, **changes) -> HighwayConfig:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


@struct.dataclass
class EnvParams:
    """Traced environment parameters (SI units). Every field can be vmapped or randomised.

    IDM (Treiber et al. 2000), defaults as highway-env's ``IDMVehicle``: ``idm_accel_max`` is the
    comfortable acceleration a, ``idm_decel_comfort`` the comfortable deceleration b,
    ``idm_min_gap`` the jam distance s0 (bumper to bumper; highway-env's 10 m centre to centre
    for its 5 m cars), ``idm_time_headway`` T, ``idm_delta`` δ. ``idm_decel_max`` bounds braking.

    MOBIL (Kesting et al. 2007), defaults as highway-env: politeness p, acceleration-gain
    threshold, the safe braking b_safe imposed on the new follower, and the decision period.

    Lane changes follow a path in space, not in time (see ``envs.traffic.step_traffic``): the
    rear of the vehicle approaches the new lane centre with the distance constant
    ``max(speed x lane_change_time, lane_change_min_length_m)``, its heading is the path's slope,
    bounded by ``lane_change_max_heading_rad`` and by ``lane_change_max_lateral_speed / speed``, and
    turns by at most ``lane_change_max_curvature`` per metre travelled. A vehicle that stops mid
    change stops moving sideways. With ``lane_change_min_length_m`` at least the longest body
    length, no body crosses a road edge.

    Traffic target speeds: ``lane_speed_mean ± lane_speed_spread`` drawn per lane per episode
    (the original: 15 km/h ± 4 km/h).

    Reward weights are per event (see ``envs.highway.env`` for the terms).
    """

    idm_accel_max: float = 3.0  # m/s²
    idm_decel_comfort: float = 5.0  # m/s²
    idm_decel_max: float = 9.0  # m/s², hard braking limit
    idm_min_gap: float = 5.0  # m
    idm_time_headway: float = 1.5  # s
    idm_delta: float = 4.0
    mobil_politeness: float = 0.0
    mobil_gain_threshold: float = 0.2  # m/s²
    mobil_safe_braking: float = 2.0  # m/s²
    mobil_period: float = 1.0  # s
    lane_change_time: float = 1.0  # s, time constant of the lateral approach to the new lane
    lane_change_max_lateral_speed: float = 1.0  # m/s
    lane_change_min_length_m: float = 6.0  # m, shortest distance constant of a lane change
    lane_change_max_heading_rad: float = 0.25  # rad, largest heading off the lane
    lane_change_max_curvature: float = 0.2  # 1/m, heading change per metre travelled
    lane_speed_mean: float = 15.0 * KMH  # m/s
    lane_speed_spread: float = 4.0 * KMH  # m/s
    traffic_max_speed: float = 30.0  # m/s
    reward_progress: float = 1.0  # per 10 m of progress
    progress_unit_m: float = 10.0  # m
    reward_destination: float = 1.0
    reward_crash: float = -5.0
    reward_out_of_road: float = -5.0
    reward_pass_car: float = 0.1
    reward_timeout: float = 0.0


def default_params() -> EnvParams:
    """The default ``EnvParams`` as float32 arrays."""
    import jax

    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), EnvParams())
