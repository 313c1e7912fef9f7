"""A rule-based expert driver for the roundabout and intersection, in control space.

The expert drives its route on the lane graph. It keeps a **target lane** and follows the
target lane's route chain (the lane, then ``route_next`` of destination class 0, twice): the
steering is the chain's curvature as feed-forward plus a heading controller onto the lane's
centre (the highway expert's, bounded by ``max_heading_rad``). Its speed is the minimum of IDM
against three things:

* **the vehicle ahead on its path**: every traffic vehicle whose body reaches into the ego's
  corridor (half the ego's width plus the vehicle's half extent across the path plus
  ``corridor_margin_m``) along the next ``scan_m`` of the target chain (and of the current lane
  while changing), merging and crossing vehicles included; the nearest is the leader, with its
  speed along the path;
* **curves**: on an arc of radius r the speed is capped at √(a_lat · r), approached with
  ``decel_comfort`` (the fastest speed from which the ego can still slow to every cap ahead),
  and above a cap ahead the ego brakes at least as hard as reaching it takes;
* **junctions**, read from the traffic's own yield tables (``envs.lanegraph.traffic_step.
  junction_view``). Within ``request_m`` of the next merge or crossing cluster of its chain the
  ego stops ``stop_margin_m`` short of it while
  1. a **committed holder** of a foe of its cluster chain (inside its cluster, or too close to
     it to stop comfortably) is predicted to come within ``conflict_margin_m`` of the ego: both
     are advanced ``conflict_steps`` × ``conflict_dt_s`` ahead, the holder at its speed along
     its own route lanes, the ego accelerating at ``accel_max`` along its chain but never
     faster than the curve caps allow, each body covered by three circles; uncommitted holders
     and requests stop for the ego once it covers its cluster (the traffic's rule), so they are
     not waited for; or
  2. out of courtesy, for at most ``patience_s`` of standing, a vehicle asking for a foe reaches
     it less than ``clear_gap_s`` after the ego would (its arrival read from the same planned
     path), unless the ego is on the ring (priority class 0) and the other enters it (class 1).

  Once inside its cluster (too late to stop before it) the ego still brakes at
  ``decel_comfort`` for a committed holder that rule 1 predicts it would meet, when braking
  keeps it clear: it then stands before the zone they share while the holder passes.

**Lane changes** pass slow traffic, MOBIL-like: on a settled ego, to a neighbour lane across a
broken line that still leads to the destination without another change (``route_lc`` 0) and is
not an edge lane of its road (their curbs are tight in the bends), when IDM behind that lane's
leader gains ``change_gain`` over the current lane, the gaps on it are safe
(``safe_gap_ahead_m`` plus ``safe_time_ahead_s`` times the ego's closing speed on the leader
there; ``safe_gap_behind_m`` plus ``safe_time_behind_s`` times the follower's closing speed)
and no cluster lies within ``change_room_m``. A lane whose route needs a change (``route_lc`` ≠
0) is left in that direction as soon as the gaps are safe, and the ego stops short of its end
until then. So is a lane whose centre line, within ``scan_m`` along its route, brings the
ego's body onto a prohibited line (``JunctionEnv.lane_touch_s``: a roundabout ring's outer
lane passing the start of an arm's yellow centre line), for a neighbour that does not; such
lanes are never chosen to pass. A change under way is given up, while the ego's centre is
still on its lane, when a gap on the target lane closes below half the safe one.

``expert_step`` is a pure function of one scene and the ``ExpertMemory`` (target lane, time
waited), vmap for many. Random action perturbations (``noise_std``) give demonstrations their
diversity, as on the highway.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from envs import ego as ego_lib
from envs import validation
from envs.junction import route as route_lib
from envs.junction.conflicts import foe_clusters, next_cluster
from envs.lanegraph.geometry import LINE_BROKEN, project_xp, wrap_to_pi
from envs.lanegraph.traffic_step import junction_view
from envs.neighbours import FAR_M
from envs.traffic import idm_acceleration

__all__ = [
    "ExpertInfo",
    "ExpertMemory",
    "JunctionExpertConfig",
    "Trace",
    "drive",
    "expert_action",
    "expert_step",
    "initial_memory",
]

SAMPLE_SPACING_M = 0.5  # path samples of the leader and curve scans, m
MOVING_SPEED = 1.0  # m/s: slower vehicles asking for a cluster are standing, not arriving


@dataclasses.dataclass(frozen=True)
class JunctionExpertConfig:
    """Settings of the junction expert (SI units).

    Attributes:
        desired_speed: IDM desired speed on straight road, m/s.
        lateral_accel_max: curve speed cap √(a · r), m/s².
        accel_max, decel_comfort, min_gap, time_headway, delta: the expert's IDM.
        preview_time_s: the lane's heading and curvature are read this far ahead (times the
            speed), s.
        lateral_gain: desired heading per metre of lateral error to the target lane (rad/m).
        max_heading_rad: largest heading relative to the lane while approaching its centre.
        heading_gain: steering angle per radian of heading error.
        corridor_margin_m: lateral margin of the corridor a vehicle must reach into to be on
            the ego's path, m.
        scan_m: path length ahead searched for leaders and curves, m.
        request_m: distance before a cluster from which the ego yields, m.
        stop_margin_m: the ego stops this far before a cluster it waits for, m.
        clear_gap_s: a vehicle asking for a foe cluster is waited for when it arrives there
            less than this after the ego would, s.
        conflict_dt_s, conflict_steps: the ego's and the committed holders' paths are
            predicted at this spacing (s) over this many instants.
        conflict_margin_m: a committed holder predicted closer than this to the ego's path
            (between the circles covering the two bodies) is waited for, m.
        commit_margin_m: a holder nearer its cluster than its comfortable stopping distance
            plus this is committed and waited for; one farther away stops for the ego, m.
        patience_s: after standing this long before a cluster the ego waits for holders only
            (the traffic then stops for it once it covers the cluster), s.
        change_gain: IDM acceleration a lane change must gain, m/s².
        change_room_m: no lane change with a cluster or the lane's end this close ahead, m.
        safe_gap_ahead_m, safe_gap_behind_m: bumper gaps needed on the target lane, m.
        safe_time_behind_s: extra gap behind per m/s of the follower's closing speed, s.
        safe_time_ahead_s: extra gap ahead per m/s the ego closes on the leader there, s.
        noise_std: standard deviation of the Gaussian perturbation of both action components.
    """

    desired_speed: float = 9.0
    lateral_accel_max: float = 2.5
    accel_max: float = 2.0
    decel_comfort: float = 3.0
    min_gap: float = 3.0
    time_headway: float = 1.0
    delta: float = 4.0
    preview_time_s: float = 0.3
    lateral_gain: float = 0.3
    max_heading_rad: float = 0.25
    heading_gain: float = 1.5
    corridor_margin_m: float = 0.4
    scan_m: float = 40.0
    request_m: float = 30.0
    stop_margin_m: float = 1.5
    clear_gap_s: float = 2.0
    conflict_dt_s: float = 0.5
    conflict_steps: int = 17
    conflict_margin_m: float = 1.5
    commit_margin_m: float = 3.0
    patience_s: float = 5.0
    change_gain: float = 0.3
    change_room_m: float = 25.0
    safe_gap_ahead_m: float = 6.0
    safe_gap_behind_m: float = 5.0
    safe_time_behind_s: float = 1.5
    safe_time_ahead_s: float = 1.5
    noise_std: float = 0.1

    def __post_init__(self):
        owner = "JunctionExpertConfig"
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "conflict_steps":
                validation.check_int(owner, f.name, value, lo=1)
                continue
            unit = _UNITS.get(f.name, "m")
            if f.name in _ZERO_OK:
                validation.check_number(owner, f.name, value, lo=0.0, unit=unit)
            else:
                validation.check_number(owner, f.name, value, lo=0.0, lo_open=True, unit=unit)


_UNITS = {
    "desired_speed": "m/s",
    **dict.fromkeys(("lateral_accel_max", "accel_max", "decel_comfort", "change_gain"), "m/s²"),
    **dict.fromkeys(
        ("time_headway", "preview_time_s", "clear_gap_s", "patience_s", "conflict_dt_s"), "s"
    ),
    "safe_time_behind_s": "s",
    "safe_time_ahead_s": "s",
    "lateral_gain": "rad/m",
    "max_heading_rad": "rad",
    "heading_gain": "rad/rad",
    "delta": "",
    "noise_std": "",
}
# Settings for which 0 is meaningful (off); every other one must be positive.
_ZERO_OK = (
    "noise_std",
    "corridor_margin_m",
    "preview_time_s",
    "clear_gap_s",
    "change_gain",
    "safe_time_behind_s",
    "safe_time_ahead_s",
)


def _idm(expert: JunctionExpertConfig, v, desired, gap, dv):
    return idm_acceleration(
        v,
        desired,
        gap,
        dv,
        accel_max=expert.accel_max,
        decel_comfort=expert.decel_comfort,
        min_gap=expert.min_gap,
        time_headway=expert.time_headway,
        delta=expert.delta,
    )


def _corridor_gap(c, expert, traffic, pts, heading, u, s_ego):
    """Bumper gap (m) to the nearest vehicle reaching into the corridor along ``pts`` (W, 2)
    ahead of ``s_ego``, and that vehicle's speed along the path (m/s)."""
    d2 = (traffic.x[:, None] - pts[None, :, 0]) ** 2 + (traffic.y[:, None] - pts[None, :, 1]) ** 2
    j = jnp.argmin(d2, axis=1)
    lateral = jnp.sqrt(jnp.take_along_axis(d2, j[:, None], axis=1)[:, 0])
    rel = traffic.heading - heading[j]
    across = 0.5 * (traffic.length * jnp.abs(jnp.sin(rel)) + traffic.width * jnp.abs(jnp.cos(rel)))
    along = u[j] - s_ego
    on = (
        traffic.valid
        & (lateral < 0.5 * c.ego_width_m + across + expert.corridor_margin_m)
        & (along > 0.0)
    )
    half = 0.5 * (
        c.ego_length_m
        + traffic.length * jnp.abs(jnp.cos(rel))
        + traffic.width * jnp.abs(jnp.sin(rel))
    )
    gap = jnp.where(on, along - half, FAR_M)
    i = jnp.argmin(gap)
    return gap[i], jnp.maximum(traffic.speed[i] * jnp.cos(rel[i]), 0.0)


