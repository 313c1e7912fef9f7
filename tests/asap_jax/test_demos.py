"""Demonstration collection, files (round trip and rejection of bad files) and segments."""

import json

import jax
import numpy as np
import pytest

import envs
from asap_jax import demos as demos_lib
from asap_jax.experts import RuleExpertConfig

TINY = dict(num_blocks=0, first_block_m=80.0, spawn_range_m=60.0, max_vehicles=16)


@pytest.fixture(scope="module")
def tiny():
    env, params = envs.make("highway", **TINY)
    demos = demos_lib.collect_rule_expert(
        env, params, jax.random.PRNGKey(0), num_episodes=3, horizon=5, max_steps=200
    )
    return env, params, demos


def test_rule_expert_drives_the_tiny_road_to_the_end(tiny):
    _, _, demos = tiny
    assert demos.states.shape == (3, 201, 5)
    assert demos.success.all()
    x_end = demos.states[np.arange(3), demos.lengths - 1, 0]
    assert np.all(x_end > 80.0 - 5.0 - 1.0)
    # Controls are the clipped expert actions while the episode runs, NaN afterwards.
    inside = np.arange(200)[None, :] < (demos.lengths - 1)[:, None]
    assert np.all(np.abs(demos.controls[inside]) <= 1.0)
    assert np.all(np.isnan(demos.controls[~inside]))


def test_expert_perturbation_diversifies_episodes():
    env, params = envs.make("highway", **TINY)
    a = demos_lib.collect_rule_expert(
        env,
        params,
        jax.random.PRNGKey(0),
        num_episodes=1,
        horizon=5,
        max_steps=50,
        expert=RuleExpertConfig(noise_std=0.0),
    )
    b = demos_lib.collect_rule_expert(
        env,
        params,
        jax.random.PRNGKey(0),
        num_episodes=1,
        horizon=5,
        max_steps=50,
        expert=RuleExpertConfig(noise_std=0.2),
    )
    assert not np.allclose(a.controls[0, :40], b.controls[0, :40])


def test_file_round_trip(tiny, tmp_path):
    env, params, demos = tiny
    path = demos_lib.save(demos, tmp_path / "d.npz")
    loaded = demos_lib.load(path, env.reset_state(jax.random.PRNGKey(0), params))
    np.testing.assert_array_equal(loaded.states, demos.states)
    np.testing.assert_array_equal(loaded.lengths, demos.lengths)
    np.testing.assert_array_equal(loaded.success, demos.success)
    for a, b in zip(
        jax.tree_util.tree_leaves(loaded.scenes),
        jax.tree_util.tree_leaves(demos.scenes),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert loaded.horizon == 5 and loaded.metadata["expert"] == "rule"


def test_bad_files_are_rejected_with_clear_errors(tiny, tmp_path):
    env, params, demos = tiny
    template = env.reset_state(jax.random.PRNGKey(0), params)
    with pytest.raises(demos_lib.DemoFileError, match="does not exist"):
        demos_lib.load(tmp_path / "missing.npz", template)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file")
    with pytest.raises(demos_lib.DemoFileError, match="not a readable"):
        demos_lib.load(garbage, template)
    path = demos_lib.save(demos, tmp_path / "d.npz")
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}
    meta = json.loads(str(data["metadata"]))
    meta["format_version"] = 99
    np.savez(tmp_path / "v99.npz", **{**data, "metadata": np.asarray(json.dumps(meta))})
    with pytest.raises(demos_lib.DemoFileError, match="format version 99"):
        demos_lib.load(tmp_path / "v99.npz", template)
    np.savez(tmp_path / "short.npz", **{**data, "controls": data["controls"][:, :-1]})
    with pytest.raises(demos_lib.DemoFileError, match="controls must be"):
        demos_lib.load(tmp_path / "short.npz", template)
    other_env, other_params = envs.make("highway", **{**TINY, "max_vehicles": 20})
    with pytest.raises(demos_lib.DemoFileError, match="vehicle slots"):
        demos_lib.load(path, other_env.reset_state(jax.random.PRNGKey(0), other_params))


