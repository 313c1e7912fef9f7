"""The scripted drivers of ``envs.junction.drivers`` arrive on every bank map (no traffic)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from asap_jax.skill_env import SkillEnv
from envs import ego as ego_lib
from envs.junction import drivers

SCENARIOS = ("roundabout", "intersection")
NUM_MAPS = 5


@pytest.fixture(scope="module", params=SCENARIOS)
def setup(request):
    env, params = envs.make(request.param, traffic_density=0.0, num_maps=NUM_MAPS)
    paths = drivers.route_paths(env)
    # One initial state per map: reset many keys, keep the first of each map id.
    states = jax.vmap(env.reset_state, (0, None))(
        jax.random.split(jax.random.PRNGKey(0), 64), params
    )
    ids = np.asarray(states.map_id)
    assert set(ids.tolist()) == set(range(NUM_MAPS))
    pick = np.array([int(np.argmax(ids == m)) for m in range(NUM_MAPS)])
    states = jax.tree_util.tree_map(lambda x: x[pick], states)
    return request.param, env, params, paths, states


def _tightest_radius(bank, paths_num, m):
    chain = drivers.route_chain(bank, m)
    kind = np.asarray(bank.lane_kind[m])[chain]
    radius = np.asarray(bank.lane_geom[m])[chain, 2]
    return float(radius[kind == 1].min())


def _rollout(step, states, num_steps):
    """vmap over maps of a ``lax.scan`` of ``step(key, state) -> state``; returns final states and
    the executed (T, 3) [x, y, heading] per map."""

    def one(key, state):
        def body(st, k):
            st = step(k, st)
            return st, jnp.stack([st.ego.x, st.ego.y, st.ego.heading])

        return jax.lax.scan(body, state, jax.random.split(key, num_steps))

    keys = jax.random.split(jax.random.PRNGKey(1), NUM_MAPS)
    return jax.jit(jax.vmap(one))(keys, states)


def _max_curvature(poses, final):
    """Max |dψ/ds| of each executed path over steps that moved ≥ 5 cm (until the episode end)."""
    out = []
    for m in range(poses.shape[0]):
        p = np.asarray(poses[m, : int(final.step[m])], np.float64)
        ds = np.hypot(*np.diff(p[:, :2], axis=0).T)
        dpsi = np.abs(np.angle(np.exp(1j * np.diff(p[:, 2]))))
        moving = ds > 0.05
        out.append(float(np.max(dpsi[moving] / ds[moving])))
    return np.array(out)


def _report(name, scenario, final, bank, paths):
    for m in range(NUM_MAPS):
        print(
            f"{name} {scenario} map {m}: arrived={bool(final.arrived[m])} "
            f"steps={int(final.step[m])}/{int(final.time_limit[m])} "
            f"tightest radius={_tightest_radius(bank, paths.num, m):.1f} m"
        )


def test_route_paths_are_connected_and_end_past_the_final_road(setup):
    scenario, env, _, paths, states = setup
    xy, s, num = np.asarray(paths.xy), np.asarray(paths.s), np.asarray(paths.num)
    for m in range(NUM_MAPS):
        gaps = np.hypot(*np.diff(xy[m, : num[m]], axis=0).T)
        assert gaps.max() < 0.6, (scenario, m, gaps.max())  # connected: no jumps between lanes
        assert np.all(np.diff(s[m]) >= 0.0)
        start = np.array([float(states.ego.x[m]), float(states.ego.y[m])])
        assert np.hypot(*(xy[m, 0] - start)) < 10.0  # the chain starts on the spawn lane
        # Its length covers the route (route_length is measured on the middle lanes).
        assert s[m, num[m] - 1] > float(env.bank.route_length[m]) - 30.0


def test_pure_pursuit_arrives_on_every_map(setup):
    scenario, env, params, paths, states = setup

    def step(key, st):
        action = drivers.pure_pursuit_action(env, paths, st)
        move = lambda e: ego_lib.bicycle_step(env.config, e, action)
        return env.transition(key, st, move, params)[0]

    num_steps = int(np.max(np.asarray(states.time_limit)))
    final, poses = _rollout(step, states, num_steps)
    _report("pure_pursuit", scenario, final, env.bank, paths)
    kappa = _max_curvature(poses, final)
    print(f"pure_pursuit {scenario}: max |curvature| per map {np.round(kappa, 3)} 1/m")
    assert not np.any(np.asarray(final.crashed | final.out_of_road))
    assert np.all(np.asarray(final.arrived)), np.asarray(final.arrived)
    assert np.all(np.asarray(final.step) < np.asarray(final.time_limit))
    # Bicycle limit: |κ| ≤ tan(max steer) / L.
    assert np.all(kappa <= np.tan(env.config.max_steer_rad) / env.config.wheelbase_m + 1e-3)


def _skill_rollout(skill_env, params, paths, states):
    def step(key, st):
        action = drivers.skill_action(skill_env, paths, st)
        return skill_env.step(key, st, action, params)[1]

    num_skills = int(np.max(np.asarray(states.time_limit))) // skill_env.horizon + 1
    return _rollout(step, states, num_skills)[0]


@pytest.mark.slow
def test_paper_skill_driver_arrives_on_every_map(setup):
    scenario, env, params, paths, states = setup
    skill_env = SkillEnv(env, skill="paper")
    final = _skill_rollout(skill_env, params, paths, states)
    _report("paper_skill", scenario, final, env.bank, paths)
    assert not np.any(np.asarray(final.crashed | final.out_of_road))
    assert np.all(np.asarray(final.arrived)), np.asarray(final.arrived)