def _lane_gaps(c, traffic, lane, s_ego):
    """Bumper gaps (m) ahead and behind ``s_ego`` on ``lane`` and the speeds of those vehicles."""
    on = traffic.valid & (traffic.lane == lane) & (lane >= 0)
    ds = traffic.s - s_ego
    half = 0.5 * (traffic.length + c.ego_length_m)
    ahead = jnp.where(on & (ds >= 0), ds - half, FAR_M)
    behind = jnp.where(on & (ds < 0), -ds - half, FAR_M)
    i, j = jnp.argmin(ahead), jnp.argmin(behind)
    return ahead[i], traffic.speed[i], behind[j], traffic.speed[j]


def _circles(xy, heading, length, width):
    """Three circle centres (..., 3, 2) along a body's axis and their radius (...): the body
    of ``length`` × ``width`` m lies inside them."""
    offset = 0.5 * jnp.maximum(length - width, 0.0)
    axis = jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)
    steps = jnp.asarray([-1.0, 0.0, 1.0])
    centres = xy[..., None, :] + steps[:, None] * (offset[..., None, None] * axis[..., None, :])
    radius = jnp.sqrt((0.5 * width) ** 2 + (offset / 2.0) ** 2)
    return centres, radius


class _Holders(NamedTuple):
    """The committed holders of foe clusters and the circles covering their predicted bodies."""

    relevant: jax.Array  # (N,) bool
    centres: jax.Array  # (N, T, 3, 2) m
    radius: jax.Array  # (N, T) m