def test_segments_cut_each_episode_into_horizon_windows(tiny):
    _, _, demos = tiny
    seg = demos_lib.segments(demos)
    assert len(seg["episode"]) == demos.num_segments()
    assert seg["world"].shape[1:] == (6, 5)
    first = seg["world"][0]
    np.testing.assert_array_equal(first, demos.states[0, :6])
    # The scene of segment k starts where its world states start.
    k = 3
    e, i = seg["episode"][k], seg["index"][k]
    np.testing.assert_allclose(demos.scenes.ego.x[e, i], seg["world"][k, 0, 0])


def test_skill_agent_demonstrations_record_every_simulation_step():
    from asap_jax.skill_env import SkillEnv

    env, params = envs.make("highway", **TINY)
    senv = SkillEnv(env, skill="paper", horizon=5)

    def slow_straight(obs, key):
        del key
        return np.tile(np.array([0.0, 0.0, -0.2, 0.0], np.float32), (obs.shape[0], 1))

    demos = demos_lib.collect_skill_agent(
        senv, params, jax.random.PRNGKey(0), slow_straight, num_episodes=2, max_decisions=6
    )
    assert demos.states.shape == (2, 31, 5) and demos.horizon == 5
    assert np.all(np.isnan(demos.controls))
    assert demos.scenes.ego.x.shape == (2, 6)
    # Consecutive recorded positions advance along the road while the episode runs.
    inside = demos.states[0, : demos.lengths[0]]
    assert np.all(np.diff(inside[:, 0]) >= -1e-4)
    # The scene at each skill start is the recorded state at that step.
    np.testing.assert_allclose(demos.scenes.ego.x[0, 1], demos.states[0, 5, 0], atol=1e-5)


def test_a_file_from_another_configuration_is_refused(tiny, tmp_path):
    env, params, demos = tiny
    template = env.reset_state(jax.random.PRNGKey(0), params)
    settings = {"env": TINY, "expert": "rule", "rule_expert": {"noise_std": 0.0}, "seed": 1}
    path = demos_lib.save(demos, tmp_path / "d.npz", config=settings)
    assert demos_lib.load(path, template, config=settings).num_episodes == 3
    # Same array shapes, other settings: refused, with the differences.
    other = {**settings, "rule_expert": {"noise_std": 0.2}}
    with pytest.raises(
        demos_lib.DemoFileError, match=r"(?s)d\.npz was made with another.*noise_std: 0\.0 in file"
    ):
        demos_lib.load(path, template, config=other)
    # A file without a fingerprint (older versions) is refused when a configuration is expected.
    old = demos_lib.save(demos, tmp_path / "old.npz")
    with pytest.raises(demos_lib.DemoFileError, match=r"older version.*delete it to recollect"):
        demos_lib.load(old, template, config=settings)
    demos_lib.load(old, template)  # and read as before when none is
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(demos_lib.DemoFileError, match=r"empty\.npz is not a readable"):
        demos_lib.load(tmp_path / "empty.npz", template)


def test_each_scenario_family_takes_its_own_expert_settings(tiny):
    from envs.junction.expert import JunctionExpertConfig

    env, _, _ = tiny
    assert isinstance(demos_lib.rule_driver(env).config, RuleExpertConfig)
    junction, _ = envs.make("intersection", num_maps=1)
    driver = demos_lib.rule_driver(envs.AutoResetWrapper(junction))  # wrappers are seen through
    assert isinstance(driver.config, JunctionExpertConfig)
    with pytest.raises(ValueError, match="JunctionEnv takes a JunctionExpertConfig"):
        demos_lib.rule_driver(junction, RuleExpertConfig())
    with pytest.raises(ValueError, match="HighwayEnv takes a RuleExpertConfig"):
        demos_lib.collect_rule_expert(
            env,
            None,
            jax.random.PRNGKey(0),
            num_episodes=1,
            horizon=5,
            max_steps=10,
            expert=JunctionExpertConfig(),
        )


