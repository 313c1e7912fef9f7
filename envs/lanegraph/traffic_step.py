"""One step of traffic on the lane graph: leaders, junction grants, lane changes, motion.

``step_graph_traffic`` advances the traffic of one environment by ``config.dt`` (batch with
``jax.vmap``). In order:

1. **Scene.** Every vehicle is entered in a list sorted by (lane, s): on its lane, and during a
   lane change also on the lane it is leaving; the ego on the lanes its body overlaps. One stable
   sort (``envs.sorting.stable_argsort``) gives every leader and first-in-line query as a gather
   or a binary search (no N × N table of leaders).
2. **Leaders** (bumper gaps): the next entry on the own lane, else the first one on the next two
   route lanes; at a diverge also the first vehicle on the other branches while it is still in
   the diverge zone, and, inside one, the vehicles ahead on the sibling lanes.
3. **Junctions** (``junction_rule="yield"``). A vehicle without a grant whose front comes within
   ``lookahead_m`` of its next cluster asks for the cluster's chain (``TrafficTables.
   chain_member``). It gets the grant when it is first in line (no leader before the stop
   point), the chain's exit has room for it (the box rule), no foe of a chain member is held by a
   grant or covered by the ego, and its key (priority class, time to arrival, index) is below the
   keys of every request on those foes. A request that a holder blocks counts among those keys
   only once it has waited ``priority_age_s``: until then a foe that is free to cross goes first
   rather than leave the crossing idle. A vehicle asks only on its route lane and settled on its
   centre (until a lane change is done it stops at its lane end, and a grant would block its
   foes for nothing). Otherwise it stops ``stop_margin_m`` before the cluster
   (IDM behind a standing obstacle, and its advance is clamped there). A grant is held until the
   vehicle's next cluster is no longer in the chain, i.e. until its rear has left the chain.

   *No overlaps.* Two vehicles on different lanes can touch only inside foe clusters
   (``envs.lanegraph.zones``). Nobody enters a cluster without holding it: spawning keeps clear
   of clusters, lane changes keep clear of them, and the clamp stops a vehicle without a grant
   before them. Two foe chains are never held at once: a grant needs every foe unheld at the
   start of the step, and of two requests on foes in the same step only the lower key wins
   (each sees the other's key).

   *No circular wait.* A holder waits only for its leaders, never for a foe, and the box rule
   keeps a holder from entering a chain it could not leave; a vehicle without a grant waits for
   holders (which leave) or for a lower key (which gets its grant on this very step unless it is
   itself blocked by a holder). Routes end at the map's boundaries, so every queue drains; a
   blocked request older than ``priority_age_s`` keeps its place, so no one is overtaken for
   ever.
4. **Lane-end stop**: a vehicle that must still change lane for its route stops before its lane
   end (one changing left ``left_change_stop_m`` earlier, so two vehicles that must swap lanes
   never wait side by side).
5. **Lane changes**: mandatory ones (``route_lc``) need a safe gap; optional ones follow MOBIL
   (``envs.traffic.mobil_accepts``) across broken lines. Neither within ``lane_change_room_m``
   of a cluster or while holding a grant. Left changes on even steps, right ones on odd steps.
6. **Motion**: IDM (``envs.traffic.idm_acceleration``) with the minimum over every leader and
   stop; the advance is clamped so a front never passes a leader's rear or a stop point. s carries
   over into ``route_next`` at the lane end; a vehicle whose route ends (class 0 at the final
   road's end, class 1 out of the map at the start) leaves. The lateral offset relaxes toward
   the lane centre in time and the heading offset is its slope.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.fusion import materialize
from envs.highway.config import EnvParams
from envs.lanegraph.geometry import LINE_BROKEN, heading_xp, project_xp, wrap_to_pi
from envs.lanegraph.traffic import (
    KEY_INVALID,
    KEY_S_BITS,
    KEY_S_OFFSET_M,
    KEY_S_SCALE,
    GraphEgo,
    GraphTraffic,
    GraphTrafficConfig,
    _pose,
    _project,
    _world,
)
from envs.lanegraph.traffic_tables import TrafficTables
from envs.neighbours import FAR_M
from envs.sorting import stable_argsort
from envs.traffic import idm_from_params, mobil_accepts

CREEP_SPEED = 1.4  # m/s, lateral motion of a standing vehicle as if it crept at 5 km/h
EGO_LANES = 2  # lanes the ego is entered on (those its body overlaps, nearest first)
KEY_BIG = np.int32(2**31 - 1)  # host constant: no device at import


class LaneScene(NamedTuple):
    """Entries sorted by (lane, s); vehicle ids 0..N−1 and N for the ego.

    Attributes:
        key: (E,) int32 sorted keys (``KEY_INVALID`` for absent entries, last).
        lane, s, veh: (E,) sorted entry lane, s on that lane (m) and vehicle id.
        ok: (E,) bool, the entry exists.
        rank: (E,) sorted position of each unsorted entry.
        first_pos: (L,) sorted position of the first entry on each lane (E if none).
    """

    key: jax.Array
    lane: jax.Array
    s: jax.Array
    veh: jax.Array
    ok: jax.Array
    rank: jax.Array
    first_pos: jax.Array


def lane_key(lane: jax.Array, s: jax.Array) -> jax.Array:
    """int32 sort key of (lane, s): lane in the high bits, s at 3 cm resolution below."""
    q = jnp.clip(jnp.floor((s + KEY_S_OFFSET_M) * KEY_S_SCALE), 0, 2**KEY_S_BITS - 1)
    return (jnp.maximum(lane, 0).astype(jnp.int32) << KEY_S_BITS) + q.astype(jnp.int32)


def _scene(lane, s, veh, ok, num_lanes: int) -> LaneScene:
    e = lane.shape[0]
    key = jnp.where(ok, lane_key(lane, s), KEY_INVALID)
    order, rank = stable_argsort(key)
    sl, sok = lane[order], ok[order]
    safe_lane = jnp.where(sok, sl, num_lanes)
    first = (
        jnp.full((num_lanes + 1,), e, jnp.int32).at[safe_lane].min(jnp.arange(e, dtype=jnp.int32))
    )
    return LaneScene(key[order], sl, s[order], veh[order], sok, rank, first[:num_lanes])


def _entry(scene: LaneScene, p: jax.Array, lane: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(vehicle id or −1, s) of sorted position ``p`` if it is an entry on ``lane``."""
    e = scene.key.shape[0]
    pc = jnp.clip(p, 0, e - 1)
    hit = (p >= 0) & (p < e) & scene.ok[pc] & (scene.lane[pc] == lane) & (lane >= 0)
    return jnp.where(hit, scene.veh[pc], -1), scene.s[pc]