def _committed_holders(env, expert, state, view, foes, times):
    """The holders of a foe cluster (``foes`` (Jc, F)) that are committed (inside their cluster
    or too close to it to stop comfortably), each advanced at its speed along its own route
    lanes to ``times`` (T,) s."""
    bank, m, traffic = env.bank, state.map_id, state.traffic
    braking = traffic.speed**2 / (2.0 * expert.decel_comfort) + expert.commit_margin_m
    committed = view.entered | (view.stop_dist < braking)
    holds = jnp.any(
        (view.held_chain[:, :, None, None] == foes[None, None]) & (foes[None, None] >= 0),
        axis=(1, 2, 3),
    )
    lanes, starts = jax.vmap(lambda lane, dest: route_lib.route_chain(bank, m, lane, dest))(
        jnp.maximum(traffic.lane, 0), traffic.dest
    )  # (N, 3)
    u = traffic.s[:, None] + traffic.speed[:, None] * times[None]  # (N, T)
    pts, heading, _, _ = jax.vmap(lambda ln, st, uu: route_lib.chain_pose(bank, m, ln, st, uu))(
        lanes, starts, u
    )
    centres, radius = _circles(pts, heading, traffic.length[:, None], traffic.width[:, None])
    return _Holders(traffic.valid & committed & holds, centres, radius)


