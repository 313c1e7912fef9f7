"""The highway environment: reset, step, observation and metrics as pure functions.

One call of ``step`` advances the scene by ``config.dt`` (0.1 s), in the original's order: the ego
moves first (by the kinematic bicycle, or to a given trajectory point), then traffic reacts to the
new ego position with IDM and MOBIL and moves, then the events (``envs.highway.events``:
collision, leaving the road, arrival, time limit), the passed-cars bookkeeping and the reward
(``envs.highway.reward``, which lists the terms) are evaluated on the new scene.

A step on a finished episode (``state.done``) changes nothing and returns zero reward, so a
fixed-length scan over an episode that ends early freezes at its last state.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from envs import ego as ego_lib
from envs import road as road_lib
from envs import spawn as spawn_lib
from envs import traffic as traffic_lib
from envs import validation
from envs.highway import events as events_lib
from envs.highway import reward as reward_lib
from envs.highway.config import EnvParams, HighwayConfig, default_params
from envs.highway.reward import REWARD_TERMS
from envs.highway.state import Ego, EnvState, Traffic
from envs.road import Road

__all__ = [
    "EGO_FEATURES",
    "METRIC_NAMES",
    "REWARD_TERMS",
    "VEHICLE_FEATURES",
    "HighwayEnv",
    "sample_road",
    "vector_observation",
]

METRIC_NAMES = ("success", "road_completion", "collision", "passed_cars", "timeout", "mean_speed")
EGO_FEATURES = 7
VEHICLE_FEATURES = 5


def sample_road(key: jax.Array, config: HighwayConfig) -> Road:
    """Draw the road of one episode (lane count, lane width, block lengths).

    With ``config.num_maps > 0`` the road is one of a fixed set of ``num_maps`` roads generated
    from ``config.map_seed``, picked uniformly by ``key``.
    """
    if config.num_maps > 0:
        index = jax.random.randint(key, (), 0, config.num_maps)
        key = jax.random.fold_in(jax.random.PRNGKey(config.map_seed), index)
    lanes_key, width_key, blocks_key = jax.random.split(key, 3)
    counts = jnp.asarray(config.lane_counts, jnp.int32)
    num_lanes = counts[jax.random.randint(lanes_key, (), 0, len(config.lane_counts))]
    lane_width = jax.random.uniform(
        width_key, (), minval=config.lane_width_range_m[0], maxval=config.lane_width_range_m[1]
    )
    lo, hi = config.block_length_range_m
    blocks = jax.random.uniform(blocks_key, (config.num_blocks,), minval=lo, maxval=hi)
    block_ends = config.first_block_m + jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(blocks)])
    return Road(
        num_lanes=num_lanes, lane_width=lane_width, length=block_ends[-1], block_ends=block_ends
    )


class HighwayEnv:
    """Multi-lane dense-traffic highway (functional API; batch with ``jax.vmap``).

    Actions are ``[steer, accel]`` in [-1, 1]^2 (see ``envs.ego.bicycle_step``); out-of-range
    values are clipped and non-finite values replaced (``envs.ego.sanitize_action``).
    """

    action_size = 2

    def __init__(self, config: HighwayConfig | None = None):
        config = config if config is not None else HighwayConfig()
        self.config = validation.check_type("HighwayEnv", "config", config, HighwayConfig)

    # ------------------------------------------------------------------ spaces

    @property
    def vector_size(self) -> int:
        """Length of the vector observation."""
        return EGO_FEATURES + VEHICLE_FEATURES * self.config.num_nearest

    @property
    def observation_shape(self) -> tuple[int, ...] | dict[str, tuple[int, ...]]:
        """Shape of one observation (a dict of shapes in ``"both"`` mode)."""
        return observation_spec(self.config, self.vector_size)[0]

    @property
    def observation_dtype(self) -> Any:
        """dtype of one observation (float32 vector, uint8 BEV; a dict in ``"both"`` mode)."""
        return observation_spec(self.config, self.vector_size)[1]

    def default_params(self) -> EnvParams:
        """Default traced parameters."""
        return default_params()

    # ------------------------------------------------------------------ reset

    def reset_state(self, key: jax.Array, params: EnvParams) -> EnvState:
        """A new episode's state, without computing the observation.

        Args:
            key: one PRNG key (``jax.random.key`` () or ``jax.random.PRNGKey`` (2,) uint32).
            params: traced parameters.
        """
        validation.check_key("HighwayEnv.reset_state", key)
        c = self.config
        road_key, speed_key, lane_key, traffic_key = jax.random.split(key, 4)
        road = sample_road(road_key, c)
        lane_speeds = params.lane_speed_mean + params.lane_speed_spread * jax.random.uniform(
            speed_key, (c.max_lanes,), minval=-1.0, maxval=1.0
        )
        if c.ego_spawn_lane >= 0 and c.ego_spawn_lane_from == "left":
            # MetaDrive's index counts from the left road edge; the road counts from the right.
            ego_lane = road.num_lanes - 1 - jnp.asarray(c.ego_spawn_lane, jnp.int32)
        elif c.ego_spawn_lane >= 0:
            ego_lane = jnp.asarray(c.ego_spawn_lane, jnp.int32)
        else:
            ego_lane = jax.random.randint(lane_key, (), 0, road.num_lanes)
        ego_s = jnp.asarray(c.ego_spawn_s_m, jnp.float32)
        ego_xy = road_lib.to_world(road, ego_s, road_lib.lane_center(road, ego_lane))
        zero = jnp.zeros((), jnp.float32)
        ego = Ego(
            x=ego_xy[0],
            y=ego_xy[1],
            heading=road_lib.heading_at(road, ego_s),
            speed=zero,
            accel=zero,
            steer=zero,
        )
        traffic = spawn_lib.spawn_traffic(
            traffic_key, c, params, road, lane_speeds, ego_s, ego_lane
        )
        pose = jnp.stack([traffic.x, traffic.y, traffic.heading], axis=-1)
        time_limit = jnp.ceil(road.length / c.time_limit_speed / c.dt).astype(jnp.int32)
        false = jnp.zeros((), bool)
        return EnvState(
            road=road,
            lane_speeds=lane_speeds,
            traffic=traffic,
            ego=ego,
            ego_history=jnp.tile(ego_xy[None], (c.ego_history_len, 1)),
            traffic_history=jnp.tile(pose[None], (3, 1, 1)),
            traffic_history_valid=jnp.tile(traffic.valid[None], (3, 1)),
            step=jnp.zeros((), jnp.int32),
            time_limit=time_limit,
            start_s=ego_s,
            progress_units=jnp.zeros((), jnp.int32),
            passed_count=jnp.zeros((), jnp.int32),
            speed_sum=zero,
            crashed=false,
            out_of_road=false,
            arrived=false,
            done=false,
        )

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[Any, EnvState]:
        """Start an episode from one PRNG key. Returns ``(obs, state)``."""
        validation.check_key("HighwayEnv.reset", key)
        state = self.reset_state(key, params)
        return self.observe(state, params), state

    # ------------------------------------------------------------------ step

    def step(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[Any, EnvState, jax.Array, jax.Array, jax.Array, dict]:
        """Advance one ``dt`` with a control action ``[steer, accel]`` in [-1, 1]^2.

        Args:
            key: one PRNG key.
            state: current state.
            action: (2,) float [steer, accel] in [-1, 1].
            params: traced parameters.

        Returns:
            ``(obs, state, reward, terminated, truncated, info)``; ``info`` holds
            ``"reward_terms"`` and ``"metrics"`` (episode metrics, final on the last step) and
            the event flags.

        Raises:
            ValueError: (at trace time) a key or action of the wrong shape or dtype.
        """
        validation.check_key("HighwayEnv.step", key)
        action = validation.check_action(
            "HighwayEnv.step", action, self.action_size, "[steer, accel]"
        )
        state, reward, terminated, truncated, info = self.transition(
            key, state, lambda ego: ego_lib.bicycle_step(self.config, ego, action), params
        )
        return self.observe(state, params), state, reward, terminated, truncated, info

    def step_to(
        self, key: jax.Array, state: EnvState, position: jax.Array, params: EnvParams
    ) -> tuple[Any, EnvState, jax.Array, jax.Array, jax.Array, dict]:
        """Advance one ``dt`` moving the ego to ``position`` (2,) in world m (skill execution).

        The target is sanitised as ``step`` sanitises actions (``envs.ego.sanitize_target``):
        a NaN coordinate keeps the ego's, ±inf and far targets are approached by at most
        ``ego_max_speed * dt``, so the ego speed stays within [0, ego_max_speed].
        """
        validation.check_key("HighwayEnv.step_to", key)
        position = check_position("HighwayEnv.step_to", position)
        state, reward, terminated, truncated, info = self.transition(
            key, state, lambda ego: ego_lib.follow_pose(self.config, ego, position), params
        )
        return self.observe(state, params), state, reward, terminated, truncated, info

    def transition(
        self,
        key: jax.Array,
        state: EnvState,
        move_ego: Callable[[Ego], Ego],
        params: EnvParams,
    ) -> tuple[EnvState, jax.Array, jax.Array, jax.Array, dict]:
        """One simulation step without the observation: the building block of every step.

        Args:
            key: PRNG key (the dynamics are deterministic today; kept for stochastic models).
            state: current state.
            move_ego: maps the ego state to the next one (bicycle, trajectory point, ...).
            params: traced parameters.

        Returns:
            ``(state, reward, terminated, truncated, info)``.
        """
        del key
        c = self.config
        # 1. The ego moves first.
        ego = move_ego(state.ego)
        ego_s, ego_d = road_lib.to_frenet(state.road, jnp.stack([ego.x, ego.y]))
        # 2. Traffic reacts to the new ego position.
        traffic = traffic_lib.step_traffic(
            c,
            params,
            state.road,
            state.lane_speeds,
            state.traffic,
            ego_s,
            ego_d,
            ego.speed,
            c.ego_length_m,
            c.ego_width_m,
        )
        # 3. Events on the new scene, this step counted.
        events = events_lib.detect(
            c, state.road, ego, ego_s, traffic, state.step + 1, state.time_limit
        )
        # 4. Passed cars, progress and the reward terms.
        traffic = reward_lib.update_passed(c, ego, ego_s, traffic)
        passed = reward_lib.passed_count(traffic)
        units = reward_lib.progress_units(params, ego_s, state.start_s)
        terms = reward_lib.reward_terms(
            params, events, units - state.progress_units, passed - state.passed_count
        )
        # 5. The new state; a finished episode stays frozen and earns nothing.
        new_state = _advance(state, ego, traffic, events, units, passed)
        return finish_transition(self, state, new_state, terms)

    # ------------------------------------------------------------------ episode bookkeeping

    def timed_out(self, state: EnvState) -> jax.Array:
        """Whether the episode hit its time limit without another ending, ()."""
        return episode_timed_out(state)

    def scene(self, state: EnvState) -> EnvState:
        """The highway scene of ``state``: the state itself."""
        return state

    def end_flags(self, state: EnvState) -> tuple[jax.Array, jax.Array]:
        """``(terminated, truncated)`` of ``state`` (the time limit truncates unless configured)."""
        return episode_end_flags(state, self.config.timeout_is_terminal)

    def metrics(self, state: EnvState) -> dict[str, jax.Array]:
        """Episode metrics so far (final on the episode's last step).

        ``success``: arrived without crash or leaving the road; ``road_completion``: fraction of
        the route from the spawn point to the arrival zone covered, in [0, 1]; ``collision``:
        crashed or left the road (the original counts both); ``passed_cars``; ``timeout``;
        ``mean_speed``: mean ego speed over the episode's steps, m/s.
        """
        c = self.config
        ego_s, _ = road_lib.to_frenet(state.road, jnp.stack([state.ego.x, state.ego.y]))
        route = state.road.length - c.arrival_margin_m - state.start_s
        completion = jnp.clip((ego_s - state.start_s) / route, 0.0, 1.0)
        return episode_metrics(state, completion)

    # ------------------------------------------------------------------ observation

    def observe(self, state: EnvState, params: EnvParams) -> Any:
        """The observation of ``state`` in the configured mode."""
        del params
        mode = self.config.observation
        if mode == "vector":
            return vector_observation(self.config, state)
        from envs.raster import render_bev  # the raster is only imported when it is used

        bev = render_bev(self.config, state)
        if mode == "bev":
            return bev
        return {"vector": vector_observation(self.config, state), "bev": bev}

    def render_rgb(
        self,
        state: EnvState,
        *,
        trajectory: jax.Array | None = None,
        size_px: int = 400,
        meters_per_px: float = 0.25,
    ) -> jax.Array:
        """Top-down RGB frame (S, S, 3) uint8 centred on the ego (``envs.render.render_rgb``),
        with an optional (T, >= 2) planned trajectory in world metres drawn on top."""
        from envs.render import render_rgb

        return render_rgb(
            self.config,
            state,
            trajectory=trajectory,
            size_px=size_px,
            meters_per_px=meters_per_px,
        )


def _advance(
    state: EnvState,
    ego: Ego,
    traffic: Traffic,
    events: events_lib.Events,
    units: jax.Array,
    passed: jax.Array,
) -> EnvState:
    """The state after one step: new ego and traffic, histories shifted, counters and flags.

    Args:
        state: the state before the step.
        ego: the moved ego.
        traffic: the moved traffic, passed-cars flags updated.
        events: the step's events.
        units: () int32 completed progress units.
        passed: () int32 vehicles counted as passed.
    """
    pose = jnp.stack([traffic.x, traffic.y, traffic.heading], axis=-1)
    xy = jnp.stack([ego.x, ego.y])
    return state.replace(
        traffic=traffic,
        ego=ego,
        ego_history=jnp.concatenate([state.ego_history[1:], xy[None]], axis=0),
        traffic_history=jnp.concatenate([pose[None], state.traffic_history[:2]], axis=0),
        traffic_history_valid=jnp.concatenate(
            [traffic.valid[None], state.traffic_history_valid[:2]], axis=0
        ),
        step=state.step + 1,
        progress_units=units,
        passed_count=passed,
        speed_sum=state.speed_sum + ego.speed,
        crashed=events.crashed,
        out_of_road=events.out_of_road,
        arrived=events.arrived,
        done=events.done,
    )


def finish_transition(
    env: Any, state: Any, new_state: Any, terms: dict[str, jax.Array]
) -> tuple[Any, jax.Array, jax.Array, jax.Array, dict]:
    """The end of every scene ``transition``: freeze a finished episode, sum the reward, build
    the flags and ``info``.

    A step on a finished episode (``state.done``) keeps ``state`` and earns nothing.

    Args:
        env: the scene environment (its ``end_flags``, ``metrics`` and ``timed_out``).
        state: the state before the step.
        new_state: the state after it.
        terms: the step's reward terms, name → () float32.

    Returns:
        ``(state, reward, terminated, truncated, info)`` as ``SceneEnv.transition``.
    """
    frozen = state.done
    new_state = jax.tree_util.tree_map(
        lambda old, new: jnp.where(frozen, old, new), state, new_state
    )
    reward = jnp.where(frozen, 0.0, sum(terms.values()))
    terms = {k: jnp.where(frozen, 0.0, v) for k, v in terms.items()}
    terminated, truncated = env.end_flags(new_state)
    info = {
        "reward_terms": terms,
        "metrics": env.metrics(new_state),
        "crashed": new_state.crashed,
        "out_of_road": new_state.out_of_road,
        "arrived": new_state.arrived,
        "timeout": env.timed_out(new_state),
    }
    return new_state, reward, terminated, truncated, info


def check_position(owner: str, position: Any) -> jax.Array:
    """A (2,) float world position for ``step_to``, else a ``ValueError`` naming ``owner``."""
    position = jnp.asarray(position)
    if position.shape != (2,) or not jnp.issubdtype(position.dtype, jnp.floating):
        raise ValueError(
            f"{owner}: position must be one float world position of shape (2,) [x, y] in m; "
            f"got shape {position.shape}, dtype {position.dtype}. Batch with jax.vmap."
        )
    return position


def observation_spec(config: Any, vector_size: int) -> tuple[Any, Any]:
    """``(shape, dtype)`` of one observation of ``config.observation`` mode (dicts in "both")."""
    bev = (config.bev.size_px, config.bev.size_px, 5)
    if config.observation == "vector":
        return (vector_size,), jnp.float32
    if config.observation == "bev":
        return bev, jnp.uint8
    return {"vector": (vector_size,), "bev": bev}, {"vector": jnp.float32, "bev": jnp.uint8}


def episode_timed_out(state: Any) -> jax.Array:
    """() bool, the time limit ended the episode (``state.step`` reached ``state.time_limit``
    without a crash, leaving the road or arrival)."""
    terminal = state.crashed | state.out_of_road | state.arrived
    return events_lib.time_limit_reached(state.step, state.time_limit, terminal)


def episode_end_flags(state: Any, timeout_is_terminal: bool) -> tuple[jax.Array, jax.Array]:
    """``(terminated, truncated)``: the time limit truncates unless ``timeout_is_terminal``."""
    terminal = state.crashed | state.out_of_road | state.arrived
    timed_out = episode_timed_out(state)
    if timeout_is_terminal:
        return terminal | timed_out, jnp.zeros((), bool)
    return terminal, timed_out


def episode_metrics(state: Any, completion: jax.Array) -> dict[str, jax.Array]:
    """The episode metrics (``METRIC_NAMES``) of a scene state, given its road completion."""
    completion = jnp.where(state.arrived, 1.0, completion)
    f32 = jnp.float32
    return {
        "success": (state.arrived & ~state.crashed & ~state.out_of_road).astype(f32),
        "road_completion": completion.astype(f32),
        "collision": (state.crashed | state.out_of_road).astype(f32),
        "passed_cars": state.passed_count.astype(f32),
        "timeout": episode_timed_out(state).astype(f32),
        "mean_speed": (state.speed_sum / jnp.maximum(state.step, 1)).astype(f32),
    }


def vector_observation(config: HighwayConfig, state: EnvState) -> jax.Array:
    """Compact vector observation, float32 of length 7 + 5 K.

    Ego features: speed / v_max, heading relative to the road (rad), lateral offset from the
    current lane centre / lane width, distances to the right and left road edges / 10 m, the
    remaining fraction of the road and the remaining fraction of the time limit (so that a time
    limit treated as terminal keeps the observation Markov). Then the K = ``num_nearest``
    nearest valid vehicles within ``perception_range_m``, nearest first, each [present, dx / R,
    dy / R, relative heading (rad), speed / v_max] in the ego frame (x ahead, y left, R the
    perception range); absent slots are 0.
    """
    road, ego, traffic = state.road, state.ego, state.traffic
    s, d = road_lib.to_frenet(road, jnp.stack([ego.x, ego.y]))
    lane = road_lib.lane_index(road, d)
    right, left = road_lib.edges(road)
    rel_heading = ego.heading - road_lib.heading_at(road, s)
    ego_feat = jnp.stack(
        [
            ego.speed / config.ego_max_speed,
            jnp.arctan2(jnp.sin(rel_heading), jnp.cos(rel_heading)),
            (d - road_lib.lane_center(road, lane)) / road.lane_width,
            (d - right) / 10.0,
            (left - d) / 10.0,
            jnp.clip((road.length - s) / road.length, 0.0, 1.0),
            1.0 - state.step / jnp.maximum(state.time_limit, 1),
        ]
    )
    return jnp.concatenate([ego_feat, nearest_vehicle_features(config, ego, traffic)]).astype(
        jnp.float32
    )


def nearest_vehicle_features(config: Any, ego: Ego, traffic: Any) -> jax.Array:
    """(5 K,) float32: the K = ``num_nearest`` nearest valid vehicles within
    ``perception_range_m``, nearest first, each [present, dx / R, dy / R, relative heading (rad),
    speed / v_max] in the ego frame (x ahead, y left, R the perception range); absent slots 0.

    Args:
        config: static config (``num_nearest``, ``perception_range_m``, ``ego_max_speed``).
        ego: the ego (world frame).
        traffic: (N,) vehicles with world ``x``, ``y``, ``heading``, ``speed`` and ``valid``.
    """
    dx, dy = traffic.x - ego.x, traffic.y - ego.y
    cos, sin = jnp.cos(ego.heading), jnp.sin(ego.heading)
    fx, fy = cos * dx + sin * dy, -sin * dx + cos * dy
    dist = jnp.hypot(dx, dy)
    visible = traffic.valid & (dist <= config.perception_range_m)
    k = min(config.num_nearest, traffic.x.shape[0])
    _, nearest = jax.lax.top_k(-jnp.where(visible, dist, jnp.inf), k)
    r = config.perception_range_m
    dh = traffic.heading - ego.heading
    feats = jnp.stack(
        [
            jnp.ones_like(fx),
            fx / r,
            fy / r,
            jnp.arctan2(jnp.sin(dh), jnp.cos(dh)),
            traffic.speed / config.ego_max_speed,
        ],
        axis=-1,
    )[nearest]
    feats = feats * visible[nearest][:, None]
    if k < config.num_nearest:
        feats = jnp.concatenate([feats, jnp.zeros((config.num_nearest - k, VEHICLE_FEATURES))])
    return feats.reshape(-1)
