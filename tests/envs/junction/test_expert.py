"""The junction expert (``envs.junction.expert``): its settings are checked, on a small batch
of roundabout episodes with the demonstrations' perturbation it arrives above a floor, above a
bend's speed cap it brakes hard enough to reach it, the path it plans for its conflict test
keeps under the caps, and the vector observation's route preview shows the path it drives.

Over 256 episodes it arrives in 92 % with 2 % collisions (README); the floor here is one
fixed-seed batch of 8, deterministic on one machine, so it catches a regression, not a small
drift."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import ego as ego_lib
from envs.junction import expert as expert_lib
from envs.lanegraph.geometry import LANE_ARC, LANE_STRAIGHT, lane_pose

EPISODES = 8


@pytest.mark.parametrize(
    "field, value", [("desired_speed", -1.0), ("noise_std", math.nan), ("conflict_margin_m", -0.5)]
)
def test_bad_settings_are_refused_with_the_field_named(field, value):
    with pytest.raises(ValueError, match=field):
        expert_lib.JunctionExpertConfig(**{field: value})


@pytest.mark.slow
def test_expert_arrives_without_crashing_on_a_small_roundabout_batch():
    env, params = envs.make("roundabout")
    expert = expert_lib.JunctionExpertConfig()
    reset_keys, run_keys = jnp.split(jax.random.split(jax.random.key(3), 2 * EPISODES), 2)
    states = jax.jit(jax.vmap(env.reset_state, (0, None)))(reset_keys, params)
    num_steps = int(np.max(np.asarray(states.time_limit)))  # every episode ends by then

    def episode(state, run_key):
        final, trace = expert_lib.drive(env, params, expert, state, run_key, num_steps)
        return final, jnp.any(trace.live & trace.info.waiting)

    final, waited = jax.jit(jax.vmap(episode))(states, run_keys)
    arrived = np.asarray(final.arrived & ~final.crashed & ~final.out_of_road)
    print(f"roundabout expert: {arrived.sum()}/{EPISODES} arrived, waited in {waited.sum()}")
    assert arrived.sum() >= 5
    assert np.asarray(final.crashed).sum() <= 2
    assert np.any(np.asarray(waited))  # it met traffic at a junction and yielded


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["roundabout", "intersection"])
def test_the_route_preview_shows_where_the_expert_drives(scenario):
    """The preview point 10 m ahead (ego frame, ``envs.junction.env.ROUTE_PREVIEW_M``) against
    where the unperturbed expert, which follows lane centres, actually is 10 m later, over the
    windows in which it keeps its lane (a lane change leaves the previewed lane)."""
    from envs.junction import route as route_lib
    from envs.junction.env import EGO_FEATURES, ROUTE_PREVIEW_M

    env, params = envs.make(scenario, num_maps=1)
    expert = expert_lib.JunctionExpertConfig(noise_std=0.0)
    steps = 400

    def body(carry, k):
        st, memory = carry
        e = st.ego
        xy = jnp.stack([e.x, e.y])
        lane = route_lib.localize(env.bank, st.map_id, st.route_idx, xy, e.heading).lane
        action, new_memory, _ = expert_lib.expert_step(env, expert, st, memory, k)
        obs = env.observe(st, params)
        new = env.transition(k, st, lambda e: ego_lib.bicycle_step(env.config, e, action), params)
        keeps = (memory.target_lane < 0) | (memory.target_lane == lane)
        return (new[0], new_memory), (obs, jnp.stack([e.x, e.y, e.heading]), st.done, keeps)

    @jax.jit
    def rollout(key):
        state = env.reset_state(key, params)
        init = (state, expert_lib.initial_memory())
        return jax.lax.scan(body, init, jax.random.split(key, steps))[1]

    obs, pose, done, keeps = map(np.asarray, rollout(jax.random.key(0)))
    live = int(np.argmax(done)) if done.any() else steps
    predicted = 10.0 * obs[:live, EGO_FEATURES + ROUTE_PREVIEW_M.index(10.0)]
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pose[:live, :2], axis=0).T))])
    pairs = []
    for t in range(live):
        later = np.searchsorted(travelled, travelled[t] + 10.0)
        if later >= live:
            break
        if keeps[t : later + 1].all():
            dx, dy = pose[later, :2] - pose[t, :2]
            pairs.append((predicted[t], -np.sin(pose[t, 2]) * dx + np.cos(pose[t, 2]) * dy))
    predicted, actual = np.asarray(pairs).T
    bends = np.abs(actual) > 1.0
    assert len(actual) > 100 and bends.sum() > 20, (len(actual), bends.sum())  # it turned
    errors = np.abs(predicted - actual)
    assert np.median(errors) < 0.3 and np.quantile(errors, 0.9) < 1.0, np.quantile(errors, 0.9)
    assert np.all(np.sign(predicted[bends]) == np.sign(actual[bends]))


def _straight_before_tight_bend(bank):
    """(map, route index, straight lane, its length, bend radius) of the tightest bend that a
    straight route lane runs into."""
    best = None
    for m in range(bank.lane_kind.shape[0]):
        for q in range(int(bank.ego_route_num[m])):
            for lane in np.asarray(bank.road_lanes[m, bank.ego_route[m, q]]):
                nxt = int(bank.route_next[m, 0, lane]) if lane >= 0 else -1
                if lane < 0 or nxt < 0 or bank.lane_kind[m, lane] != LANE_STRAIGHT:
                    continue
                if bank.lane_kind[m, nxt] == LANE_ARC:
                    r = float(bank.lane_geom[m, nxt, 2])
                    if best is None or r < best[-1]:
                        best = (m, q, int(lane), float(bank.lane_len[m, lane]), r)
    return best


def test_above_a_bends_cap_the_expert_brakes_as_hard_as_reaching_it_takes():
    """10 m before a tight bend at 8.7 m/s (its cap √(a_lat·r) is about half that) the expert
    brakes at least at (cap² − v²) / 2(distance + 1 m): IDM alone, tracking the cap profile,
    would ease off at −0.7 m/s² and reach the bend far above its cap."""
    env, params = envs.make("roundabout", traffic_density=0.0)
    expert = expert_lib.JunctionExpertConfig(noise_std=0.0)
    m, q, lane, length, radius = _straight_before_tight_bend(env.bank)
    assert radius < 10.0, radius
    state = env.reset_state(jax.random.key(0), params)
    distance, speed = 10.0, 8.7
    xy, heading = lane_pose(env.bank, m, lane, jnp.asarray(length - distance), jnp.asarray(0.0))
    x, y = xy[0], xy[1]
    ego = state.ego.replace(x=x, y=y, heading=heading, speed=jnp.asarray(speed))
    state = state.replace(map_id=jnp.asarray(m, jnp.int32), route_idx=jnp.asarray(q), ego=ego)
    action, _, _ = expert_lib.expert_step(
        env, expert, state, expert_lib.initial_memory(), jax.random.key(1)
    )
    cap2 = expert.lateral_accel_max * radius
    needed = (cap2 - speed**2) / (2.0 * (distance + 1.0))
    accel = float(action[1]) * env.config.accel_gain
    assert accel <= needed + 1e-3, (accel, needed)


def test_the_planned_path_keeps_under_the_curve_caps_and_brakes_to_a_stop():
    """``_plan_path``, the ego's path in the conflict test: accelerating, it slows to a 4-m/s
    cap 20 m ahead before reaching it and stays under it there; braking at 3 m/s² from 6 m/s,
    it stops after v²/2b = 6 m."""
    expert = expert_lib.JunctionExpertConfig()
    dt = expert.conflict_dt_s
    offsets = jnp.arange(80) * 0.5
    caps = jnp.where(offsets >= 20.0, 4.0, 1e4)
    go = np.asarray(expert_lib._plan_path(expert, jnp.float32(6.0), offsets, caps, 9.0, 2.0))
    speed = np.diff(go) / dt  # mean speed over each interval
    assert np.all(np.diff(go) >= 0.0)
    assert speed[0] > 6.0  # it accelerates first
    capped = (go[:-1] >= 20.0) & (go[1:] <= 39.0)  # the caps end with the 40-m scan
    assert capped.sum() >= 3
    assert np.all(speed[capped] <= 4.0 + 1e-4)
    brake = np.asarray(expert_lib._plan_path(expert, jnp.float32(6.0), offsets, caps, 9.0, -3.0))
    np.testing.assert_allclose(brake[-1], 6.0**2 / (2 * 3.0), atol=1e-4)
    np.testing.assert_allclose(brake[-1], brake[-4], atol=1e-6)  # standing