def _first_on(scene: LaneScene, lane: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The first entry on ``lane`` (−1 if none or ``lane`` is −1): (id, s)."""
    return _entry(scene, scene.first_pos[jnp.maximum(lane, 0)], lane)


def _first_after(scene: LaneScene, lane: jax.Array, s_from: jax.Array, me: jax.Array):
    """First entry on ``lane`` beyond ``s_from`` (m) that is not vehicle ``me``: (id or −1, s)."""
    p = jnp.searchsorted(scene.key, lane_key(lane, s_from), side="right")
    j, sj = _entry(scene, p, lane)
    j2, sj2 = _entry(scene, p + 1, lane)
    mine = j == me
    return jnp.where(mine, j2, j), jnp.where(mine, sj2, sj)


def _gather(values: jax.Array, idx: jax.Array, fill) -> jax.Array:
    return jnp.where(idx >= 0, values[jnp.maximum(idx, 0)], fill)


def _ego_entries(bank, map_id, ego: GraphEgo):
    """Lanes (EGO_LANES,) the ego's body overlaps (nearest centreline first), s on them, ok."""
    kinds, geoms = bank.lane_kind[map_id], bank.lane_geom[map_id]
    xy = jnp.broadcast_to(ego.xy, (kinds.shape[0], 2))
    s, d = project_xp(jnp, kinds, geoms, xy)
    heading = heading_xp(jnp, kinds, geoms, s)
    half_len, half_w = 0.5 * ego.length, 0.5 * ego.width
    length, width = bank.lane_len[map_id], bank.lane_width[map_id]
    near = (
        (kinds >= 0)
        & (jnp.abs(d) < 0.5 * width + half_w)
        & (s > -half_len)
        & (s < length + half_len)
        & (jnp.abs(wrap_to_pi(jnp, heading - ego.heading)) < 0.5 * jnp.pi)
    )
    score, lanes = jax.lax.top_k(jnp.where(near, -jnp.abs(d), -jnp.inf), EGO_LANES)
    return lanes.astype(jnp.int32), s[lanes], jnp.isfinite(score)


def _path_clusters(tables, m, path_lanes, path_offsets):
    """Clusters on the path lanes in path coordinates: (lo, hi, id), each (N, P·Kc), sorted."""
    safe = jnp.maximum(path_lanes, 0)
    spans = tables.lane_cluster[m, safe]  # (N, P, Kc, 2)
    ids = jnp.where((path_lanes >= 0)[..., None], tables.lane_cluster_id[m, safe], -1)
    lo = spans[..., 0] + path_offsets[..., None]
    hi = spans[..., 1] + path_offsets[..., None]
    n = path_lanes.shape[0]
    ok = ids >= 0
    return (
        jnp.where(ok, lo, FAR_M).reshape(n, -1),
        jnp.where(ok, hi, FAR_M).reshape(n, -1),
        ids.reshape(n, -1),
    )


def _holds(c, tables, m, state, paths, ids):
    """Next clusters and the holds on them, before this step's requests.

    Returns:
        ``(nxt, stop_dist, entered, granted, held_chain, member_rear, least_rear)``: per
        vehicle the next cluster on its path (−1 if none), the distance from its front to
        ``stop_margin_m`` before it (FAR_M if none), whether its front is inside it, its grant
        after releases (−1 if none), the clusters it holds (N, Jc) (−1 padding) and its rear in
        each one's lane coordinates (N, Jc), m (FAR_M where not on its path); per cluster
        (C + 1,) the least rear of its holders, m (FAR_M if unheld; the last entry is scratch).
    """
    num_c = tables.cluster_class.shape[1]
    valid, s, length, dest = state.valid, state.s, state.length, state.dest
    front, rear = s + 0.5 * length, s - 0.5 * length
    path_lanes, path_off = paths
    lo, hi, cid = _path_clusters(tables, m, path_lanes, path_off)
    # The next cluster: the first on the path the rear has not left.
    relevant = (cid >= 0) & (hi > rear[:, None])
    first = jnp.argmax(relevant, axis=1)
    has_next = jnp.any(relevant, axis=1) & valid
    nxt = jnp.where(has_next, cid[ids, first], -1)
    stop_dist = jnp.where(has_next, lo[ids, first] - front - c.stop_margin_m, FAR_M)
    entered = has_next & (lo[ids, first] < front)

    # Holds: a grant covers its chain until the next cluster leaves it. A vehicle inside a
    # cluster without a grant (none should be) holds the chain from there, to stay safe.
    granted = jnp.where(valid, state.granted, -1)
    held_chain = tables.chain_member[m, dest, jnp.maximum(granted, 0)]  # (N, Jc)
    still = jnp.any(held_chain == nxt[:, None], axis=1) & (nxt >= 0)
    granted = jnp.where((granted >= 0) & still, granted, -1)
    granted = jnp.where(entered & (granted < 0), nxt, granted)
    holding = granted >= 0
    held_chain = jnp.where(
        holding[:, None], tables.chain_member[m, dest, jnp.maximum(granted, 0)], -1
    )
    # Where each holder is within its held clusters: the least rear (m, in the cluster lane's
    # coordinates) over the holders of each cluster; −FAR_M for one held by the ego.
    member_lane = tables.cluster_lane[m, jnp.maximum(held_chain, 0)]  # (N, Jc)
    on_path = member_lane[..., None] == path_lanes[:, None, :]  # (N, Jc, P)
    offset = jnp.sum(jnp.where(on_path, path_off[:, None, :], 0.0), axis=-1)
    member_rear = jnp.where(jnp.any(on_path, axis=-1), rear[:, None] - offset, FAR_M)
    member_rear = jnp.where(held_chain >= 0, member_rear, FAR_M)
    least_rear = (
        jnp.full((num_c + 1,), FAR_M)
        .at[jnp.where(held_chain >= 0, held_chain, num_c)]
        .min(member_rear)
    )
    return nxt, stop_dist, entered, granted, held_chain, member_rear, least_rear


def _route_path(bank, m, state):
    """Each vehicle's path lanes [previous, own, next, the one after] (N, 4) (−1 where none)
    and where each starts relative to the own lane's start (N, 4), m."""
    valid, dest = state.valid, state.dest
    lane = jnp.maximum(state.lane, 0)
    lane_len = bank.lane_len[m, lane]
    n1 = jnp.where(valid, bank.route_next[m, dest, lane], -1)
    n2 = jnp.where(n1 >= 0, bank.route_next[m, dest, jnp.maximum(n1, 0)], -1)
    len_n1 = jnp.where(n1 >= 0, bank.lane_len[m, jnp.maximum(n1, 0)], 0.0)
    prev = jnp.where(valid, state.prev_lane, -1)
    len_prev = jnp.where(prev >= 0, bank.lane_len[m, jnp.maximum(prev, 0)], 0.0)
    path_lanes = jnp.stack([prev, jnp.where(valid, lane, -1), n1, n2], axis=1)
    path_off = jnp.stack([-len_prev, jnp.zeros_like(lane_len), lane_len, lane_len + len_n1], axis=1)
    return path_lanes, path_off


class JunctionView(NamedTuple):
    """What the yield rule knows of the traffic at the start of a step (``junction_view``).

    Attributes:
        next_cluster: (N,) int32 next cluster on each vehicle's path (−1 if none).
        stop_dist: (N,) distance from the front to ``stop_margin_m`` before it, m (FAR_M if
            none).
        entered: (N,) bool, the front is inside the next cluster.
        granted: (N,) int32 the cluster whose chain the vehicle holds (−1 if none).
        held_chain: (N, Jc) int32 the clusters each vehicle holds (−1 padding).
        member_rear: (N, Jc) its rear in each held cluster's lane coordinates, m (FAR_M where
            that lane is not on its path).
        least_rear: (C,) least rear of each cluster's holders in the cluster lane's
            coordinates, m (FAR_M if unheld): a cluster whose foe's ``cluster_foe_out`` is
            above it is blocked.
    """

    next_cluster: jax.Array
    stop_dist: jax.Array
    entered: jax.Array
    granted: jax.Array
    held_chain: jax.Array
    member_rear: jax.Array
    least_rear: jax.Array


def junction_view(
    state: GraphTraffic,
    bank: Any,
    tables: TrafficTables,
    map_id: jax.typing.ArrayLike,
    *,
    config: GraphTrafficConfig = GraphTrafficConfig(),
) -> JunctionView:
    """The traffic's next clusters and holds, as ``step_graph_traffic`` sees them (one env).

    A driver outside the traffic (the ego's expert) reads it to yield as the traffic does.
    """
    ids = jnp.arange(state.s.shape[0], dtype=jnp.int32)
    paths = _route_path(bank, map_id, state)
    *held, least_rear = _holds(config, tables, map_id, state, paths, ids)
    return JunctionView(*held, least_rear[:-1])


def _junctions(
    c, params, bank, tables, m, state, scene, paths, lead_gap, ego, ego_ent, ids, unsettled
):
    """Grants and stops of the yield rule: (new ``granted``, stop distance or FAR_M) per vehicle."""
    num_c = tables.cluster_class.shape[1]
    valid, v, length, dest = state.valid, state.speed, state.length, state.dest
    nxt, stop_dist, entered, granted, _, _, least_rear = _holds(c, tables, m, state, paths, ids)
    holding = granted >= 0
    if ego is not None:
        e_lane, e_s, e_ok = ego_ent
        spans = tables.lane_cluster[m, jnp.maximum(e_lane, 0)]  # (EGO_LANES, Kc, 2)
        half = 0.5 * ego.length
        over = (
            e_ok[:, None]
            & (spans[..., 0] < (e_s + half)[:, None])
            & (spans[..., 1] > (e_s - half)[:, None])
        )
        e_ids = tables.lane_cluster_id[m, jnp.maximum(e_lane, 0)]
        least_rear = least_rear.at[jnp.where(over & (e_ids >= 0), e_ids, num_c)].min(-FAR_M)
    least_rear = least_rear[:num_c]
    # A cluster is blocked while a holder of a foe has not yet passed the zones they share.
    foes = tables.cluster_foe[m]  # (C, F)
    live = (foes >= 0) & (least_rear[jnp.maximum(foes, 0)] < tables.cluster_foe_out[m])
    foe_held = jnp.any(live, axis=1)

    # Requests.
    chain = tables.chain_member[m, dest, jnp.maximum(nxt, 0)]  # (N, Jc)
    chain = jnp.where((nxt >= 0)[:, None], chain, -1)
    blocked = jnp.any(jnp.where(chain >= 0, foe_held[jnp.maximum(chain, 0)], False), axis=1)
    first_in_line = lead_gap > stop_dist + c.stop_margin_m
    head = jnp.maximum(nxt, 0)
    x_lane = jnp.where(nxt >= 0, tables.chain_exit_lane[m, dest, head], -1)
    x_s = tables.chain_exit_s[m, dest, head]
    jx, sx = _first_after(scene, x_lane, x_s - 0.5 * length - 3.0, ids)
    # The box rule: a queue standing at the chain's exit leaves no room for this vehicle.
    all_len = jnp.append(length, ego.length if ego is not None else 0.0)
    all_v = jnp.append(v, ego.speed if ego is not None else 0.0)
    space = sx - 0.5 * _gather(all_len, jx, 0.0) - x_s
    standing = (jx >= 0) & (_gather(all_v, jx, 0.0) < 1.0)
    room = ~standing | (space > length + params.idm_min_gap)
    # A vehicle that stops at its lane end (a route lane change still to do, or one not
    # finished) asks once it is on the right lane and settled there.
    asking = valid & ~holding & (nxt >= 0) & ~entered & (stop_dist < c.lookahead_m) & ~unsettled
    queued = asking & first_in_line & room
    eligible = queued & ~blocked
    # Ring traffic first; a vehicle kept waiting longer than ``priority_age_s`` joins it.
    klass = tables.cluster_class[m, head] if c.ring_priority else jnp.zeros_like(head)
    klass = jnp.where(state.stopped_time > c.priority_age_s, 0, klass)
    # Time to arrival minus time already waited (s): the longest wait goes first.
    t_arrive = jnp.maximum(stop_dist, 0.0) / jnp.maximum(v, 1.0) - state.stopped_time
    t_q = jnp.clip((t_arrive + 300.0) * 50.0, 0, 2**16 - 1)
    key = (klass.astype(jnp.int32) << 30) | (t_q.astype(jnp.int32) << 14) | ids
    # A blocked request keeps its place once it has waited ``priority_age_s``: until then a
    # foe that is free to go may go first (the crossing is idle otherwise); from then on no
    # later vehicle overtakes it, so no one waits for ever.
    keeps_place = ~blocked | (state.stopped_time > c.priority_age_s)
    key = jnp.where(queued & keeps_place, key, KEY_BIG)
    best = (
        jnp.full((num_c + 1,), KEY_BIG)
        .at[jnp.where(chain >= 0, chain, num_c)]
        .min(jnp.broadcast_to(key[:, None], chain.shape))[:num_c]
    )
    foe_best = jnp.min(jnp.where(foes >= 0, best[jnp.maximum(foes, 0)], KEY_BIG), axis=1)
    wins = jnp.all(
        jnp.where(chain >= 0, key[:, None] < foe_best[jnp.maximum(chain, 0)], True), axis=1
    )
    grant_now = eligible & wins
    granted = jnp.where(grant_now, nxt, granted)
    # Everyone without a grant stops before the next cluster; a grant not yet used also stops
    # for a foe the ego covers.
    ego_block = holding & ~entered & blocked
    wait = valid & (nxt >= 0) & ~entered & ((granted < 0) | ego_block)
    return granted.astype(jnp.int32), jnp.where(wait, stop_dist, FAR_M)


def step_graph_traffic(
    key: jax.Array,
    state: GraphTraffic,
    bank: Any,
    tables: TrafficTables,
    map_id: jax.typing.ArrayLike,
    params: EnvParams,
    ego: GraphEgo | None = None,
    *,
    config: GraphTrafficConfig = GraphTrafficConfig(),
) -> GraphTraffic:
    """Advance the traffic of one env by ``config.dt`` (see the module docstring for the order).

    Args:
        key: PRNG key (unused: the step is deterministic; kept for the env contract).
        state: traffic before the step.
        bank: the ``MapBank``.
        tables: the bank's ``TrafficTables``.
        map_id: () int32 map of this env.
        params: traced parameters (``idm_*``, ``mobil_*``, ``lane_change_*``,
            ``traffic_max_speed``).
        ego: the ego (already moved this frame) or None.

    Returns:
        The new ``GraphTraffic``.
    """
    del key
    c = config
    m = map_id
    n = state.s.shape[0]
    num_lanes = bank.lane_kind.shape[1]
    ids = jnp.arange(n, dtype=jnp.int32)
    valid = state.valid
    lane = jnp.maximum(state.lane, 0)
    s, d, v, length, width = state.s, state.d, state.speed, state.length, state.width
    dest = state.dest
    half = 0.5 * length
    lane_len = bank.lane_len[m, lane]
    lane_w = bank.lane_width[m, lane]
    desired = state.lane_speeds[jnp.clip(bank.lane_idx[m, lane], 0, 5)]
    route_path = _route_path(bank, m, state)
    prev, _, n1, n2 = (route_path[0][:, k] for k in range(4))
    len_n1 = route_path[1][:, 3] - route_path[1][:, 2]
    front, rear = s + half, s - half

    # 1. Entries: own lane, the lane being left during a change, the ego.
    half_ext = 0.5 * (width * jnp.cos(state.psi) + length * jnp.abs(jnp.sin(state.psi)))
    over_left = d + half_ext - 0.5 * lane_w - 0.2
    over_right = -d + half_ext - 0.5 * lane_w - 0.2
    side_lane = jnp.where(over_left > over_right, bank.lane_left[m, lane], bank.lane_right[m, lane])
    side_lane = jnp.where(valid & (jnp.maximum(over_left, over_right) > 0), side_lane, -1)
    xy_now = jnp.stack([state.x, state.y], axis=-1)
    side_s, _ = _project(bank, m, side_lane, xy_now)
    e_lane, e_s, e_ok, e_veh = [lane, side_lane], [s, side_s], [valid, side_lane >= 0], [ids, ids]
    ego_len, ego_speed, ego_ent = jnp.asarray(0.0), jnp.asarray(0.0), None
    if ego is not None:
        ego_ent = _ego_entries(bank, m, ego)
        e_lane.append(ego_ent[0])
        e_s.append(ego_ent[1])
        e_ok.append(ego_ent[2])
        e_veh.append(jnp.full((EGO_LANES,), n, jnp.int32))
        ego_len = jnp.asarray(ego.length, jnp.float32)
        ego_speed = jnp.asarray(ego.speed, jnp.float32)
    scene = _scene(
        jnp.concatenate(e_lane).astype(jnp.int32),
        jnp.concatenate(e_s),
        jnp.concatenate(e_veh),
        jnp.concatenate(e_ok),
        num_lanes,
    )
    all_len = jnp.append(length, ego_len)
    all_speed = jnp.append(v, ego_speed)

    def gap_to(j, sj, offset):
        """Bumper gap (m) to entry (j, sj) on a lane starting ``offset`` m along the path."""
        g = offset + sj - s - 0.5 * (length + _gather(all_len, j, 0.0))
        return jnp.where(j >= 0, g, FAR_M)

    # 2. Leaders on the own lane, then the next two route lanes.
    j0, s0 = _entry(scene, scene.rank[ids] + 1, lane)
    j1, s1 = _first_on(scene, n1)
    j1 = jnp.where(j1 == ids, -1, j1)
    j2, s2 = _first_on(scene, n2)
    j2 = jnp.where(j2 == ids, -1, j2)
    lead = jnp.where(j0 >= 0, j0, jnp.where(j1 >= 0, j1, j2))
    lead_gap = jnp.where(
        j0 >= 0,
        gap_to(j0, s0, 0.0),
        jnp.where(j1 >= 0, gap_to(j1, s1, lane_len), gap_to(j2, s2, lane_len + len_n1)),
    )
    leaders = [(lead, lead_gap)]
    # The lane a changing vehicle still overhangs.
    js, ss = _entry(scene, scene.rank[n + ids] + 1, side_lane)
    side_gap = jnp.where(js >= 0, ss - side_s - 0.5 * (length + _gather(all_len, js, 0.0)), FAR_M)
    leaders.append((js, side_gap))
    # Diverges: the other branches ahead while their first vehicle is in the diverge zone, and
    # inside a diverge zone the vehicles ahead on the sibling lanes.
    for k in range(bank.lane_succ.shape[2]):
        other = jnp.where(valid, bank.lane_succ[m, lane, k], -1)
        other = jnp.where(other == n1, -1, other)
        jo, so = _first_on(scene, other)
        in_zone = (
            so - 0.5 * _gather(all_len, jo, 0.0) < tables.lane_div_end[m, jnp.maximum(other, 0)]
        )
        jo = jnp.where(in_zone & (jo != ids), jo, -1)
        leaders.append((jo, gap_to(jo, so, lane_len)))
    in_div = valid & (rear < tables.lane_div_end[m, lane])
    for k in range(tables.lane_sibling.shape[2]):
        sib = jnp.where(in_div, tables.lane_sibling[m, lane, k], -1)
        jb, sb = _first_after(scene, sib, s, ids)
        in_zone = sb - 0.5 * _gather(all_len, jb, 0.0) < tables.lane_div_end[m, jnp.maximum(sib, 0)]
        jb = jnp.where(in_zone, jb, -1)
        leaders.append((jb, gap_to(jb, sb, 0.0)))
    nearest = jnp.min(jnp.stack([jnp.where(j >= 0, g, FAR_M) for j, g in leaders]), axis=0)

    # 3. Junctions.
    lc_need = bank.route_lc[m, dest, lane].astype(jnp.int32)
    # A route lane change still to do, or a change not finished: the vehicle stops at its lane
    # end (4.) and asks for no grant (3.).
    unsettled = (lc_need != 0) | (jnp.abs(d) > c.settled_m)
    stops = []
    granted = state.granted
    if c.junction_rule == "yield":
        granted, wait = _junctions(
            c,
            params,
            bank,
            tables,
            m,
            state,
            scene,
            route_path,
            nearest,
            ego,
            ego_ent,
            ids,
            unsettled,
        )
        stops.append(wait)

    # 4. Lane-end stop: a route lane change still to do, or a change not finished.
    end_stop = valid & unsettled
    early = jnp.where(lc_need < 0, c.left_change_stop_m, 0.0)
    stops.append(jnp.where(end_stop, lane_len - front - early, FAR_M))

    # IDM over every leader and stop.
    accel = idm_from_params(params, v, desired, FAR_M, 0.0)
    max_adv = jnp.full((n,), FAR_M)
    for j, gap in leaders:
        has = (j >= 0) & (gap < c.leader_range_m)
        a = idm_from_params(
            params, v, desired, jnp.where(has, gap, FAR_M), v - _gather(all_speed, j, 0.0)
        )
        accel = jnp.minimum(accel, a)
        max_adv = jnp.minimum(max_adv, jnp.where(has, gap - 0.05, FAR_M))
    for dist in stops:
        has = dist < FAR_M
        gap = dist + params.idm_min_gap
        a = idm_from_params(params, v, desired, jnp.where(has, jnp.maximum(gap, 0.0), FAR_M), v)
        accel = jnp.minimum(accel, a)
        max_adv = jnp.minimum(max_adv, jnp.where(has, dist, FAR_M))

    # 5. Lane changes.
    change, target, t_s, t_d, a_new, t_gap = _lane_changes(
        c,
        params,
        bank,
        tables,
        m,
        state,
        scene,
        all_len,
        all_speed,
        lane,
        lane_len,
        front,
        rear,
        desired,
        accel,
        xy_now,
        lc_need,
        granted,
    )
    accel = jnp.where(change, jnp.minimum(accel, a_new), accel)
    max_adv = jnp.where(change, jnp.minimum(max_adv, t_gap - 0.05), max_adv)
    lane2 = jnp.where(change, target, lane)
    s2 = jnp.where(change, t_s, s)
    d2 = jnp.where(change, t_d, d)
    prev2 = jnp.where(change, -1, prev)
    lc_dir = jnp.where(change, jnp.where(target == bank.lane_left[m, lane], -1, 1), state.lc_dir)
    timer = state.lc_timer - c.dt
    timer = jnp.where(timer <= 0.0, timer + params.mobil_period, timer)

    # 6. Longitudinal motion, clamped behind leaders and stop points.
    accel = jnp.clip(accel, -params.idm_decel_max, params.idm_accel_max)
    v_new = jnp.clip(v + accel * c.dt, 0.0, params.traffic_max_speed)
    ds = 0.5 * (v + v_new) * c.dt
    room = jnp.maximum(max_adv, 0.0)
    clamped = ds > room
    ds = jnp.minimum(ds, room)
    v_new = jnp.where(clamped, jnp.minimum(v_new, room / c.dt), v_new)
    s_new = s2 + ds

    # Lateral motion toward the lane centre, in time.
    lat_max = jnp.minimum(
        params.lane_change_max_lateral_speed,
        jnp.maximum(v_new, CREEP_SPEED) * jnp.tan(params.lane_change_max_heading_rad),
    )
    d_rate = jnp.clip(-d2 / params.lane_change_time, -lat_max, lat_max)
    d_new = d2 + d_rate * c.dt
    psi = jnp.clip(
        jnp.arctan2(d_rate, jnp.maximum(v_new, 0.5)),
        -params.lane_change_max_heading_rad,
        params.lane_change_max_heading_rad,
    )
    lc_dir = jnp.where(jnp.abs(d_new) < 0.05, 0, lc_dir)

    # Lane ends: carry s over into the route's next lane; the route's end leaves the map.
    len2 = bank.lane_len[m, lane2]
    nxt = bank.route_next[m, dest, lane2]
    past = valid & (s_new > len2)
    end_xy, _ = _pose(bank, m, lane2, len2, jnp.zeros_like(len2))
    shift_s, shift_d = _project(bank, m, nxt, end_xy)
    lane3 = jnp.where(past, nxt, lane2)
    s3 = jnp.where(past, s_new - len2 + shift_s, s_new)
    d3 = jnp.where(past, d_new + shift_d, d_new)
    prev3 = jnp.where(past, lane2, prev2)
    valid_new = valid & (lane3 >= 0)
    lane3 = jnp.where(valid_new, lane3, -1)

    xy, heading = _world(bank, m, lane3, s3, d3, psi)
    stopped = valid_new & (v_new < 0.1)
    new_state = state.replace(
        lane=lane3.astype(jnp.int32),
        prev_lane=jnp.where(valid_new, prev3, -1).astype(jnp.int32),
        s=s3,
        d=d3,
        speed=jnp.where(valid_new, v_new, 0.0),
        accel=accel,
        psi=psi,
        valid=valid_new,
        lc_timer=jnp.where(change, params.mobil_period, timer),
        lc_dir=lc_dir.astype(jnp.int32),
        stopped_time=jnp.where(stopped, state.stopped_time + c.dt, 0.0),
        granted=jnp.where(valid_new, granted, -1).astype(jnp.int32),
        x=xy[:, 0],
        y=xy[:, 1],
        heading=heading,
        step=state.step + 1,
    )
    # Written once: the env's events and its freeze select would otherwise each re-fuse (and
    # recompute) the step's tail (``envs.fusion``).
    return materialize(new_state)


def _lane_changes(
    c,
    params,
    bank,
    tables,
    m,
    state,
    scene,
    all_len,
    all_speed,
    lane,
    lane_len,
    front,
    rear,
    desired,
    accel_old,
    xy_now,
    lc_need,
    granted,
):
    """MOBIL and mandatory route lane changes: (change, target, s, d on target, accel, gap)."""
    n = state.s.shape[0]
    ids = jnp.arange(n, dtype=jnp.int32)
    valid, s, d, v, length = state.valid, state.s, state.d, state.speed, state.length
    direction = jnp.where(state.step % 2 == 0, -1, 1)  # −1: to the left (index − 1)
    target = jnp.where(direction < 0, bank.lane_left[m, lane], bank.lane_right[m, lane])
    line = bank.lane_lines[m, lane, jnp.where(direction < 0, 0, 1)]
    settled = (jnp.abs(d) < 0.2) & (jnp.abs(state.psi) < 0.02) & (state.lc_dir == 0)
    mandatory = lc_need == direction
    safe_t = jnp.maximum(target, 0)
    lc_t = bank.route_lc[m, state.dest, safe_t]
    routed_t = (bank.route_next[m, state.dest, safe_t] >= 0) | (
        bank.lane_road[m, safe_t] == bank.dest_road[m, state.dest]
    )
    optional = (
        (lc_need == 0)
        & (lc_t == 0)
        & (line == LINE_BROKEN)
        & (lane_len - front > c.lane_change_room_m)
        & (v > 1.0)
        & (state.lc_timer <= c.dt)
    )
    # No cluster near, on the lane or on the target lane, and no grant held.
    lo, hi = rear - 2.0, front + c.lane_change_room_m
    lo_m, hi_m = rear - 2.0, front + 2.0  # a mandatory change only needs its own footprint clear
    clear_opt = jnp.ones((n,), bool)
    clear_man = jnp.ones((n,), bool)
    for ln in (lane, target):
        spans = tables.lane_cluster[m, jnp.maximum(ln, 0)]
        clear_opt &= ~jnp.any((spans[..., 0] < hi[:, None]) & (spans[..., 1] > lo[:, None]), axis=1)
        clear_man &= ~jnp.any(
            (spans[..., 0] < hi_m[:, None]) & (spans[..., 1] > lo_m[:, None]), axis=1
        )
        div = tables.lane_div_end[m, jnp.maximum(ln, 0)]
        clear_opt &= div < lo
        clear_man &= div < lo_m
    clear = jnp.where(mandatory, clear_man, clear_opt) & (granted < 0)
    want = valid & (target >= 0) & routed_t & settled & clear & (mandatory | optional)

    t_s, t_d = _project(bank, m, target, xy_now)
    tl = jnp.where(want, target, -1)
    p = jnp.searchsorted(scene.key, lane_key(tl, t_s), side="left")
    jl, sl = _entry(scene, p, tl)
    jf, sf = _entry(scene, p - 1, tl)
    jl = jnp.where(jl == ids, -1, jl)
    jf = jnp.where(jf == ids, -1, jf)
    lead_gap = jnp.where(jl >= 0, sl - t_s - 0.5 * (length + _gather(all_len, jl, 0.0)), FAR_M)
    fol_gap = jnp.where(jf >= 0, t_s - sf - 0.5 * (length + _gather(all_len, jf, 0.0)), FAR_M)
    desired_t = state.lane_speeds[jnp.clip(bank.lane_idx[m, safe_t], 0, 5)]
    v_l, v_f = _gather(all_speed, jl, 0.0), _gather(all_speed, jf, 0.0)
    a_new = idm_from_params(params, v, desired_t, lead_gap, v - v_l)
    des_f = jnp.where(jf >= 0, desired_t, 1.0)
    gap_nf_old = jnp.where(jl >= 0, fol_gap + lead_gap + length, FAR_M)
    a_nf_old = idm_from_params(params, v_f, des_f, gap_nf_old, v_f - v_l)
    a_nf_new = idm_from_params(params, v_f, des_f, fol_gap, v_f - v)
    # Old follower: the entry before this vehicle on its own lane.
    jo, so = _entry(scene, scene.rank[ids] - 1, lane)
    v_o = _gather(all_speed, jo, 0.0)
    jo_gap = jnp.where(jo >= 0, s - so - 0.5 * (length + _gather(all_len, jo, 0.0)), FAR_M)
    j0, s0 = _entry(scene, scene.rank[ids] + 1, lane)
    own_gap = jnp.where(j0 >= 0, s0 - s - 0.5 * (length + _gather(all_len, j0, 0.0)), FAR_M)
    a_of_old = idm_from_params(params, v_o, desired, jo_gap, v_o - v)
    a_of_new = idm_from_params(
        params,
        v_o,
        desired,
        jnp.where(j0 >= 0, jo_gap + own_gap + length, FAR_M),
        v_o - _gather(all_speed, j0, 0.0),
    )
    has_f, has_o = jf >= 0, jo >= 0
    accept = mobil_accepts(
        a_new,
        accel_old,
        jnp.where(has_f, a_nf_new, 0.0),
        jnp.where(has_f, a_nf_old, 0.0),
        jnp.where(has_o, a_of_new, 0.0),
        jnp.where(has_o, a_of_old, 0.0),
        politeness=params.mobil_politeness,
        gain_threshold=params.mobil_gain_threshold,
        safe_braking=params.mobil_safe_braking,
    )
    safe = jnp.where(has_f, a_nf_new >= -params.mobil_safe_braking, True)
    room = (lead_gap > 0.5 * params.idm_min_gap) & (fol_gap > 0.5 * params.idm_min_gap)
    change = want & room & jnp.where(mandatory, safe, accept)
    return change, target, t_s, t_d, a_new, lead_gap