def _meets(env, expert, holders, ego_path):
    """Whether a committed holder comes within ``conflict_margin_m`` of the ego driving
    ``ego_path`` (xy (T, 2) m, heading (T,) rad, at the holders' instants)."""
    c = env.config
    e_len = jnp.asarray(c.ego_length_m, jnp.float32)
    e_c, e_r = _circles(ego_path[0], ego_path[1], e_len, jnp.asarray(c.ego_width_m, jnp.float32))
    # (N, T, 3, 3) circle-pair distances.
    d = jnp.linalg.norm(holders.centres[:, :, :, None, :] - e_c[None, :, None, :, :], axis=-1)
    close = d < holders.radius[:, :, None, None] + e_r + expert.conflict_margin_m
    return jnp.any(holders.relevant[:, None, None, None] & close)


def _plan_path(expert, v0, offsets, caps, v_max, accel):
    """Distances (T,) m the ego covers at ``conflict_dt_s`` spacing from speed ``v0`` (m/s),
    changing speed at ``accel`` (m/s², negative to brake, never below 0) and never above
    ``v_max`` or the curve caps: at each instant at most the fastest speed from which it can
    still slow to every cap ahead (``caps`` (W,) m/s at path ``offsets`` (W,) m)."""
    dt = expert.conflict_dt_s

    def body(carry, _):
        u, v = carry
        # The limit at the end of the interval: every cap passed in it is one.
        room = offsets - u - v * dt
        reach = jnp.sqrt(caps**2 + 2.0 * expert.decel_comfort * jnp.maximum(room, 0.0))
        limit = jnp.minimum(jnp.min(jnp.where(offsets >= u, reach, FAR_M)), v_max)
        v_next = jnp.clip(v + accel * dt, 0.0, limit)
        return (u + 0.5 * (v + v_next) * dt, v_next), u

    _, u = jax.lax.scan(body, (jnp.zeros(()), v0), None, length=expert.conflict_steps)
    return u


def _must_wait(env, expert, state, view, nxt, foes, t_in, held, impatient):
    """Whether the ego waits before cluster ``nxt`` (its foes ``foes`` (Jc, F)), which it
    reaches in ``t_in`` s; ``held``: a committed holder would meet it if it went now
    (``_meets``); the other holders stop for the ego once it covers its cluster. An
    ``impatient`` ego waits for committed holders only."""
    m, traffic, tables = state.map_id, state.traffic, env.tables
    # Courtesy: wait for a vehicle asking for a foe that arrives first (the ring goes first).
    asks_foe = jnp.any(
        (view.next_cluster[:, None, None] == foes[None]) & (foes[None] >= 0), axis=(1, 2)
    )
    # Only a vehicle that is arriving: one standing at its stop line waits for another holder
    # (it has no grant), and the committed-holder test covers it once it is granted and goes.
    arriving = traffic.speed > MOVING_SPEED
    asking = traffic.valid & asks_foe & (view.granted < 0) & (view.stop_dist < FAR_M) & arriving
    t_other = jnp.maximum(view.stop_dist, 0.0) / jnp.maximum(traffic.speed, MOVING_SPEED)
    ring = tables.cluster_class[m, jnp.maximum(nxt, 0)] == 0
    other_class = tables.cluster_class[m, jnp.maximum(view.next_cluster, 0)]
    defer = ring & (other_class == 1)
    first = asking & ~defer & (t_other < t_in + expert.clear_gap_s) & ~impatient
    return (nxt >= 0) & (held | jnp.any(first))


