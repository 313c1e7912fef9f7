"""The roundabout and intersection environments: reset, step, observation and metrics.

``JunctionEnv(JunctionConfig(scenario="roundabout"))`` (or ``envs.make("roundabout")``) keeps the
highway's functional contract (``envs.types.SceneEnv``): ``reset``, ``step``, ``step_to``,
``transition``, ``observe``, ``end_flags``, ``metrics``, ``timed_out``, ``scene``; the wrappers
and ``asap_jax.skill_env.SkillEnv`` work unchanged. At construction it builds the scenario's map
bank (``envs.lanegraph.build_bank``), the traffic tables and, for BEV observations, the road
images; the state carries a ``map_id`` and every read is ``bank.field[map_id, ...]``, so a vmapped
batch may mix maps.

One ``step`` advances ``dt`` (0.1 s) in the original's order: the ego moves (kinematic bicycle or
a trajectory point), traffic reacts to it (``envs.lanegraph.traffic_step``), then on the new
scene, every simulation step:

* **events** (``envs.junction.events``): crash (oriented boxes against valid traffic), out of road
  (the footprint touches a continuous or curb line, the centre is on no same-direction lane, or
  it is outside the current route road), arrival within 5 m of the final road's end, and the time
  limit (route length / ``time_limit_speed``);
* **reward** (``envs.highway.reward`` terms): +1 per 10 m gained along the route (−1 when falling
  back below a multiple), passed cars, the destination bonus (0 roundabout, +1 intersection),
  crash and out-of-road penalties.

The original decides events only at the end of each skill and measures progress on the current
lane; here both are per simulation step on the route by default, and
``JunctionConfig(event_every_steps=10, progress_rule="lane")`` reproduces the original
(README, fidelity table).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from envs import ego as ego_lib
from envs import validation
from envs.fusion import materialize
from envs.geometry import box_corners
from envs.highway import events as highway_events
from envs.highway import reward as reward_lib
from envs.highway.config import EnvParams, default_params
from envs.highway.env import (
    EGO_FEATURES,
    VEHICLE_FEATURES,
    check_position,
    episode_end_flags,
    episode_metrics,
    episode_timed_out,
    finish_transition,
    nearest_vehicle_features,
    observation_spec,
)
from envs.highway.state import Ego
from envs.junction import events as events_lib
from envs.junction import route as route_lib
from envs.junction.config import JunctionConfig, scenario_params
from envs.junction.conflicts import conflict_features, conflict_size
from envs.junction.state import JunctionState
from envs.lanegraph import bank as bank_lib
from envs.lanegraph.geometry import lane_heading, lane_pose, lane_project
from envs.lanegraph.traffic import (
    GraphEgo,
    GraphTrafficConfig,
    check_max_vehicles,
    spawn_graph_traffic,
)
from envs.lanegraph.traffic_step import step_graph_traffic
from envs.lanegraph.traffic_tables import build_traffic_tables

METRIC_NAMES = ("success", "road_completion", "collision", "passed_cars", "timeout", "mean_speed")
# The route ahead in the vector observation: centre-line points this far along the ego's lane.
ROUTE_PREVIEW_M = (5.0, 10.0, 20.0, 30.0)
ROUTE_FEATURES = 2 * len(ROUTE_PREVIEW_M)
ARRIVAL_MARGIN_M = 5.0


class JunctionEnv:
    """Roundabout ("OSOS") or intersection ("XSXS") with dense traffic (functional API).

    Actions are ``[steer, accel]`` in [-1, 1]^2 as the highway's (``envs.ego.bicycle_step``).

    Attributes:
        config: the static ``JunctionConfig``.
        bank: the ``MapBank`` (device arrays, shared by every env of a batch).
        tables: the traffic tables of the bank.
        max_vehicles: traffic slots N.
    """

    action_size = 2

    def __init__(self, config: JunctionConfig | None = None):
        config = config if config is not None else JunctionConfig()
        self.config = validation.check_type("JunctionEnv", "config", config, JunctionConfig)
        c = self.config
        bank_config = bank_lib.BankConfig(
            scenario=c.scenario,
            num_maps=c.num_maps,
            seed=c.map_seed,
            lane_counts=c.lane_counts,
            lane_width_range_m=c.lane_width_range_m,
            ego_spawn_lane=c.ego_spawn_lane,
        )
        maps = bank_lib.generate_maps(bank_config)
        self.maps = maps
        self.bank = bank_lib.pack_bank(maps, bank_config)
        self.tables = build_traffic_tables(maps, density=c.traffic_density)
        self.max_vehicles = c.max_vehicles or max(self.tables.max_spawned, 1)
        check_max_vehicles(self.tables, self.max_vehicles)
        self.traffic_config = GraphTrafficConfig(junction_rule=c.junction_rule, dt=c.dt)
        self._road_images = None
        self._lane_touch_s = None
        if c.observation != "vector":
            self.road_images  # noqa: B018  (built now, not inside the first traced step)

    def __repr__(self) -> str:
        c = self.config
        return f"JunctionEnv({c.scenario!r}, {c.num_maps} maps, N={self.max_vehicles})"

    # ------------------------------------------------------------------ spaces

    @property
    def vector_size(self) -> int:
        """Length of the vector observation: the highway's, the route preview and the junction
        block."""
        c = self.config
        return (
            EGO_FEATURES
            + ROUTE_FEATURES
            + conflict_size(c.num_conflicts)
            + VEHICLE_FEATURES * c.num_nearest
        )

    @property
    def observation_shape(self) -> tuple[int, ...] | dict[str, tuple[int, ...]]:
        """Shape of one observation (a dict of shapes in ``"both"`` mode)."""
        return observation_spec(self.config, self.vector_size)[0]

    @property
    def observation_dtype(self) -> Any:
        """dtype of one observation (float32 vector, uint8 BEV; a dict in ``"both"`` mode)."""
        return observation_spec(self.config, self.vector_size)[1]

    def default_params(self) -> EnvParams:
        """Default traced parameters with the scenario's destination bonus."""
        return scenario_params(self.config, default_params())

    @property
    def road_images(self):
        """The pre-rendered BEV road images of the bank (built on first use)."""
        if self._road_images is None:
            from envs.lanegraph.road_images import render_road_images

            with jax.ensure_compile_time_eval():  # concrete arrays even when first used in a jit
                self._road_images = render_road_images(
                    self.maps, resolution_m_per_px=self.config.road_image_resolution_m
                )
        return self._road_images

    @property
    def lane_touch_s(self) -> jax.Array:
        """(M, L, 2) float32: the span of ``s`` along each lane (m) over which an ego driving
        its centre line touches a prohibited line (``events.centred_touch_s``; (FAR_M, −FAR_M)
        if never). Built on first use; the expert keeps off such lanes."""
        if self._lane_touch_s is None:
            with jax.ensure_compile_time_eval():
                self._lane_touch_s = events_lib.centred_touch_s(
                    self.bank, self.config.ego_length_m, self.config.ego_width_m
                )
        return self._lane_touch_s

    # ------------------------------------------------------------------ reset

    def reset_state(self, key: jax.Array, params: EnvParams) -> JunctionState:
        """A new episode's state: a map of the bank, traffic, the ego at rest on its spawn lane."""
        validation.check_key("JunctionEnv.reset_state", key)
        c, bank = self.config, self.bank
        map_key, traffic_key = jax.random.split(key)
        map_id = jax.random.randint(map_key, (), 0, c.num_maps)
        lane, s = bank.ego_spawn_lane[map_id], bank.ego_spawn_s[map_id]
        xy, heading = lane_pose(bank, map_id, lane, s, jnp.zeros(()))
        zero = jnp.zeros((), jnp.float32)
        ego = Ego(x=xy[0], y=xy[1], heading=heading, speed=zero, accel=zero, steer=zero)
        traffic = spawn_graph_traffic(
            traffic_key,
            bank,
            self.tables,
            map_id,
            self.max_vehicles,
            params,
            config=self.traffic_config,
        )
        loc = route_lib.initial_location(bank, map_id, xy, heading)
        pose = jnp.stack([traffic.x, traffic.y, traffic.heading], axis=-1)
        false = jnp.zeros((), bool)
        return JunctionState(
            map_id=map_id.astype(jnp.int32),
            traffic=traffic,
            ego=ego,
            route_idx=loc.route_idx,
            ego_history=jnp.tile(xy[None], (c.ego_history_len, 1)),
            traffic_history=jnp.tile(pose[None], (3, 1, 1)),
            traffic_history_valid=jnp.tile(traffic.valid[None], (3, 1)),
            step=jnp.zeros((), jnp.int32),
            time_limit=events_lib.time_limit_steps(bank, map_id, c.dt, c.time_limit_speed),
            start_s=loc.s_route,
            route_s=loc.s_route,
            progress_units=jnp.zeros((), jnp.int32),
            passed_count=jnp.zeros((), jnp.int32),
            speed_sum=zero,
            crashed=false,
            out_of_road=false,
            arrived=false,
            done=false,
            crash_latched=false,
            arrival_latched=false,
            check_xy=xy,
            lane_progress_m=zero,
        )

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[Any, JunctionState]:
        """Start an episode from one PRNG key. Returns ``(obs, state)``."""
        validation.check_key("JunctionEnv.reset", key)
        state = self.reset_state(key, params)
        return self.observe(state, params), state

    # ------------------------------------------------------------------ step

    def step(
        self, key: jax.Array, state: JunctionState, action: jax.Array, params: EnvParams
    ) -> tuple[Any, JunctionState, jax.Array, jax.Array, jax.Array, dict]:
        """Advance one ``dt`` with a control action ``[steer, accel]`` in [-1, 1]^2.

        Returns:
            ``(obs, state, reward, terminated, truncated, info)`` as ``HighwayEnv.step``.

        Raises:
            ValueError: (at trace time) a key or action of the wrong shape or dtype.
        """
        validation.check_key("JunctionEnv.step", key)
        action = validation.check_action(
            "JunctionEnv.step", action, self.action_size, "[steer, accel]"
        )
        state, reward, terminated, truncated, info = self.transition(
            key, state, lambda ego: ego_lib.bicycle_step(self.config, ego, action), params
        )
        return self.observe(state, params), state, reward, terminated, truncated, info

    def step_to(
        self, key: jax.Array, state: JunctionState, position: jax.Array, params: EnvParams
    ) -> tuple[Any, JunctionState, jax.Array, jax.Array, jax.Array, dict]:
        """Advance one ``dt`` moving the ego to ``position`` (2,) in world m (skill execution)."""
        validation.check_key("JunctionEnv.step_to", key)
        position = check_position("JunctionEnv.step_to", position)
        state, reward, terminated, truncated, info = self.transition(
            key, state, lambda ego: ego_lib.follow_pose(self.config, ego, position), params
        )
        return self.observe(state, params), state, reward, terminated, truncated, info

    def transition(
        self,
        key: jax.Array,
        state: JunctionState,
        move_ego: Callable[[Ego], Ego],
        params: EnvParams,
    ) -> tuple[JunctionState, jax.Array, jax.Array, jax.Array, dict]:
        """One simulation step without the observation (see the module docstring).

        Returns:
            ``(state, reward, terminated, truncated, info)``.
        """
        c, bank, m = self.config, self.bank, state.map_id
        # 1. The ego moves first.
        ego = move_ego(state.ego)
        xy = jnp.stack([ego.x, ego.y])
        loc = route_lib.localize(bank, m, state.route_idx, xy, ego.heading)
        # 2. Traffic reacts to the new ego position.
        traffic = step_graph_traffic(
            key,
            state.traffic,
            bank,
            self.tables,
            m,
            params,
            GraphEgo(xy, ego.heading, ego.speed, c.ego_length_m, c.ego_width_m),
            config=self.traffic_config,
        )
        # 3. Events on the new scene, this step counted (decided at checks, every k steps).
        at_check = self._at_check(state.step + 1)
        crash_latched = state.crash_latched | highway_events.collides(c, ego, traffic)
        arrival_latched = state.arrival_latched | events_lib.arrived(bank, m, xy)
        corners = box_corners(
            ego.x, ego.y, ego.heading, jnp.asarray(c.ego_length_m), jnp.asarray(c.ego_width_m)
        )
        off_road = events_lib.out_of_road(bank, m, loc, corners, ego.heading)["out_of_road"]
        crashed = at_check & crash_latched
        out_of_road = at_check & off_road
        arrived = at_check & arrival_latched & ~crashed & ~out_of_road
        failed = crashed | out_of_road
        timed_out = at_check & highway_events.time_limit_reached(
            state.step + 1, state.time_limit, failed | arrived
        )
        events = highway_events.Events(crashed, out_of_road, arrived, timed_out)
        # 4. Passed cars, progress and the reward terms.
        traffic = _update_passed(c, bank, m, loc, ego, traffic)
        passed = reward_lib.passed_count(traffic)
        lane_progress = state.lane_progress_m
        if c.progress_rule == "lane":
            lane_progress = lane_progress + jnp.where(
                at_check, _lane_gain(bank, m, loc, state.check_xy, xy), 0.0
            )
            units = reward_lib.progress_units(params, lane_progress, jnp.zeros(()))
        else:
            units = reward_lib.progress_units(params, loc.s_route, state.start_s)
        terms = reward_lib.reward_terms(
            params, events, units - state.progress_units, passed - state.passed_count
        )
        # 5. The new state; a finished episode stays frozen and earns nothing.
        pose = jnp.stack([traffic.x, traffic.y, traffic.heading], axis=-1)
        new_state = state.replace(
            traffic=traffic,
            ego=ego,
            route_idx=loc.route_idx,
            ego_history=jnp.concatenate([state.ego_history[1:], xy[None]], axis=0),
            traffic_history=jnp.concatenate([pose[None], state.traffic_history[:2]], axis=0),
            traffic_history_valid=jnp.concatenate(
                [traffic.valid[None], state.traffic_history_valid[:2]], axis=0
            ),
            step=state.step + 1,
            route_s=loc.s_route,
            progress_units=units,
            passed_count=passed,
            speed_sum=state.speed_sum + ego.speed,
            crashed=crashed,
            out_of_road=out_of_road,
            arrived=arrived,
            done=events.done,
            crash_latched=crash_latched & ~at_check,
            arrival_latched=arrival_latched & ~at_check,
            check_xy=jnp.where(at_check, xy, state.check_xy),
            lane_progress_m=lane_progress,
        )
        # Written once before the freeze select and the consumers of the new scene (auto-reset
        # rollouts 1.4-1.8x faster on CPU; ``envs.fusion``).
        return finish_transition(self, state, materialize(new_state), terms)

    def _at_check(self, step: jax.Array) -> jax.Array:
        """() bool, events are decided after simulation step ``step`` (1-based)."""
        k = self.config.event_every_steps
        return jnp.ones((), bool) if k == 1 else step % k == 0

    # ------------------------------------------------------------------ episode bookkeeping

    def timed_out(self, state: JunctionState) -> jax.Array:
        """Whether the episode hit its time limit without another ending, ()."""
        return episode_timed_out(state)

    def scene(self, state: JunctionState) -> JunctionState:
        """The scene of ``state``: the state itself."""
        return state

    def end_flags(self, state: JunctionState) -> tuple[jax.Array, jax.Array]:
        """``(terminated, truncated)`` of ``state``."""
        return episode_end_flags(state, self.config.timeout_is_terminal)

    def metrics(self, state: JunctionState) -> dict[str, jax.Array]:
        """Episode metrics so far, as the highway's (``road_completion`` along the route)."""
        route = self.bank.route_length[state.map_id] - ARRIVAL_MARGIN_M - state.start_s
        completion = jnp.clip((state.route_s - state.start_s) / route, 0.0, 1.0)
        return episode_metrics(state, completion)

    # ------------------------------------------------------------------ observation

    def observe(self, state: JunctionState, params: EnvParams) -> Any:
        """The observation of ``state`` in the configured mode."""
        del params
        mode = self.config.observation
        if mode == "vector":
            return self.vector_observation(state)
        bev = self.render_bev(state)
        if mode == "bev":
            return bev
        return {"vector": self.vector_observation(state), "bev": bev}

    def render_bev(self, state: JunctionState) -> jax.Array:
        """The 5-channel BEV (S, S, 5) uint8, channels and levels as the highway's."""
        from envs.lanegraph.raster import road_channel
        from envs.raster import render_bev

        bev = self.config.bev
        ego_xy = jnp.stack([state.ego.x, state.ego.y])
        road = road_channel(
            self.road_images,
            state.map_id,
            ego_xy,
            state.ego.heading,
            bev.size_px,
            bev.meters_per_px,
        )
        return render_bev(self.config, state, road_plane=road)

    def render_rgb(
        self,
        state: JunctionState,
        *,
        trajectory: jax.Array | None = None,
        size_px: int = 400,
        meters_per_px: float = 0.25,
    ) -> jax.Array:
        """Top-down RGB frame (S, S, 3) uint8 as ``envs.render.render_rgb``, on the lane graph.

        The road comes from the bank's pre-rendered images (``envs.lanegraph.render.road_rgb``:
        route roads blue, other roads grey, lane lines white); traffic, the ego and an optional
        (T, ≥ 2) planned trajectory are drawn on top.
        """
        from envs.lanegraph.render import road_rgb
        from envs.render import render_rgb

        ego_xy = jnp.stack([state.ego.x, state.ego.y])
        road = road_rgb(
            self.road_images, state.map_id, ego_xy, state.ego.heading, size_px, meters_per_px
        )
        return render_rgb(
            self.config,
            state,
            trajectory=trajectory,
            size_px=size_px,
            meters_per_px=meters_per_px,
            road_image=road,
        )

    def vector_observation(self, state: JunctionState) -> jax.Array:
        """Vector observation, float32 of length 7 + 8 + (2 + 6 M) + 5 K: the highway's layout
        on the route, with the route ahead and the junction ahead after the ego features.

        Ego features: speed / v_max, heading relative to the lane it is on (rad), lateral offset
        from that lane's centre / lane width, distances to the route road's right and left
        edges / 10 m, the remaining fraction of the route and of the time limit. Route ahead:
        for the centre line of the ego's lane and its route successors at ``ROUTE_PREVIEW_M``
        (5, 10, 20, 30 m) ahead of the ego's projection, the point's lateral position in the
        ego frame / 10 m (positive to the left), then its heading relative to the ego's (rad).
        A vector observation cannot see the roundabout's bends or a turn at the intersection
        otherwise. Junction ahead (M = ``num_conflicts``; none when 0): the ego's distance to
        its next conflict cluster and the M foes nearest to theirs
        (``envs.junction.conflicts.conflict_features``). Then the K nearest vehicles as the
        highway's (``envs.highway.env.vector_observation``).
        """
        c, bank, m, ego = self.config, self.bank, state.map_id, state.ego
        xy = jnp.stack([ego.x, ego.y])
        loc = route_lib.localize(bank, m, state.route_idx, xy, ego.heading)
        lane = jnp.maximum(loc.lane, 0)
        width = bank.lane_width[m, lane]
        rel = ego.heading - lane_heading(bank, m, lane, loc.s)
        road = bank.ego_route[m, loc.route_idx]
        road_width = bank.road_n[m, jnp.maximum(road, 0)] * width
        total = bank.route_length[m]
        ego_feat = jnp.stack(
            [
                ego.speed / c.ego_max_speed,
                jnp.arctan2(jnp.sin(rel), jnp.cos(rel)),
                loc.d / width,
                (road_width - loc.d_route) / 10.0,
                loc.d_route / 10.0,
                jnp.clip((total - loc.s_route) / total, 0.0, 1.0),
                1.0 - state.step / jnp.maximum(state.time_limit, 1),
            ]
        )
        lanes, starts = route_lib.route_chain(bank, m, lane)
        ahead = loc.s + jnp.asarray(ROUTE_PREVIEW_M, jnp.float32)
        pts, heading, _, _ = route_lib.chain_pose(bank, m, lanes, starts, ahead)
        dx, dy = pts[:, 0] - ego.x, pts[:, 1] - ego.y
        lateral = -jnp.sin(ego.heading) * dx + jnp.cos(ego.heading) * dy
        turn = heading - ego.heading
        route_feat = jnp.concatenate([lateral / 10.0, jnp.arctan2(jnp.sin(turn), jnp.cos(turn))])
        parts = [ego_feat, route_feat]
        if c.num_conflicts:
            parts.append(conflict_features(self, state, lanes, starts, loc.s))
        parts.append(nearest_vehicle_features(c, ego, state.traffic))
        return jnp.concatenate(parts).astype(jnp.float32)


