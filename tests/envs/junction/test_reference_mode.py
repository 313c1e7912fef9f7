"""The original's event and progress rules as options: end-of-skill checks, per-lane progress."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from asap_jax.skill_env import SkillEnv

HORIZON = 10


def _teleport(env):
    """A jitted transition that puts the ego at ``pose`` [x, y, heading]."""

    def move(key, state, pose, params):
        place = lambda ego: ego.replace(x=pose[0], y=pose[1], heading=pose[2])
        return env.transition(key, state, place, params)

    return jax.jit(move)


@pytest.fixture(scope="module")
def worlds():
    """The per-step rules and the original's on the same roundabout map."""
    made = {}
    for name, overrides in {
        "step": {},
        "reference": dict(event_every_steps=HORIZON, progress_rule="lane"),
    }.items():
        env, params = envs.make("roundabout", num_maps=1, **overrides)
        made[name] = (env, params, _teleport(env))
    return made


def _overlap_then_leave(env, params, move):
    """Reset, stand still 4 steps, sit on a traffic vehicle at step 5, go back to the spawn."""
    state = env.reset_state(jax.random.key(0), params)
    valid = np.flatnonzero(np.asarray(state.traffic.valid))
    assert valid.size > 0
    home = jnp.stack([state.ego.x, state.ego.y, state.ego.heading])
    history = []
    for t in range(1, HORIZON + 1):
        if t == 5:
            tr, j = state.traffic, int(valid[0])
            pose = jnp.stack([tr.x[j], tr.y[j], tr.heading[j]])
        else:
            pose = home
        state, reward, term, trunc, info = move(jax.random.key(t), state, pose, params)
        history.append((bool(state.crashed), bool(state.done), bool(state.crash_latched)))
    return state, history


def test_per_step_rule_ends_the_episode_at_the_crash(worlds):
    env, params, move = worlds["step"]
    state, history = _overlap_then_leave(env, params, move)
    crashed, done, latched = zip(*history, strict=True)
    assert crashed[4] and done[4] and not any(done[:4])
    assert int(state.step) == 5  # frozen from the crash on
    assert not any(latched)


def test_end_of_skill_rule_latches_the_crash_and_decides_at_the_skill_end(worlds):
    env, params, move = worlds["reference"]
    state, history = _overlap_then_leave(env, params, move)
    crashed, done, latched = zip(*history, strict=True)
    # The crash at step 5 is remembered, not decided: the episode runs on to the check.
    assert not any(done[:-1]) and not any(crashed[:-1])
    assert latched[4] and latched[8]
    assert crashed[-1] and done[-1] and not latched[-1]
    assert int(state.step) == HORIZON
    # Out of road is read at the check only: the ego is back on its spawn lane there.
    assert not bool(state.out_of_road)


def _drive_skills(world, skills, action):
    env, params, _ = world
    skill_env = SkillEnv(env, skill="reference", horizon=HORIZON)
    _, state = skill_env.reset(jax.random.key(3), params)
    step = jax.jit(skill_env.step)
    total = 0.0
    for k in range(skills):
        _, state, reward, term, trunc, info = step(jax.random.key(10 + k), state, action, params)
        total += float(info["reward_terms"]["progress"])
    return state, total


def test_lane_progress_sums_the_skills_gains_on_the_current_lane(worlds):
    # Straight-ahead reference skills: the ego follows its entry lane into the ring.
    ref, progress = _drive_skills(worlds["reference"], 8, jnp.array([0.0, 0.0, 0.3]))
    assert not bool(ref.done)
    travelled = float(ref.route_s - ref.start_s)  # kept in both modes (the completion metric)
    assert travelled > 20.0
    # The summed per-skill gains on the current lane match the distance along the route up to
    # the lanes' curvature difference, and the reward counts 10-m units of that sum.
    np.testing.assert_allclose(float(ref.lane_progress_m), travelled, rtol=0.15)
    assert progress == np.floor(float(ref.lane_progress_m) / 10.0)
    # Progress is booked at the skill ends: the check position is the ego's now.
    np.testing.assert_allclose(np.asarray(ref.check_xy), [ref.ego.x, ref.ego.y])


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (dict(event_every_steps=0), "event_every_steps"),
        (dict(event_every_steps=2.5), "event_every_steps"),
        (dict(progress_rule="skill"), "progress_rule"),
    ],
)
def test_bad_rule_settings_name_the_setting(overrides, match):
    with pytest.raises(ValueError, match=match):
        envs.make("roundabout", num_maps=1, **overrides)