def _change_gaps(expert, v, v_ahead, v_behind):
    """The bumper gaps (m) a lane change needs ahead of and behind the ego at speed ``v``, to
    vehicles at ``v_ahead`` and ``v_behind`` there (m/s)."""
    ahead = expert.safe_gap_ahead_m + expert.safe_time_ahead_s * (v - v_ahead)
    behind = expert.safe_gap_behind_m + expert.safe_time_behind_s * (v_behind - v)
    return ahead, behind


def _touch_ahead(env, expert, m, lane, s):
    """Whether driving the centre line of ``lane``'s route chain from ``s`` (m) touches a
    prohibited line within the next ``scan_m`` (``JunctionEnv.lane_touch_s``)."""
    lanes, starts = route_lib.route_chain(env.bank, m, lane)
    span = env.lane_touch_s[m, jnp.maximum(lanes, 0)]  # (3, 2) first, last
    first, last = starts + span[:, 0] - s, starts + span[:, 1] - s
    return jnp.any((lanes >= 0) & (last >= 0.0) & (first <= expert.scan_m))


def _change_lane(env, expert, state, lane, s, d, accel_here, near_cluster):
    """The lane to change to (``lane`` to stay) and whether the lane's route needs a change."""
    c, bank, m, ego, traffic = env.config, env.bank, state.map_id, state.ego, state.traffic
    safe_lane = jnp.maximum(lane, 0)
    need = bank.route_lc[m, 0, safe_lane].astype(jnp.int32)  # −1 left, +1 right, 0 none
    # A lane whose centre line touches a prohibited line ahead is left for a clear neighbour.
    escape = (need == 0) & (lane >= 0) & _touch_ahead(env, expert, m, safe_lane, s)
    settled = (jnp.abs(d) < 0.4) & (lane >= 0)
    room = bank.lane_len[m, safe_lane] - s
    xy = jnp.stack([ego.x, ego.y])
    best, best_gain = lane, jnp.asarray(expert.change_gain)
    for direction, neighbour, side in ((-1, bank.lane_left, 0), (1, bank.lane_right, 1)):
        cand = jnp.where(lane >= 0, neighbour[m, safe_lane], -1)
        safe_cand = jnp.maximum(cand, 0)
        broken = bank.lane_lines[m, safe_lane, side] == LINE_BROKEN
        routed = (bank.route_next[m, 0, safe_cand] >= 0) | (
            bank.lane_road[m, safe_cand] == bank.dest_road[m, 0]
        )
        no_more = bank.route_lc[m, 0, safe_cand] == 0
        # Optional changes keep off the road's edge lanes (their curbs are tight in the bends).
        inner = (bank.lane_lines[m, safe_cand, 0] == LINE_BROKEN) & (
            bank.lane_lines[m, safe_cand, 1] == LINE_BROKEN
        )
        s_c, _ = project_xp(jnp, bank.lane_kind[m, safe_cand], bank.lane_geom[m, safe_cand], xy)
        ahead, v_ahead, behind, v_behind = _lane_gaps(c, traffic, cand, s_c)
        need_ahead, need_behind = _change_gaps(expert, ego.speed, v_ahead, v_behind)
        safe = (ahead > need_ahead) & (behind > need_behind)
        accel_there = _idm(expert, ego.speed, expert.desired_speed, ahead, ego.speed - v_ahead)
        gain = accel_there - accel_here
        clear = ~_touch_ahead(env, expert, m, safe_cand, s_c)
        mandatory = (need == direction) | (escape & no_more & clear)
        optional = (need == 0) & no_more & inner & clear & (gain > best_gain) & ~near_cluster
        ok = (cand >= 0) & broken & routed & settled & safe & (room > 0.5 * expert.change_room_m)
        take = ok & (mandatory | optional)
        best = jnp.where(take, cand, best)
        best_gain = jnp.where(take, jnp.where(mandatory, FAR_M, gain), best_gain)
    return best.astype(jnp.int32), need != 0