@pytest.fixture(scope="module")
def relabelled():
    """DAgger labels of a slow, straight skill policy on the tiny road (3 episodes)."""
    from asap_jax.skill_env import SkillEnv

    env, params = envs.make("highway", **TINY)
    senv = SkillEnv(env, skill="paper", horizon=5)
    slow = np.array([0.0, 0.0, -0.3, 0.0], np.float32)

    def act(policy_params, obs, key):
        del key
        return jax.numpy.tile(policy_params, (obs.shape[0], 1))

    expert = RuleExpertConfig(noise_std=0.0)
    make = lambda decisions: demos_lib.make_relabeller(
        senv, params, act, num_episodes=3, max_decisions=decisions, expert=expert
    )
    relabel = make(60)
    labels = relabel(slow, jax.random.PRNGKey(3))
    return senv, params, slow, expert, labels, make, relabel


def test_relabelled_states_are_the_policys_and_the_labels_the_experts(relabelled):
    senv, params, slow, expert, labels, *_ = relabelled
    e = 3
    assert labels.horizon == 5 and labels.states.shape[1:] == (6, 5)
    assert labels.scenes.ego.x.shape == (labels.num_episodes, 1)
    first = jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x[:, 0]), labels.scenes)
    assert not np.any(first.done)  # only decisions taken before the episode ended
    # Each label starts at its scene's ego state ...
    np.testing.assert_allclose(labels.states[:, 0, 0], first.ego.x, atol=1e-6)
    np.testing.assert_allclose(labels.states[:, 0, 3], first.ego.speed, atol=1e-6)
    # ... and is what the noise-free expert drives from that scene (the traffic is
    # deterministic), not what the policy drove.
    driver = demos_lib.rule_driver(senv, expert)
    for i in (0, e + 1, labels.num_episodes - 1):
        state = jax.tree_util.tree_map(lambda x, i=i: x[i], first)
        memory, rows = driver.memory0, []
        for _ in range(5):
            action, memory = driver.act(state, memory, jax.random.PRNGKey(0))
            state, *_ = senv.transition(
                jax.random.PRNGKey(0),
                state,
                lambda ego, action=action: envs.ego.bicycle_step(senv.config, ego, action),
                params,
            )
            rows.append([state.ego.x, state.ego.y, state.ego.heading, state.ego.speed])
        n = labels.lengths[i] - 1
        np.testing.assert_allclose(labels.states[i, 1 : 1 + n, :4], np.asarray(rows)[:n], atol=1e-4)
    # The policy moved the episodes on: decision 1's scene is decision 0's after the policy's
    # skill, not after the expert's label.
    second = jax.tree_util.tree_map(lambda x: x[e : 2 * e], first)
    for j in range(e):
        scene0 = jax.tree_util.tree_map(lambda x, j=j: x[j], first)
        _, moved, *_ = senv.step(jax.random.PRNGKey(0), scene0, slow, params)
        np.testing.assert_allclose(second.ego.x[j], moved.ego.x, atol=1e-4)
        assert abs(labels.states[j, -1, 3] - moved.ego.speed) > 0.5
    assert 0.0 <= labels.metadata["policy_success"] <= 1.0
    assert 0.0 <= labels.metadata["policy_collision"] <= 1.0
    assert labels.metadata["expert"] == "rule_relabelled"
    inside = np.arange(5)[None, :] < (labels.lengths - 1)[:, None]
    assert np.all(np.abs(labels.controls[inside]) <= 1.0)
    assert np.all(np.isnan(labels.controls[~inside]))


def test_decisions_after_every_episode_ended_label_nothing(relabelled):
    *_, labels, make, relabel = relabelled
    longer = make(120)(relabelled[2], jax.random.PRNGKey(3))
    assert labels.num_episodes < 3 * 60  # every episode ended inside the first budget
    assert longer.num_episodes == labels.num_episodes
    np.testing.assert_array_equal(longer.states, labels.states)
    # One compiled program serves any parameters (here: a faster policy).
    faster = relabel(np.array([0.0, 0.0, 0.6, 0.0], np.float32), jax.random.PRNGKey(3))
    assert faster.num_episodes < labels.num_episodes
    with pytest.raises(ValueError, match="max_decisions"):
        make(0)


def test_relabelled_labels_recover_like_demonstrations(relabelled):
    *_, labels, _, _ = relabelled
    seg = demos_lib.segments(labels)
    assert len(seg["episode"]) == int(np.sum(labels.lengths == 6))
    assert np.all(seg["index"] == 0)