def _lane_gain(bank, m, loc, start_xy, xy):
    """The original's progress of one skill, m: the skill's start and end positions projected on
    the ego's current lane (a route lane; lane 0 of the current route road when the ego is on
    none), end minus start."""
    road = bank.ego_route[m, loc.route_idx]
    lane = jnp.where(loc.lane >= 0, loc.lane, bank.road_lanes[m, jnp.maximum(road, 0), 0])
    s_end, _ = lane_project(bank, m, lane, xy)
    s_start, _ = lane_project(bank, m, lane, start_xy)
    return s_end - s_start


def _update_passed(config, bank, m, loc, ego, traffic):
    """Passed-cars bookkeeping on the route: vehicles on route roads near the ego that were
    ahead of it (along its heading) and are now behind count as passed (MetaDrive counts only
    vehicles on the ego's current route road)."""
    dx, dy = traffic.x - ego.x, traffic.y - ego.y
    ahead = jnp.cos(ego.heading) * dx + jnp.sin(ego.heading) * dy > 0.0
    road = bank.lane_road[m, jnp.maximum(traffic.lane, 0)]
    window = bank.ego_route[m, jnp.clip(loc.route_idx + jnp.arange(-1, 2), 0, None)]
    on_route = jnp.any(road[:, None] == window[None, :], axis=1)
    seen = traffic.valid & on_route & (jnp.hypot(dx, dy) <= config.perception_range_m)
    seen_ahead = traffic.seen_ahead | (seen & ahead)
    passed = jnp.where(seen, seen_ahead & ~ahead, traffic.passed)
    return traffic.replace(seen_ahead=seen_ahead, passed=passed)


def make(scenario: str, **overrides: Any) -> JunctionEnv:
    """A ``JunctionEnv`` for ``scenario`` with ``JunctionConfig`` overrides."""
    return JunctionEnv(dataclasses.replace(JunctionConfig(scenario=scenario), **overrides))
