"""Scripted drivers that prove the roundabout and intersection maps are drivable.

Both drivers follow a reference path along the ego's route (``route_paths``): on the host, per
map, the class-0 route lane chain is walked from the ego's spawn lane with ``route_next``
(``route_lc`` is 0 along every chain of the default banks, so the chain needs no lane change and
stays connected across lane-count changes), each lane is sampled every 0.5 m, a 30-m straight
extension is appended past the final lane's end (so look-ahead points exist near arrival), and
the polylines are padded to one static length. At run time the ego is projected on the points of
its route road and its two neighbours (``state.route_idx``, so a route that passes close to
itself, around a roundabout, cannot capture the wrong part) and the point a given arc length
further on is read. Everything is pure JAX: jit-able and vmap-able over states of different maps.

* ``pure_pursuit_action(env, paths, state)``: control space ``[steer, accel]``. Pure pursuit on
  the kinematic bicycle (wheelbase ``env.config.wheelbase_m``): curvature κ = 2·y_l / l_d² of the
  look-ahead point (y_l lateral in the ego frame, l_d its distance), steering angle
  atan(L·κ); a P controller on speed; both divided by the gains and clipped to [-1, 1].
* ``skill_action(skill_env, paths, state)``: skill space of ``asap_jax.skill_env.SkillEnv``.
  The path point one skill path length ahead (30 m for ``"reference"``, ``x_e`` = v_max·T·dt,
  10 m by default, for ``"paper"``) is taken in the ego frame; its lateral offset and the path
  heading there relative to the ego are the skill's end lateral offset and end heading, the end
  speed is the target speed (paper: end acceleration 0). The inverse of the action mapping
  (``reference.params_to_action`` / ``paper.to_unit``) gives the action, clipped to [-1, 1].

Tightest radii met (default banks, 5 maps, seed 0; route lane chain from ego spawn lane 2): the
roundabouts' entry/exit arcs reach 13.9 m (map 4), the intersections' turns 13.8 m (map 1). The
reference skill's smallest start radius is ~13.9 m (lat 5 m, yaw −30° over 30 m: 1/κ =
H² / (2·(3·lat + H·tan 30°))), so those bends sit at its limit; the paper skill's 10-m path
turns down to ~3.3 m. See ``tests/envs/junction/test_drivers.py`` for which driver arrives where.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.lanegraph.geometry import pose_xp

__all__ = [
    "POINT_SPACING_M",
    "RoutePaths",
    "lookahead_point",
    "nearest_index",
    "pure_pursuit_action",
    "route_chain",
    "route_paths",
    "skill_action",
    "skill_path_length",
]

POINT_SPACING_M = 0.5
EXTENSION_M = 30.0
ROUTE_WINDOW = 1  # route roads either side of the ego's searched for its projection


class RoutePaths(NamedTuple):
    """Dense route polylines of every bank map (device arrays, padded to P points).

    Attributes:
        xy: (M, P, 2) float32 points in m (padding repeats the last point).
        heading: (M, P) float32 path heading in rad.
        s: (M, P) float32 cumulative arc length in m (padding repeats the last value).
        route_idx: (M, P) int32 index in ``bank.ego_route`` of the road each point lies on (the
            extension and padding carry the final road's index).
        num: (M,) int32 valid points per map.
    """

    xy: jax.Array
    heading: jax.Array
    s: jax.Array
    route_idx: jax.Array
    num: jax.Array


def route_chain(bank: Any, map_id: int) -> list[int]:
    """Host: the class-0 route lane chain of map ``map_id`` from the ego's spawn lane.

    Raises:
        ValueError: the chain needs a lane change (``route_lc`` ≠ 0) before its end, does not
            reach the final road, or loops.
    """
    route_next = np.asarray(bank.route_next[map_id, 0])
    route_lc = np.asarray(bank.route_lc[map_id, 0])
    lane_road = np.asarray(bank.lane_road[map_id])
    final_road = int(lane_road[int(bank.final_lane[map_id])])
    lane = int(bank.ego_spawn_lane[map_id])
    chain = [lane]
    while int(route_next[lane]) >= 0:
        if int(route_lc[lane]) != 0:
            raise ValueError(f"map {map_id}: the route chain needs a lane change at lane {lane}.")
        lane = int(route_next[lane])
        if lane in chain:
            raise ValueError(f"map {map_id}: the route chain loops at lane {lane}.")
        chain.append(lane)
    if int(lane_road[lane]) != final_road:
        raise ValueError(
            f"map {map_id}: the route chain ends on road {lane_road[lane]}, not the final road "
            f"{final_road}."
        )
    return chain


def _map_polyline(bank: Any, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    kind = np.asarray(bank.lane_kind[m])
    geom = np.asarray(bank.lane_geom[m], np.float64)
    length = np.asarray(bank.lane_len[m], np.float64)
    lane_road = np.asarray(bank.lane_road[m])
    route = list(np.asarray(bank.ego_route[m, : int(bank.ego_route_num[m])]))
    pts, heads, ks = [], [], []
    for lane in route_chain(bank, m):
        n = max(int(np.ceil(length[lane] / POINT_SPACING_M)), 1)
        s = np.arange(n) * (length[lane] / n)
        xy, h = pose_xp(np, kind[lane], geom[lane], s, np.zeros_like(s))
        pts.append(xy)
        heads.append(h)
        ks.append(np.full(n, route.index(int(lane_road[lane]))))
    # The last lane's end, then the straight extension past it.
    end, h_end = pose_xp(np, kind[lane], geom[lane], np.array([length[lane]]), np.zeros(1))
    ext = np.arange(int(EXTENSION_M / POINT_SPACING_M) + 1) * POINT_SPACING_M
    u = np.array([np.cos(h_end[0]), np.sin(h_end[0])])
    pts.append(end + ext[:, None] * u[None])
    heads.append(np.full(ext.shape, h_end[0]))
    ks.append(np.full(ext.shape, ks[-1][-1]))
    xy, heading, k = np.concatenate(pts), np.concatenate(heads), np.concatenate(ks)
    return xy, np.arctan2(np.sin(heading), np.cos(heading)), k


def route_paths(env: Any) -> RoutePaths:
    """Host: the ``RoutePaths`` of every map of ``env.bank`` (a ``JunctionEnv`` or a wrapper)."""
    bank = env.bank
    polys = [_map_polyline(bank, m) for m in range(bank.num_maps)]
    p = max(len(xy) for xy, _, _ in polys)
    out = {"xy": [], "heading": [], "s": [], "route_idx": [], "num": []}
    for xy, heading, k in polys:
        seg = np.hypot(*np.diff(xy, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        pad = p - len(xy)
        out["xy"].append(np.pad(xy, ((0, pad), (0, 0)), mode="edge"))
        out["heading"].append(np.pad(heading, (0, pad), mode="edge"))
        out["s"].append(np.pad(s, (0, pad), mode="edge"))
        out["route_idx"].append(np.pad(k, (0, pad), mode="edge"))
        out["num"].append(len(xy))
    return RoutePaths(
        xy=jnp.asarray(np.stack(out["xy"]), jnp.float32),
        heading=jnp.asarray(np.stack(out["heading"]), jnp.float32),
        s=jnp.asarray(np.stack(out["s"]), jnp.float32),
        route_idx=jnp.asarray(np.stack(out["route_idx"]), jnp.int32),
        num=jnp.asarray(out["num"], jnp.int32),
    )


def nearest_index(paths: RoutePaths, map_id: jax.Array, route_idx: jax.Array, xy: jax.Array):
    """() int32 index of the path point nearest ``xy`` (2,) among those on route roads within
    ``ROUTE_WINDOW`` of ``route_idx`` (all points if none is)."""
    pts = paths.xy[map_id]
    near = jnp.abs(paths.route_idx[map_id] - route_idx) <= ROUTE_WINDOW
    near = jnp.where(jnp.any(near), near, True)
    dist = jnp.sum((pts - xy) ** 2, axis=-1)
    return jnp.argmin(jnp.where(near, dist, jnp.inf)).astype(jnp.int32)


def lookahead_point(
    paths: RoutePaths, map_id: jax.Array, route_idx: jax.Array, xy: jax.Array, distance: Any
) -> tuple[jax.Array, jax.Array]:
    """The path point ``distance`` m (arc length) past the projection of ``xy``.

    Returns:
        ``(point (2,), heading ())`` in world m / rad (clamped at the path's end).
    """
    i = nearest_index(paths, map_id, route_idx, xy)
    s = paths.s[map_id]
    j = jnp.clip(jnp.searchsorted(s, s[i] + distance), 0, s.shape[0] - 1)
    return paths.xy[map_id, j], paths.heading[map_id, j]


def _ego_frame(ego: Any, point: jax.Array) -> tuple[jax.Array, jax.Array]:
    dx, dy = point[0] - ego.x, point[1] - ego.y
    c, s = jnp.cos(ego.heading), jnp.sin(ego.heading)
    return c * dx + s * dy, -s * dx + c * dy


def _wrap(angle: jax.Array) -> jax.Array:
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def pure_pursuit_action(
    env: Any,
    paths: RoutePaths,
    state: Any,
    lookahead_m: float = 6.0,
    target_speed: float = 6.0,
    speed_gain: float = 1.0,
) -> jax.Array:
    """(2,) ``[steer, accel]`` in [-1, 1] of pure pursuit along the route path.

    Args:
        env: the control-space env (``config.wheelbase_m``, ``steer_gain_rad``, ``accel_gain``).
        paths: ``route_paths(env)``.
        state: the env state (one episode; vmap for batches).
        lookahead_m: look-ahead arc length l in m.
        target_speed: speed setpoint in m/s.
        speed_gain: P gain of the speed loop in 1/s.
    """
    c, ego = env.config, state.ego
    xy = jnp.stack([ego.x, ego.y])
    point, _ = lookahead_point(paths, state.map_id, state.route_idx, xy, lookahead_m)
    lx, ly = _ego_frame(ego, point)
    curvature = 2.0 * ly / jnp.maximum(lx**2 + ly**2, 1e-6)
    steer = jnp.arctan(c.wheelbase_m * curvature)
    accel = speed_gain * (target_speed - ego.speed)
    return jnp.clip(jnp.stack([steer / c.steer_gain_rad, accel / c.accel_gain]), -1.0, 1.0)


def skill_path_length(skill_env: Any) -> float:
    """Arc length in m along the route at which ``skill_action`` aims: the reference skill's
    fixed 30-m path, the paper skill's path endpoint x_e (its floor, v_max·T·dt by default)."""
    from asap_jax.skills import reference

    if skill_env.skill == "reference":
        return float(reference.PATH_LENGTH_M)
    if skill_env.skill == "paper":
        space = skill_env.space
        floor = space.min_path_length_m
        return float(floor if floor is not None else space.max_speed_mps * space.horizon * space.dt)
    raise ValueError(f"skill_action drives 'reference' or 'paper' skills, not {skill_env.skill!r}.")


def skill_action(
    skill_env: Any,
    paths: RoutePaths,
    state: Any,
    target_speed: float = 6.0,
    distance_m: float | None = None,
) -> jax.Array:
    """The skill action (3,) or (4,) in [-1, 1] whose path ends on the route path ahead.

    Args:
        skill_env: an ``asap_jax.skill_env.SkillEnv`` with ``skill`` "reference" or "paper".
        paths: ``route_paths(skill_env)``.
        state: the env state (one episode; vmap for batches).
        target_speed: end speed of the skill in m/s.
        distance_m: arc length ahead of the aim point; defaults to ``skill_path_length``.
    """
    from asap_jax.skills import paper, reference

    distance = skill_path_length(skill_env) if distance_m is None else distance_m
    ego = state.ego
    xy = jnp.stack([ego.x, ego.y])
    point, heading = lookahead_point(paths, state.map_id, state.route_idx, xy, distance)
    _, ly = _ego_frame(ego, point)
    yaw = _wrap(heading - ego.heading)
    speed = jnp.asarray(target_speed, jnp.float32)
    if skill_env.skill == "reference":
        theta = jnp.stack([ly, jnp.rad2deg(yaw), speed])
        return jnp.clip(reference.params_to_action(theta), -1.0, 1.0)
    theta = jnp.stack([ly, yaw, speed, jnp.zeros_like(speed)])
    return paper.to_unit(skill_env.space, theta)
