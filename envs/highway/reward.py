"""Reward of the highway scene: the per-step terms and the passed-cars bookkeeping they need.

Reward per step (weights in ``EnvParams``), the sum of ``REWARD_TERMS``:
    progress      ``reward_progress`` x change of floor(distance along the road / 10 m)
                  (+1 for every 10 m gained, -1 when falling back below a multiple);
    destination   ``reward_destination`` on arrival without a crash;
    crash         ``reward_crash`` on an ego-traffic collision;
    out of road   ``reward_out_of_road`` when the ego footprint crosses a road edge;
    pass car      ``reward_pass_car`` x change in the number of vehicles counted as passed
                  (a vehicle counts once it has been ahead of the ego and is then behind it,
                  within ``perception_range_m``; it stops counting if it gets ahead again);
    timeout       ``reward_timeout`` when the time limit is reached.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.highway.config import EnvParams, HighwayConfig
from envs.highway.events import Events
from envs.highway.state import Ego, Traffic

REWARD_TERMS = ("progress", "destination", "crash", "out_of_road", "pass_car", "timeout")


def update_passed(config: HighwayConfig, ego: Ego, ego_s: jax.Array, traffic: Traffic) -> Traffic:
    """Passed-cars bookkeeping for the vehicles within ``perception_range_m`` of the ego.

    A vehicle seen ahead of the ego is remembered (``seen_ahead``); while seen, it counts as
    passed when it has been ahead and is now behind. Vehicles out of range keep their flags.

    Args:
        config: static config (perception range, m).
        ego: the ego (centre in world m).
        ego_s: () the ego's longitudinal position along the road, m.
        traffic: (N,) vehicles with their ``s`` in m and the flags of the previous step.

    Returns:
        ``traffic`` with updated ``seen_ahead`` and ``passed``, (N,) bool each.
    """
    dist = jnp.hypot(traffic.x - ego.x, traffic.y - ego.y)
    seen = traffic.valid & (dist <= config.perception_range_m)
    ahead = traffic.s > ego_s
    seen_ahead = traffic.seen_ahead | (seen & ahead)
    passed = jnp.where(seen, seen_ahead & ~ahead, traffic.passed)
    return traffic.replace(seen_ahead=seen_ahead, passed=passed)


def passed_count(traffic: Traffic) -> jax.Array:
    """() int32 number of vehicles counted as passed."""
    return jnp.sum(traffic.passed).astype(jnp.int32)


def progress_units(params: EnvParams, ego_s: jax.Array, start_s: jax.Array) -> jax.Array:
    """() int32 completed progress units: floor((ego_s - start_s) / ``progress_unit_m``)."""
    return jnp.floor((ego_s - start_s) / params.progress_unit_m).astype(jnp.int32)


def reward_terms(
    params: EnvParams, events: Events, units_gained: jax.Array, passed_gained: jax.Array
) -> dict[str, jax.Array]:
    """The reward terms of one step, name (``REWARD_TERMS``) → () float32.

    Args:
        params: traced reward weights.
        events: the step's events.
        units_gained: () int32 change of the completed progress units.
        passed_gained: () int32 change of the number of passed vehicles.
    """
    terms = {
        "progress": params.reward_progress * units_gained,
        "destination": params.reward_destination * events.arrived,
        "crash": params.reward_crash * events.crashed,
        "out_of_road": params.reward_out_of_road * events.out_of_road,
        "pass_car": params.reward_pass_car * passed_gained,
        "timeout": params.reward_timeout * events.timed_out,
    }
    return {k: jnp.asarray(v, jnp.float32) for k, v in terms.items()}
