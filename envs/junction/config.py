"""Static settings of the roundabout and intersection scenarios (``JunctionConfig``).

The ego, its dynamics, the observation and the BEV use the highway's field names and meanings
(``envs.highway.config.HighwayConfig``), so the ego model (``envs.ego``), the raster
(``envs.raster``), ``asap_jax.skill_env.SkillEnv`` and the wrappers work on both. The road is a
fixed bank of lane-graph maps (``envs.lanegraph``) and traffic drives on it
(``envs.lanegraph.traffic``). Traced behaviour (IDM, MOBIL, reward weights) stays in
``EnvParams``; the roundabout's destination bonus is 0 and the intersection's +1, the original's
reward versions RV27 and RV215 (``scenario_params``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from envs import validation
from envs.highway.config import BEVConfig, EnvParams, HighwayConfig, ObservationMode
from envs.lanegraph.bank import SCENARIOS, Scenario

JunctionRule = Literal["yield", "none"]
ProgressRule = Literal["route", "lane"]
PROGRESS_RULES = ("route", "lane")
DESTINATION_BONUS = {"roundabout": 0.0, "intersection": 1.0}  # RV27, RV215
# Fields shared with the highway, validated by ``HighwayConfig`` itself.
_SHARED = (
    "lane_counts",
    "lane_width_range_m",
    "dt",
    "ego_length_m",
    "ego_width_m",
    "wheelbase_m",
    "max_steer_rad",
    "steer_gain_rad",
    "accel_gain",
    "ego_max_speed",
    "time_limit_speed",
    "timeout_is_terminal",
    "ego_history_len",
    "observation",
    "num_nearest",
    "bev",
    "perception_range_m",
)


@dataclasses.dataclass(frozen=True)
class JunctionConfig:
    """Static configuration of a lane-graph scenario (fixes shapes and the map bank).

    Attributes:
        scenario: "roundabout" (blocks "OSOS") or "intersection" ("XSXS").
        num_maps: maps in the bank (the original: 5, seeds 0-4); each episode draws one.
        map_seed: seed of the bank.
        lane_counts: first-block lane count drawn per map (ASAP-RL: 4, 5 or 6).
        lane_width_range_m: lane width drawn per map, (low, high) in m.
        max_vehicles: traffic slots; 0 takes the most any bank map spawns.
        traffic_density: MetaDrive's traffic density (vehicles per 10-m spawn slot).
        junction_rule: "yield" (traffic yields at merges and crossings, never overlaps) or
            "none" (MetaDrive 0.2.4: no yielding).
        dt: simulation step in s.
        ego_spawn_lane: ego lane on the entrance road, MetaDrive's index from the left.
        ego_length_m, ego_width_m, wheelbase_m, max_steer_rad, steer_gain_rad, accel_gain,
            ego_max_speed: the ego as in ``HighwayConfig`` (m, rad, m/s², m/s).
        time_limit_speed: the time limit is the route length (MetaDrive's ``navi_distance``)
            over this speed, m/s.
        timeout_is_terminal: report the time limit as ``terminated`` instead of ``truncated``.
        ego_history_len: past ego positions kept (BEV channel 1).
        observation: "vector", "bev" or "both".
        num_nearest: vehicles in the vector observation.
        num_conflicts: foes of the ego's next junction cluster in the vector observation
            (``envs.junction.conflicts``); 0 leaves the junction block out.
        bev: raster geometry (as the highway's).
        perception_range_m: vision range of the vector observation and passed-cars count, m.
        road_image_resolution_m: resolution of the pre-rendered road images of the BEV, m/px.
        event_every_steps: events are decided every this many simulation steps. 1 (default)
            decides crash, out of road, arrival and the time limit after every step. The skill
            horizon (10) reproduces the original's end-of-skill checks: a crash or an arrival at
            any step since the last check is latched and counts at the check, out of road and
            the time limit are read at the check only, and the episode ends only there.
        progress_rule: "route" (default): +1 per 10 m of distance along the route, per step.
            "lane" (the original): at every check, the distance gained since the previous check
            measured on the ego's current lane (both positions projected on it) is added up, and
            the reward is +1 per 10 m of that sum.
    """

    scenario: Scenario = "roundabout"
    num_maps: int = 5
    map_seed: int = 0
    lane_counts: tuple[int, ...] = (4, 5, 6)
    lane_width_range_m: tuple[float, float] = (3.0, 4.5)
    max_vehicles: int = 0
    traffic_density: float = 0.3
    junction_rule: JunctionRule = "yield"
    dt: float = 0.1
    ego_spawn_lane: int = 2
    ego_length_m: float = 4.51
    ego_width_m: float = 1.852
    wheelbase_m: float = 2.5
    max_steer_rad: float = 0.5
    steer_gain_rad: float = 0.4
    accel_gain: float = 4.0
    ego_max_speed: float = 10.0
    time_limit_speed: float = 4.0
    timeout_is_terminal: bool = False
    ego_history_len: int = 10
    observation: ObservationMode = "vector"
    num_nearest: int = 8
    num_conflicts: int = 4
    bev: BEVConfig = BEVConfig()
    perception_range_m: float = 50.0
    road_image_resolution_m: float = 0.25
    event_every_steps: int = 1
    progress_rule: ProgressRule = "route"

    def __post_init__(self):
        owner = "JunctionConfig"
        validation.check_choice(owner, "scenario", self.scenario, SCENARIOS)
        validation.check_choice(owner, "junction_rule", self.junction_rule, ("yield", "none"))
        validation.check_int(owner, "num_maps", self.num_maps, lo=1, hi=1000)
        validation.check_int(owner, "map_seed", self.map_seed, lo=0, hi=2**31 - 1)
        validation.check_int(owner, "max_vehicles", self.max_vehicles, lo=0, hi=4096)
        validation.check_int(
            owner,
            "event_every_steps",
            self.event_every_steps,
            lo=1,
            hi=1000,
            what="an integer number of simulation steps (the skill horizon reproduces the "
            "original's end-of-skill checks)",
        )
        validation.check_choice(owner, "progress_rule", self.progress_rule, PROGRESS_RULES)
        validation.check_int(owner, "num_conflicts", self.num_conflicts, lo=0, hi=64)
        validation.check_number(owner, "traffic_density", self.traffic_density, lo=0.0, hi=1.0)
        validation.check_number(
            owner,
            "road_image_resolution_m",
            self.road_image_resolution_m,
            lo=0.05,
            hi=2.0,
            unit="m/px",
        )
        if isinstance(self.bev, dict):
            object.__setattr__(self, "bev", BEVConfig(**self.bev))
        try:
            shared = HighwayConfig(**{name: getattr(self, name) for name in _SHARED})
        except ValueError as err:
            raise ValueError(str(err).replace("HighwayConfig", owner)) from err
        for name in _SHARED:  # normalised values (tuples, BEVConfig)
            object.__setattr__(self, name, getattr(shared, name))
        if self.bev.draw_past_end:
            raise ValueError(
                f"{owner}: bev.draw_past_end is for the straight highway only; the lane-graph "
                "road images end where their roads end (set it to False)."
            )
        validation.check_int(
            owner,
            "ego_spawn_lane",
            self.ego_spawn_lane,
            lo=0,
            hi=min(self.lane_counts) - 1,
            what=f"an integer (MetaDrive's index from the left; the fewest lanes is "
            f"{min(self.lane_counts)})",
        )


def scenario_params(config: JunctionConfig, params: EnvParams) -> EnvParams:
    """``params`` with the scenario's destination bonus (0 roundabout, +1 intersection)."""
    return params.replace(reward_destination=DESTINATION_BONUS[config.scenario])
