"""The junction ahead of the ego as its vector observation and its expert see it.

The traffic's yield rule (``envs.lanegraph.traffic_step``) groups the conflict zones of a
junction into clusters; a vehicle bound for a cluster that crosses, merges into or diverges
from the ego's next one is a *foe*. The vector observation carries the ego's distance to its
next cluster and the ``num_conflicts`` foes nearest to theirs, so that a policy sees which of
the vehicles around it it must let pass (the nearest vehicles alone often do not show them;
``tests/envs/junction/test_conflicts.py`` counts how often). Every
feature is physical (positions, speeds, distances to the junction's zones along the map's
lanes); the traffic's grants, which the expert reads, are not in it.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from envs.lanegraph.traffic_step import junction_view
from envs.neighbours import FAR_M

__all__ = [
    "CONFLICT_FEATURES",
    "CONFLICT_RANGE_M",
    "EGO_CONFLICT_FEATURES",
    "conflict_features",
    "conflict_size",
    "foe_clusters",
    "next_cluster",
]

# Range R of the junction block, m: the ego's next cluster and the foes' are shown within R
# of their fronts. At the 6-lane intersection a foe that makes the expert wait can be 100 m
# from the ego (the perception range of the nearest vehicles is 50 m).
CONFLICT_RANGE_M = 100.0
# Per foe: present, dx / R, dy / R (ego frame), relative heading (rad), speed / v_max and the
# distance from its front to the foe cluster / R (0 inside it).
CONFLICT_FEATURES = 6
# The ego's distance from its front to its next cluster / R (1 if none within R) and whether
# its front is inside it.
EGO_CONFLICT_FEATURES = 2


def conflict_size(num_conflicts: int) -> int:
    """Length of the junction block of the vector observation (0 when ``num_conflicts`` is 0)."""
    return EGO_CONFLICT_FEATURES + CONFLICT_FEATURES * num_conflicts if num_conflicts else 0


def next_cluster(
    tables: Any,
    m: jax.Array,
    lanes: jax.Array,
    starts: jax.Array,
    front: jax.Array,
    rear: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The next cluster on a route chain (``envs.junction.route.route_chain``).

    Args:
        tables: the bank's ``TrafficTables``.
        m: map index.
        lanes, starts: (CHAIN_LANES,) the chain's lanes (−1 past its end) and their starts, m.
        front, rear: the body's front and rear in m along the chain.

    Returns:
        ``(cluster, start, entered)``: the first cluster whose end is ahead of ``rear`` (−1 if
        none), its start in m along the chain (FAR_M if none) and whether ``front`` is past it.
    """
    safe = jnp.maximum(lanes, 0)
    spans = tables.lane_cluster[m, safe]  # (L, Kc, 2)
    ids = jnp.where((lanes >= 0)[:, None], tables.lane_cluster_id[m, safe], -1)
    lo = (spans[..., 0] + starts[:, None]).ravel()
    hi = (spans[..., 1] + starts[:, None]).ravel()
    ids = ids.ravel()
    relevant = (ids >= 0) & (hi > rear)
    k = jnp.argmin(jnp.where(relevant, lo, FAR_M))
    has = jnp.any(relevant)
    return jnp.where(has, ids[k], -1), jnp.where(has, lo[k], FAR_M), has & (lo[k] < front)


def foe_clusters(tables: Any, m: jax.Array, cluster: jax.Array) -> jax.Array:
    """(Jc, F) int32: the foes of every cluster of the ego's chain from ``cluster`` (−1
    padding; all −1 when ``cluster`` is −1)."""
    chain = jnp.where(cluster >= 0, tables.chain_member[m, 0, jnp.maximum(cluster, 0)], -1)
    return jnp.where((chain >= 0)[:, None], tables.cluster_foe[m, jnp.maximum(chain, 0)], -1)


def _member(ids: jax.Array, foes: jax.Array) -> jax.Array:
    """Whether each of ``ids`` (...) is one of ``foes`` (Jc, F); −1 never is."""
    hit = (ids[..., None, None] == foes) & (foes >= 0)
    return jnp.any(hit, axis=(-2, -1)) & (ids >= 0)


def conflict_features(
    env: Any,
    state: Any,
    lanes: jax.Array,
    starts: jax.Array,
    s_on_lane: jax.Array,
) -> jax.Array:
    """The junction block of the vector observation, float32 of ``conflict_size(M)``.

    Args:
        env: the ``JunctionEnv`` (``config``, ``bank``, ``tables``, ``traffic_config``).
        state: one ``JunctionState``.
        lanes, starts: the route chain from the ego's lane (``route_chain``).
        s_on_lane: the ego's arc length on ``lanes[0]``, m.

    Returns:
        The ego's [distance to its next cluster / R, inside it], then the M =
        ``config.num_conflicts`` foes nearest to their foe cluster, within R =
        ``CONFLICT_RANGE_M`` of it and while the ego's next cluster is within R of the ego, each
        [present, dx / R, dy / R (ego frame), relative heading (rad), speed / v_max, distance /
        R]; absent slots 0. A foe is a vehicle whose next cluster, or a cluster it holds, is a
        foe of one of the ego's chain from its next cluster.
    """
    c, m, ego, traffic = env.config, state.map_id, state.ego, state.traffic
    r = CONFLICT_RANGE_M
    half = 0.5 * c.ego_length_m
    front = s_on_lane + half
    cluster, lo, entered = next_cluster(env.tables, m, lanes, starts, front, s_on_lane - half)
    ego_dist = jnp.where(cluster >= 0, jnp.clip((lo - front) / r, 0.0, 1.0), 1.0)
    ego_feat = jnp.stack([ego_dist, entered.astype(jnp.float32)])

    foes = foe_clusters(env.tables, m, cluster)
    view = junction_view(traffic, env.bank, env.tables, m, config=env.traffic_config)
    approaching = _member(view.next_cluster, foes)
    holding = jnp.any(_member(view.held_chain, foes), axis=-1)
    margin = env.traffic_config.stop_margin_m
    to_zone = jnp.where(view.entered, 0.0, jnp.maximum(view.stop_dist + margin, 0.0))
    dist = jnp.where(approaching, to_zone, jnp.where(holding, 0.0, FAR_M))
    # Only while the ego's own cluster is within R.
    visible = traffic.valid & (dist < r) & (lo - front < r)

    dx, dy = traffic.x - ego.x, traffic.y - ego.y
    cos, sin = jnp.cos(ego.heading), jnp.sin(ego.heading)
    dh = traffic.heading - ego.heading
    feats = jnp.stack(
        [
            jnp.ones_like(dx),
            (cos * dx + sin * dy) / r,
            (-sin * dx + cos * dy) / r,
            jnp.arctan2(jnp.sin(dh), jnp.cos(dh)),
            traffic.speed / c.ego_max_speed,
            dist / r,
        ],
        axis=-1,
    )
    k = min(c.num_conflicts, traffic.x.shape[0])
    _, nearest = jax.lax.top_k(-jnp.where(visible, dist, jnp.inf), k)
    feats = feats[nearest] * visible[nearest][:, None]
    if k < c.num_conflicts:
        feats = jnp.concatenate([feats, jnp.zeros((c.num_conflicts - k, CONFLICT_FEATURES))])
    return jnp.concatenate([ego_feat, feats.reshape(-1)]).astype(jnp.float32)
