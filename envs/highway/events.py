"""Episode events of the highway scene: collision, leaving the road, arrival and the time limit.

Pure functions of one scene (batch with ``jax.vmap``), evaluated after the ego and the traffic
have moved. A crash or leaving the road fails the episode; arriving ends it successfully only
without a failure on the same step; the time limit counts only when nothing else ended it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import road as road_lib
from envs.geometry import box_corners, boxes_overlap
from envs.highway.config import HighwayConfig
from envs.highway.state import Ego, Traffic
from envs.road import Road


class Events(NamedTuple):
    """What happened on one step, each a () bool.

    Attributes:
        crashed: the ego's box overlaps a valid traffic vehicle's box.
        out_of_road: a corner of the ego's box is beyond a road edge or before the road start.
        arrived: the ego reached the arrival zone without failing.
        timed_out: the time limit is reached and nothing else ended the episode.
    """

    crashed: jax.Array
    out_of_road: jax.Array
    arrived: jax.Array
    timed_out: jax.Array

    @property
    def failed(self) -> jax.Array:
        """() bool, crashed or left the road."""
        return self.crashed | self.out_of_road

    @property
    def done(self) -> jax.Array:
        """() bool, the episode ends on this step."""
        return self.failed | self.arrived | self.timed_out


def collides(config: HighwayConfig, ego: Ego, traffic: Traffic) -> jax.Array:
    """() bool, the ego's oriented box overlaps the box of a valid traffic vehicle.

    Args:
        config: static config (ego length and width, m).
        ego: the ego (centre in world m, heading in rad).
        traffic: (N,) traffic vehicles (centres in world m, headings in rad, sizes in m).
    """
    ego_box = jnp.stack(
        [
            ego.x,
            ego.y,
            ego.heading,
            jnp.float32(config.ego_length_m),
            jnp.float32(config.ego_width_m),
        ]
    )
    traffic_box = jnp.stack(
        [traffic.x, traffic.y, traffic.heading, traffic.length, traffic.width], axis=-1
    )
    return jnp.any(traffic.valid & boxes_overlap(ego_box[None], traffic_box))


def off_road(config: HighwayConfig, road: Road, ego: Ego) -> jax.Array:
    """() bool, a corner of the ego's box lies beyond a road edge or before the road start."""
    corners = box_corners(
        ego.x, ego.y, ego.heading, jnp.float32(config.ego_length_m), jnp.float32(config.ego_width_m)
    )
    corner_s, corner_d = road_lib.to_frenet(road, corners)
    right, left = road_lib.edges(road)
    return jnp.any(corner_d < right) | jnp.any(corner_d > left) | jnp.any(corner_s < 0)


def reached_end(config: HighwayConfig, road: Road, ego_s: jax.Array) -> jax.Array:
    """() bool, the ego centre at ``ego_s`` (m along the road) is in the arrival zone."""
    return ego_s >= road.length - config.arrival_margin_m


def time_limit_reached(step: jax.Array, time_limit: jax.Array, ended: jax.Array) -> jax.Array:
    """() bool, ``step`` (int32 steps taken) reached ``time_limit`` and nothing else ``ended``."""
    return (step >= time_limit) & ~ended


def detect(
    config: HighwayConfig,
    road: Road,
    ego: Ego,
    ego_s: jax.Array,
    traffic: Traffic,
    step: jax.Array,
    time_limit: jax.Array,
) -> Events:
    """The events of the scene after a step.

    Args:
        config: static config.
        road: the episode's road.
        ego: the ego after its move.
        ego_s: () its longitudinal position along the road, m.
        traffic: the traffic after its move.
        step: () int32 steps taken, this one included.
        time_limit: () int32 steps allowed.

    Returns:
        ``Events``.
    """
    crashed = collides(config, ego, traffic)
    out_of_road = off_road(config, road, ego)
    arrived = reached_end(config, road, ego_s) & ~out_of_road & ~crashed
    failed = crashed | out_of_road
    timed_out = time_limit_reached(step, time_limit, failed | arrived)
    return Events(crashed, out_of_road, arrived, timed_out)