class ExpertMemory(NamedTuple):
    """What the expert carries from one step to the next (each a scalar).

    Attributes:
        target_lane: int32 lane it drives in or changes into (−1: the ego's current lane).
        waited_s: how long it has stood waiting before the current cluster, s.
    """

    target_lane: jax.Array
    waited_s: jax.Array


def initial_memory() -> ExpertMemory:
    """The memory at the start of an episode."""
    return ExpertMemory(jnp.asarray(-1, jnp.int32), jnp.asarray(0.0, jnp.float32))


class ExpertInfo(NamedTuple):
    """Why the expert drives as it does this step (each a scalar).

    Attributes:
        waiting: it holds before a junction cluster for the traffic.
        leader_gap: bumper gap to the vehicle ahead on its path, m (FAR_M if none).
        desired_speed: its speed target after the curve caps, m/s.
        lane_end_stop: it stops short of a lane end for a route lane change.
    """

    waiting: jax.Array
    leader_gap: jax.Array
    desired_speed: jax.Array
    lane_end_stop: jax.Array


def expert_action(
    env: Any,
    expert: JunctionExpertConfig,
    state: Any,
    target_lane: jax.Array,
    key: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """One control action of the junction expert (``expert_step`` without its ``ExpertInfo``)."""
    action, target, _ = expert_step(env, expert, state, target_lane, key)
    return action, target


def expert_step(
    env: Any,
    expert: JunctionExpertConfig,
    state: Any,
    memory: ExpertMemory,
    key: jax.Array,
) -> tuple[jax.Array, ExpertMemory, ExpertInfo]:
    """One control action of the junction expert.

    Args:
        env: the ``JunctionEnv`` (``config``, ``bank``, ``tables``, ``traffic_config``).
        expert: expert settings (including the action perturbation).
        state: the current scene (one episode; vmap for batches).
        memory: the ``ExpertMemory`` of the previous step (``initial_memory()`` at the start).
        key: PRNG key for the perturbation.

    Returns:
        ``(action, memory, info)``: (2,) [steer, accel] in [-1, 1], the new memory and an
        ``ExpertInfo``.
    """
    c, bank, m, ego, traffic = env.config, env.bank, state.map_id, state.ego, state.traffic
    xy = jnp.stack([ego.x, ego.y])
    loc = route_lib.localize(bank, m, state.route_idx, xy, ego.heading)
    lane = loc.lane
    # The target lane follows the ego onto each new road.
    target_lane = memory.target_lane
    same_road = (
        bank.lane_road[m, jnp.maximum(target_lane, 0)] == bank.lane_road[m, jnp.maximum(lane, 0)]
    )
    target = jnp.where((target_lane >= 0) & same_road, target_lane, lane)
    changing = target != lane

    front_m = 0.5 * c.ego_length_m
    w = math.ceil(expert.scan_m / SAMPLE_SPACING_M)
    offsets = jnp.arange(w) * SAMPLE_SPACING_M

    def along(chain_lane):
        lanes, starts = route_lib.route_chain(bank, m, chain_lane)
        safe = jnp.maximum(chain_lane, 0)
        s_on, _ = project_xp(jnp, bank.lane_kind[m, safe], bank.lane_geom[m, safe], xy)
        u = s_on + offsets
        pts, heading, radius, _ = route_lib.chain_pose(bank, m, lanes, starts, u)
        return lanes, starts, s_on, u, pts, heading, radius

    lanes, starts, s_t, u, pts, heading, radius = along(target)
    gap, lead_v = _corridor_gap(c, expert, traffic, pts, heading, u, s_t)
    _, _, s_c, u_c, pts_c, heading_c, _ = along(lane)
    gap_c, lead_v_c = _corridor_gap(c, expert, traffic, pts_c, heading_c, u_c, s_c)
    use_c = changing & (gap_c < gap)
    gap, lead_v = jnp.where(use_c, gap_c, gap), jnp.where(use_c, lead_v_c, lead_v)

    # Curves: the fastest speed that can still slow to every cap ahead.
    caps = jnp.sqrt(expert.lateral_accel_max * jnp.minimum(radius, FAR_M))
    allowed = jnp.sqrt(caps**2 + 2.0 * expert.decel_comfort * offsets)
    desired = jnp.minimum(jnp.minimum(expert.desired_speed, jnp.min(allowed)), c.ego_max_speed)
    accel = _idm(expert, ego.speed, desired, gap, ego.speed - lead_v)
    # IDM only eases off above its desired speed; the deceleration that reaches every cap ahead
    # is applied as such, so the ego enters a bend at its cap instead of a lag behind it.
    over = caps < ego.speed
    reach = (jnp.minimum(caps, ego.speed) ** 2 - ego.speed**2) / (2.0 * (offsets + 1.0))
    accel = jnp.minimum(accel, jnp.min(jnp.where(over, reach, FAR_M)))

    # Junctions.
    front, rear = s_t + front_m, s_t - front_m
    nxt, lo, entered = next_cluster(env.tables, m, lanes, starts, front, rear)
    dist = lo - front - expert.stop_margin_m
    # The ego's path if it goes now (accelerating at accel_max under the curve caps) and if it
    # brakes now (at decel_comfort).
    times = jnp.arange(expert.conflict_steps) * expert.conflict_dt_s
    v_max = min(expert.desired_speed, c.ego_max_speed)
    go = _plan_path(expert, ego.speed, offsets, caps, v_max, expert.accel_max)
    brake = _plan_path(expert, ego.speed, offsets, caps, v_max, -expert.decel_comfort)
    go_path = route_lib.chain_pose(bank, m, lanes, starts, s_t + go)[:2]
    # When the go plan reaches the cluster (past the plan's end at its last speed).
    v_end = jnp.maximum((go[-1] - go[-2]) / expert.conflict_dt_s, MOVING_SPEED)
    t_in = jnp.where(
        lo - front <= go[-1],
        jnp.interp(lo - front, go, times),
        times[-1] + (lo - front - go[-1]) / v_end,
    )
    view = junction_view(traffic, bank, env.tables, m, config=env.traffic_config)
    foes = foe_clusters(env.tables, m, nxt)  # (Jc, F)
    impatient = memory.waited_s > expert.patience_s
    near = (nxt >= 0) & ~entered & (dist < expert.request_m)
    holders = _committed_holders(env, expert, state, view, foes, times)
    held = _meets(env, expert, holders, go_path)
    wait = near & _must_wait(env, expert, state, view, nxt, foes, t_in, held, impatient)
    # Inside its cluster the ego still yields to a committed holder it would meet if it went
    # on, when braking now keeps it clear (it stands before the shared zone).
    brake_path = route_lib.chain_pose(bank, m, lanes, starts, s_t + brake)[:2]
    inside = (nxt >= 0) & entered & held & ~_meets(env, expert, holders, brake_path)
    waited = jnp.where(wait, memory.waited_s + jnp.where(ego.speed < 0.5, c.dt, 0.0), 0.0)
    stop = _idm(expert, ego.speed, desired, jnp.maximum(dist, 0.0) + expert.min_gap, ego.speed)
    stop = jnp.where(dist < 0.5, -c.accel_gain, stop)
    accel = jnp.where(wait, jnp.minimum(accel, stop), accel)
    accel = jnp.where(inside, jnp.minimum(accel, -expert.decel_comfort), accel)
    wait = wait | inside

    # Lane changes (decided when settled on the target lane).
    near_cluster = (nxt >= 0) & (lo - s_t < expert.change_room_m) & ~entered
    new_target, needs_change = _change_lane(
        env, expert, state, target, s_t, loc.d, accel, near_cluster
    )
    # A change under way is given up while the ego's centre is still on its lane if the
    # target lane's gaps close below half the safe ones (a vehicle moved in or sped up there).
    ahead_t, v_ahead_t, behind_t, v_behind_t = _lane_gaps(c, traffic, target, s_t)
    need_ahead, need_behind = _change_gaps(expert, ego.speed, v_ahead_t, v_behind_t)
    abort = changing & (lane >= 0) & ((ahead_t < 0.5 * need_ahead) | (behind_t < 0.5 * need_behind))
    target = jnp.where(changing, jnp.where(abort, lane, target), new_target)
    # A lane whose route needs a change: stop short of its end until the change is made.
    end_dist = bank.lane_len[m, jnp.maximum(lane, 0)] - (s_c + front_m) - 2.0 * expert.stop_margin_m
    end_stop = _idm(
        expert, ego.speed, desired, jnp.maximum(end_dist, 0.0) + expert.min_gap, ego.speed
    )
    lane_end_stop = needs_change & (target == lane)
    accel = jnp.where(lane_end_stop, jnp.minimum(accel, end_stop), accel)

    # Steering: curvature feed-forward and a heading controller onto the target lane's centre.
    lanes_t, starts_t = route_lib.route_chain(bank, m, target)
    safe_t = jnp.maximum(target, 0)
    s_tt, d_tt = project_xp(jnp, bank.lane_kind[m, safe_t], bank.lane_geom[m, safe_t], xy)
    preview = jnp.reshape(s_tt + expert.preview_time_s * ego.speed, (1,))
    _, ref_heading, _, ref_curvature = route_lib.chain_pose(bank, m, lanes_t, starts_t, preview)
    correction = jnp.clip(
        -expert.lateral_gain * d_tt, -expert.max_heading_rad, expert.max_heading_rad
    )
    heading_error = wrap_to_pi(jnp, ref_heading[0] + correction - ego.heading)
    steer = jnp.arctan(c.wheelbase_m * ref_curvature[0]) + expert.heading_gain * heading_error
    action = jnp.stack([steer / c.steer_gain_rad, accel / c.accel_gain])
    noise = expert.noise_std * jax.random.normal(key, (2,))
    info = ExpertInfo(wait, gap, desired, lane_end_stop)
    memory = ExpertMemory(target.astype(jnp.int32), waited.astype(jnp.float32))
    return jnp.clip(action + noise, -1.0, 1.0), memory, info


class Trace(NamedTuple):
    """Per-step record of ``drive`` (leading axis: the step).

    Attributes:
        live: the episode had not ended before the step.
        speed: the ego's speed before the step, m/s.
        info: the expert's ``ExpertInfo`` of the step.
    """

    live: jax.Array
    speed: jax.Array
    info: ExpertInfo


def drive(
    env: Any,
    params: Any,
    expert: JunctionExpertConfig,
    state: Any,
    key: jax.Array,
    num_steps: int,
) -> tuple[Any, Trace]:
    """Let the expert drive one episode for ``num_steps`` simulation steps (``lax.scan``;
    vmap over states and keys for a batch). The scene freezes once the episode ends.

    Returns:
        ``(final, trace)``: the last scene and the per-step ``Trace``.
    """

    def body(carry, k):
        st, memory = carry
        act_key, step_key = jax.random.split(k)
        action, memory, info = expert_step(env, expert, st, memory, act_key)
        move = lambda e: ego_lib.bicycle_step(env.config, e, action)
        new = env.transition(step_key, st, move, params)[0]
        new = jax.tree.map(lambda a, b: jnp.where(st.done, a, b), st, new)
        return (new, memory), Trace(~st.done, st.ego.speed, info)

    (final, _), trace = jax.lax.scan(
        body, (state, initial_memory()), jax.random.split(key, num_steps)
    )
    return final, trace
