"""Static configuration and traced parameters of the highway environment.

``HighwayConfig`` fixes everything that decides a shape or a code path (lanes, vehicle slots,
observation size, dt). It is hashable and validated at construction. ``EnvParams`` holds the values
that may be traced, vmapped or randomised (IDM/MOBIL gains, speeds, reward weights).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import validation

KMH = 1.0 / 3.6  # m/s per km/h

# The original's traffic vehicle types (length, width) in m and their spawn probabilities.
VEHICLE_TYPES = ((4.25, 1.7), (4.4, 1.85), (4.5, 1.86), (5.8, 2.3))
VEHICLE_TYPE_PROBS = (0.2, 0.3, 0.3, 0.2)

ObservationMode = Literal["vector", "bev", "both"]

# Longest road in m: float32 positions keep about 1 cm resolution up to here.
MAX_ROAD_LENGTH_M = 1e5


@dataclasses.dataclass(frozen=True)
class BEVConfig:
    """Bird's-eye-view raster geometry.

    Attributes:
        size_px: image height = width in pixels.
        meters_per_px: ground resolution of the road and traffic channels (m/px).
        ego_history_px_per_m: resolution of the ego-history channel; ``None`` draws it at the same
            scale as the other channels (the original draws it at 4 px/m: see ``reference``).
        draw_ego: draw the ego footprint in the history channel (the original never does).
        draw_oncoming: draw the oncoming carriageway's lane lines in the road channel (its
            broken separators and its solid far edge, beyond the centre line; lines only, no
            fill), as MetaDrive's BEV does. ``False`` draws only the ego carriageway's lines, as
            before this option existed (the dash rule of ``envs.raster`` applies either way).
        draw_past_end: draw the road (its fill and lines) on past the road's end, as if it
            went on. The episode ends at the arrival point, ``arrival_margin_m`` before the end,
            so nothing else changes; what changes is that the arrival point no longer looks like
            a dead end. MetaDrive draws the end (``False``); from 50 m before it, a 100-m
            window shows it, and an image agent that has learnt to keep off the road's edge
            stops in front of it. Straight highway only (the lane-graph scenarios refuse it).
    """

    size_px: int = 200
    meters_per_px: float = 0.5
    ego_history_px_per_m: float | None = None
    draw_ego: bool = True
    draw_oncoming: bool = True
    draw_past_end: bool = False

    def __post_init__(self):
        validation.check_int("BEVConfig", "size_px", self.size_px, lo=8)
        validation.check_number(
            "BEVConfig", "meters_per_px", self.meters_per_px, lo=0, lo_open=True, unit="m/px"
        )
        validation.check_number(
            "BEVConfig",
            "ego_history_px_per_m",
            self.ego_history_px_per_m,
            lo=0,
            lo_open=True,
            unit="px/m",
            allow_none=True,
        )
        validation.check_bool("BEVConfig", "draw_ego", self.draw_ego)
        validation.check_bool("BEVConfig", "draw_oncoming", self.draw_oncoming)
        validation.check_bool("BEVConfig", "draw_past_end", self.draw_past_end)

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
        ego_spawn_lane: lane index of the ego at reset, counted as ``ego_spawn_lane_from`` says;
            -1 draws it uniformly per episode.
        ego_spawn_lane_from: which road edge ``ego_spawn_lane`` counts from. "right": lane 0 is
            the rightmost lane (``envs.road``'s indexing). "left": lane 0 is the leftmost lane,
            next to the centre line, MetaDrive's convention; the ego then starts on lane
            ``num_lanes - 1 - ego_spawn_lane`` from the right. The two agree only when
            ``ego_spawn_lane`` is the middle lane (index 2 of 5 lanes). The default stays
            "right" so that committed results stay comparable.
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
    ego_spawn_lane_from: Literal["right", "left"] = "right"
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
        owner = "HighwayConfig"
        num = functools.partial(validation.check_number, owner)
        count = functools.partial(validation.check_int, owner)
        positive = dict(lo=0.0, lo_open=True)

        def fail(msg: str):
            raise ValueError(f"{owner}: {msg}")

        if isinstance(self.bev, dict):
            object.__setattr__(self, "bev", BEVConfig(**self.bev))
        validation.check_type(owner, "bev", self.bev, BEVConfig)
        object.__setattr__(
            self, "lane_counts", validation.check_int_tuple(owner, "lane_counts", self.lane_counts)
        )
        for name in ("lane_width_range_m", "block_length_range_m"):
            pair = validation.check_pair(owner, name, getattr(self, name), **positive, unit="m")
            object.__setattr__(self, name, pair)
        widest = max(width for _, width in VEHICLE_TYPES)
        if self.lane_width_range_m[0] < widest:
            fail(
                f"lane_width_range_m must not go below the widest vehicle ({widest} m, which "
                f"would not fit in its lane), got {self.lane_width_range_m}."
            )
        num("first_block_m", self.first_block_m, **positive, unit="m")
        count("num_blocks", self.num_blocks, lo=0)
        count("num_maps", self.num_maps, lo=0, what="an integer (0 = a fresh road every episode)")
        count("map_seed", self.map_seed, lo=0, hi=2**31 - 1)
        count("max_vehicles", self.max_vehicles, lo=1)
        num("traffic_density", self.traffic_density, lo=0.0, hi=1.0)
        num("spawn_start_m", self.spawn_start_m, lo=0.0, unit="m")
        num("spawn_range_m", self.spawn_range_m, lo=self.spawn_start_m, unit="m, >= spawn_start_m")
        longest = max(length for length, _ in VEHICLE_TYPES)
        num(
            "slot_spacing_m",
            self.slot_spacing_m,
            lo=longest,
            lo_open=True,
            unit=f"m: the longest vehicle is {longest} m long, closer slots spawn overlapping cars",
        )
        num("dt", self.dt, **positive, unit="s")
        lanes = min(self.lane_counts)
        count(
            "ego_spawn_lane",
            self.ego_spawn_lane,
            lo=-1,
            hi=lanes - 1,
            what=f"an integer (-1: a random lane; the smallest lane count is {lanes})",
        )
        validation.check_choice(
            owner, "ego_spawn_lane_from", self.ego_spawn_lane_from, ("right", "left")
        )
        num("ego_spawn_s_m", self.ego_spawn_s_m, lo=0.0, unit="m")
        for name in ("ego_length_m", "ego_width_m", "wheelbase_m"):
            num(name, getattr(self, name), **positive, unit="m")
        num(
            "max_steer_rad",
            self.max_steer_rad,
            **positive,
            hi=math.pi / 2,
            hi_open=True,
            unit="rad",
        )
        num("steer_gain_rad", self.steer_gain_rad, **positive, unit="rad")
        num("accel_gain", self.accel_gain, **positive, unit="m/s²")
        num("ego_max_speed", self.ego_max_speed, **positive, unit="m/s")
        num("arrival_margin_m", self.arrival_margin_m, lo=0.0, unit="m")
        num("time_limit_speed", self.time_limit_speed, **positive, unit="m/s")
        validation.check_bool(owner, "timeout_is_terminal", self.timeout_is_terminal)
        count("ego_history_len", self.ego_history_len, lo=1)
        validation.check_choice(owner, "observation", self.observation, ("vector", "bev", "both"))
        count("num_nearest", self.num_nearest, lo=1)
        num("perception_range_m", self.perception_range_m, **positive, unit="m")
        if self.max_road_length_m > MAX_ROAD_LENGTH_M:
            fail(
                f"the longest road (first_block_m + num_blocks x block_length_range_m[1] = "
                f"{self.max_road_length_m:g} m) must be <= {MAX_ROAD_LENGTH_M:g} m, so that "
                "float32 positions stay accurate to a centimetre."
            )
        if self.max_road_length_m / self.time_limit_speed / self.dt > 2**31 - 1:
            fail(
                "the time limit (road length / time_limit_speed / dt steps) does not fit an "
                "int32; raise time_limit_speed or dt."
            )
        if (
            self.first_block_m <= self.ego_spawn_s_m + self.arrival_margin_m
            and self.num_blocks == 0
        ):
            fail("the road is too short for the ego to spawn before the arrival zone.")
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
    for its 5 m cars equals it only at standstill, see ``envs.traffic.idm_acceleration``),
    ``idm_time_headway`` T, ``idm_delta`` δ. ``idm_decel_max`` bounds braking.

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


# Largest magnitude of a reward weight: an episode's sum stays far from float32 overflow.
MAX_REWARD_WEIGHT = 1e6

_POSITIVE = dict(lo=0.0, lo_open=True)
# Allowed values of the ``EnvParams`` fields (see ``validate_params``); fields not listed here
# (and not reward weights) must be finite.
PARAM_BOUNDS: dict[str, dict] = {
    "idm_accel_max": dict(_POSITIVE, unit="m/s²"),
    "idm_decel_comfort": dict(_POSITIVE, unit="m/s²"),
    "idm_decel_max": dict(_POSITIVE, unit="m/s²"),
    "idm_min_gap": dict(lo=0.0, unit="m"),
    "idm_time_headway": dict(lo=0.0, unit="s"),
    "idm_delta": dict(_POSITIVE),
    "mobil_politeness": dict(lo=0.0, hi=1.0),
    "mobil_gain_threshold": dict(unit="m/s²"),
    "mobil_safe_braking": dict(_POSITIVE, unit="m/s²"),
    "mobil_period": dict(_POSITIVE, unit="s"),
    "lane_change_time": dict(_POSITIVE, unit="s"),
    "lane_change_max_lateral_speed": dict(_POSITIVE, unit="m/s"),
    # A body pivoting about its rear stays inside the road only while its length is at most the
    # lane change's distance constant (``envs.traffic.step_traffic``).
    "lane_change_min_length_m": dict(
        lo=max(length for length, _ in VEHICLE_TYPES),
        unit="m, at least the longest vehicle, or a turning body can cross a road edge",
    ),
    "lane_change_max_heading_rad": dict(_POSITIVE, hi=math.pi / 2, hi_open=True, unit="rad"),
    "lane_change_max_curvature": dict(_POSITIVE, unit="1/m"),
    "lane_speed_mean": dict(lo=0.0, unit="m/s"),
    "lane_speed_spread": dict(lo=0.0, unit="m/s"),
    "traffic_max_speed": dict(_POSITIVE, unit="m/s"),
    "progress_unit_m": dict(_POSITIVE, unit="m"),
}


def validate_params(params: EnvParams) -> EnvParams:
    """Check every field of ``params`` on the host; returns ``params`` unchanged.

    Each field may be a Python number or a scalar or batched array (every element is checked);
    tracers (inside ``jit``/``vmap``) are skipped, so the check belongs where parameters enter
    from the user (``envs.make``, experiment entry points), not inside traced code. Every value
    must be finite; accelerations, decelerations, δ, the MOBIL period, the lane-change time and
    lateral speed, the traffic speed limit and the progress unit > 0; the jam distance, the time
    headway and the lane speeds >= 0 with ``lane_speed_mean - lane_speed_spread >= 0``; the
    politeness in [0, 1]; reward weights within ±``MAX_REWARD_WEIGHT``.

    Raises:
        ConfigTypeError: ``params`` is not an ``EnvParams`` or a field is not numeric.
        ValueError: a field is non-finite or out of range (named, with the value).
    """
    validation.check_type("validate_params", "params", params, EnvParams)
    for field in dataclasses.fields(params):
        bounds = PARAM_BOUNDS.get(field.name, {})
        if field.name.startswith("reward_"):
            bounds = dict(lo=-MAX_REWARD_WEIGHT, hi=MAX_REWARD_WEIGHT)
        validation.check_array(
            "EnvParams", field.name, getattr(params, field.name), float32=True, **bounds
        )
    mean, spread = params.lane_speed_mean, params.lane_speed_spread
    if not isinstance(mean, jax.core.Tracer) and not isinstance(spread, jax.core.Tracer):
        slowest = np.asarray(mean, np.float64) - np.asarray(spread, np.float64)
        if np.any(slowest < 0):
            raise ValueError(
                "EnvParams.lane_speed_spread must be <= lane_speed_mean so that no lane's target "
                f"speed is negative, got mean {validation.describe(np.asarray(mean))} m/s and "
                f"spread {validation.describe(np.asarray(spread))} m/s."
            )
    return params


def default_params() -> EnvParams:
    """The default ``EnvParams`` as float32 arrays."""
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, jnp.float32), validate_params(EnvParams())
    )
