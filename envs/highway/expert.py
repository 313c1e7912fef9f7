"""A rule-based expert driver for the ego, in control space.

Car following by IDM towards a high desired speed, lane changes to overtake when the lane ahead
is blocked and a neighbour lane is free and safe, and a heading controller that steers onto the
target lane's centre. Random action perturbations give the demonstrations the diversity the
paper found necessary (without them the pretrained agent fails from compounding errors).

``expert_action`` is a pure function of one scene (vmap for many); the expert's only memory is
its target lane, carried by the caller. It lives beside the simulator, as a sim agent: it reads
the scene (``EnvState``) and the traffic models, nothing of the learning side.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from envs import road as road_lib
from envs import validation
from envs.highway.config import HighwayConfig
from envs.highway.state import EnvState
from envs.neighbours import lane_occupancy
from envs.traffic import idm_acceleration


@dataclasses.dataclass(frozen=True)
class RuleExpertConfig:
    """Settings of the rule-based expert (SI units).

    Attributes:
        desired_speed: IDM desired speed in m/s.
        accel_max, decel_comfort, min_gap, time_headway, delta: the expert's IDM.
        lookahead_m: a lane is "blocked" when its leader is closer than this.
        change_gain_m: a neighbour lane must offer this much more free distance ahead.
        safe_gap_ahead_m, safe_gap_behind_m: bumper gaps required in the target lane, plus
            ``safe_time_behind_s`` times the closing speed of the follower.
        safe_time_behind_s: s.
        lateral_gain: desired heading per metre of lateral error (rad/m).
        max_heading_rad: largest heading relative to the road while changing lanes.
        heading_gain: steering angle per radian of heading error.
        noise_std: standard deviation of the Gaussian perturbation of both action components.
    """

    desired_speed: float = 9.5
    accel_max: float = 3.0
    decel_comfort: float = 4.0
    min_gap: float = 4.0
    time_headway: float = 0.8
    delta: float = 4.0
    lookahead_m: float = 35.0
    change_gain_m: float = 10.0
    safe_gap_ahead_m: float = 8.0
    safe_gap_behind_m: float = 5.0
    safe_time_behind_s: float = 1.5
    lateral_gain: float = 0.25
    max_heading_rad: float = 0.25
    heading_gain: float = 1.2
    noise_std: float = 0.1

    def __post_init__(self):
        units = {"desired_speed": "m/s", "accel_max": "m/s²", "decel_comfort": "m/s²"}
        units.update(dict.fromkeys(("min_gap", "lookahead_m", "change_gain_m"), "m"))
        units.update(dict.fromkeys(("safe_gap_ahead_m", "safe_gap_behind_m"), "m"))
        units.update(time_headway="s", safe_time_behind_s="s", lateral_gain="rad/m")
        units.update(max_heading_rad="rad", heading_gain="rad/rad")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            unit = units.get(f.name)
            if f.name == "noise_std":
                validation.check_number("RuleExpertConfig", f.name, value, lo=0.0)
            else:
                hi = math.pi / 2 if f.name == "max_heading_rad" else None
                validation.check_number(
                    "RuleExpertConfig",
                    f.name,
                    value,
                    lo=0.0,
                    lo_open=True,
                    hi=hi,
                    hi_open=True,
                    unit=unit,
                )


def _lane_gaps(config: HighwayConfig, state: EnvState, lane: jax.Array):
    """Bumper gaps (m) and speeds of the nearest vehicles ahead and behind the ego in ``lane``."""
    road, t, ego = state.road, state.traffic, state.ego
    ego_s, _ = road_lib.to_frenet(road, jnp.stack([ego.x, ego.y]))
    occupied = lane_occupancy(road, t.d, t.width, t.lane, config.max_lanes)
    member = t.valid & occupied[:, jnp.clip(lane, 0, config.max_lanes - 1)]
    half = 0.5 * (t.length + config.ego_length_m)
    ds = t.s - ego_s
    ahead = jnp.where(member & (ds >= 0), ds - half, jnp.inf)
    behind = jnp.where(member & (ds < 0), -ds - half, jnp.inf)
    i_a, i_b = jnp.argmin(ahead), jnp.argmin(behind)
    return ahead[i_a], t.speed[i_a], behind[i_b], t.speed[i_b]


def expert_action(
    config: HighwayConfig,
    expert: RuleExpertConfig,
    state: EnvState,
    target_lane: jax.Array,
    key: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """One control action of the rule-based expert.

    Args:
        config: the environment's static config.
        expert: expert settings.
        state: the current scene.
        target_lane: () int32 lane the expert is driving in or changing into (-1 at the start
            of an episode: the ego's current lane).
        key: PRNG key for the perturbation.

    Returns:
        ``(action, target_lane)``: (2,) [steer, accel] in [-1, 1] and the updated target lane.
    """
    road, ego = state.road, state.ego
    ego_s, ego_d = road_lib.to_frenet(road, jnp.stack([ego.x, ego.y]))
    current = road_lib.lane_index(road, ego_d)
    target_lane = jnp.where(target_lane < 0, current, target_lane)

    def free_ahead(lane):
        gap, _, behind, v_behind = _lane_gaps(config, state, lane)
        closing = jnp.maximum(v_behind - ego.speed, 0.0)
        safe = (gap > expert.safe_gap_ahead_m) & (
            behind > expert.safe_gap_behind_m + expert.safe_time_behind_s * closing
        )
        exists = (lane >= 0) & (lane < road.num_lanes)
        return jnp.minimum(gap, 1e3), safe & exists

    # Decide only once settled in the target lane, so a change is completed once begun.
    settled = jnp.abs(ego_d - road_lib.lane_center(road, target_lane)) < 0.5
    here, _ = free_ahead(target_lane)
    left, left_ok = free_ahead(target_lane + 1)
    right, right_ok = free_ahead(target_lane - 1)
    blocked = here < expert.lookahead_m
    go_left = left_ok & (left > here + expert.change_gain_m)
    go_right = right_ok & (right > here + expert.change_gain_m)
    prefer_left = go_left & (~go_right | (left >= right))
    new_target = jnp.where(
        prefer_left, target_lane + 1, jnp.where(go_right, target_lane - 1, target_lane)
    )
    target_lane = jnp.where(settled & blocked, new_target, target_lane)

    # Longitudinal: IDM behind the nearer leader of the current and the target lane.
    gap_t, v_t, _, _ = _lane_gaps(config, state, target_lane)
    gap_c, v_c, _, _ = _lane_gaps(config, state, current)
    use_t = gap_t < gap_c
    gap = jnp.where(use_t, gap_t, gap_c)
    v_lead = jnp.where(use_t, v_t, v_c)
    gap = jnp.where(jnp.isfinite(gap), gap, 1e5)
    accel = idm_acceleration(
        ego.speed,
        expert.desired_speed,
        gap,
        ego.speed - v_lead,
        accel_max=expert.accel_max,
        decel_comfort=expert.decel_comfort,
        min_gap=expert.min_gap,
        time_headway=expert.time_headway,
        delta=expert.delta,
    )

    # Lateral: head towards the target lane centre, then steer onto that heading.
    error = road_lib.lane_center(road, target_lane) - ego_d
    desired_heading = jnp.clip(
        expert.lateral_gain * error, -expert.max_heading_rad, expert.max_heading_rad
    )
    heading = ego.heading - road_lib.heading_at(road, ego_s)
    steer_angle = expert.heading_gain * (desired_heading - heading)

    action = jnp.stack([steer_angle / config.steer_gain_rad, accel / config.accel_gain])
    action = action + expert.noise_std * jax.random.normal(key, (2,))
    return jnp.clip(action, -1.0, 1.0), target_lane.astype(jnp.int32)
