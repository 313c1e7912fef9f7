"""Gymnasium ids of the project, registered without importing the simulator.

``gymnasium.register`` takes the entry point as a string, so registering costs only the import of
Gymnasium; the simulator is imported by ``gymnasium.make``. ``import envs`` registers the highway
ids below, and ``import asap_jax`` adds the skill-space id:

    asap_jax/Highway-v0        control space [steer, accel], vector observation
    asap_jax/HighwayBEV-v0     control space [steer, accel], (200, 200, 5) uint8 BEV observation
    asap_jax/HighwaySkill-v0   paper skills (T = 10), vector observation (``import asap_jax``)
    asap_jax/Roundabout-v0     roundabout ("OSOS"), control space, vector observation
    asap_jax/RoundaboutBEV-v0  roundabout, control space, (200, 200, 5) uint8 BEV observation
    asap_jax/Intersection-v0   intersection ("XSXS"), control space, vector observation
    asap_jax/IntersectionBEV-v0 intersection, control space, (200, 200, 5) uint8 BEV observation

The junction ids take ``envs.make`` overrides as the highway's, e.g. ``num_maps=1`` or
``traffic_density=0.0``. ``register_highway_envs`` (called by ``import envs``) registers them too.
"""

from __future__ import annotations

from typing import Any

import gymnasium

ENTRY_POINT = "envs.gym_adapter:make_gym_env"
HIGHWAY_ID = "asap_jax/Highway-v0"
HIGHWAY_BEV_ID = "asap_jax/HighwayBEV-v0"
ROUNDABOUT_ID = "asap_jax/Roundabout-v0"
ROUNDABOUT_BEV_ID = "asap_jax/RoundaboutBEV-v0"
INTERSECTION_ID = "asap_jax/Intersection-v0"
INTERSECTION_BEV_ID = "asap_jax/IntersectionBEV-v0"
JUNCTION_IDS = {
    ROUNDABOUT_ID: ("roundabout", "vector"),
    ROUNDABOUT_BEV_ID: ("roundabout", "bev"),
    INTERSECTION_ID: ("intersection", "vector"),
    INTERSECTION_BEV_ID: ("intersection", "bev"),
}


def register_env(
    env_id: str, factory_path: str, *, force: bool = False, **kwargs: Any
) -> gymnasium.envs.registration.EnvSpec:
    """Register a Gymnasium id for a functional env built by ``factory_path``.

    Args:
        env_id: Gymnasium id, e.g. ``"asap_jax/HighwaySkill-v0"``.
        factory_path: ``"module:function"`` returning ``(env, params)``; called with ``kwargs``
            merged with those given to ``gymnasium.make``.
        force: register again over an existing id (otherwise an existing id is kept).
        **kwargs: default keyword arguments of the factory.

    Returns:
        The registered ``EnvSpec``.
    """
    if env_id in gymnasium.registry and not force:
        return gymnasium.spec(env_id)
    if env_id in gymnasium.registry:
        del gymnasium.registry[env_id]
    gymnasium.register(
        id=env_id, entry_point=ENTRY_POINT, kwargs={"factory": factory_path, **kwargs}
    )
    return gymnasium.spec(env_id)


def register_junction_envs() -> None:
    """Register the roundabout and intersection ids (``JUNCTION_IDS``: control space, vector or
    BEV observation)."""
    for env_id, (name, observation) in JUNCTION_IDS.items():
        register_env(env_id, "envs:make", name=name, observation=observation)


def register_highway_envs() -> None:
    """Register ``asap_jax/Highway-v0`` (vector obs), ``asap_jax/HighwayBEV-v0`` (BEV obs) and
    the junction ids (``register_junction_envs``; ``import envs`` calls only this function)."""
    register_env(HIGHWAY_ID, "envs:make", name="highway", observation="vector")
    register_env(HIGHWAY_BEV_ID, "envs:make", name="highway", observation="bev")
    register_junction_envs()
