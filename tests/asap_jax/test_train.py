"""Training loop: learning on a toy task, determinism, multi-seed, evaluation, compact replay."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.acting import evaluate, summarise_episodes
from asap_jax.agents.ppo import PPOConfig, make_ppo
from asap_jax.agents.sac import SACConfig, make_sac
from asap_jax.testing.fakes import (
    FAST_COMPILE,
    MAX_STEPS,
    PointMass,
    PointMassParams,
    fast_jit,
    render,
)
from asap_jax.training import CompactReplay, TrainConfig, compile_run, make_train, run
from envs.validation import NonFiniteLossError

RANDOM_POLICY_RETURN = -15.0  # uniform random actions on the point mass (≈ −15)
SOLVED_RETURN = -4.5  # the optimal policy scores ≈ −3


def _sac(env, **overrides):
    config = SACConfig(
        hidden_sizes=(64, 64), actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, **overrides
    )
    return make_sac(config, env.observation_shape, env.observation_dtype, env.action_size)


def test_sac_solves_the_point_mass_task():
    env = PointMass()
    config = TrainConfig(
        num_chunks=5,
        iterations_per_chunk=250,
        num_envs=4,
        batch_size=64,
        replay_capacity=20_000,
        min_replay_size=256,
        eval_episodes=32,
        eval_max_steps=MAX_STEPS + 5,
    )
    _, history = run(
        config, env, env.default_params, _sac(env), key=jax.random.key(0), progress=False
    )
    first, last = history.records[0], history.records[-1]
    assert last["env_steps"] == 5 * 250 * 4
    assert last["train/updates"] == 250
    assert last["eval/return"] > SOLVED_RETURN, history.curve("eval/return")
    assert last["eval/success"] >= 0.9
    assert last["eval/ended"] == 1.0
    assert first["train/episode_return"] < 0.5 * RANDOM_POLICY_RETURN  # started near random
    assert last["train/alpha"] < 0.2  # temperature tuned down from its initial value
    for name in ("critic_loss", "actor_loss", "alpha_loss", "entropy", "q_mean", "success"):
        assert np.isfinite(last[f"train/{name}"]), name


def test_ppo_solves_the_point_mass_task():
    env = PointMass()
    ppo = make_ppo(
        PPOConfig(num_epochs=4, minibatch_size=128),
        env.observation_shape,
        env.observation_dtype,
        env.action_size,
    )
    config = TrainConfig(
        num_chunks=4,
        iterations_per_chunk=10,
        num_envs=16,
        rollout_steps=32,
        eval_episodes=32,
        eval_max_steps=MAX_STEPS + 5,
    )
    _, history = run(
        config,
        env,
        env.default_params,
        ppo,
        key=jax.random.key(0),
        progress=False,
        compiler_options=FAST_COMPILE,
    )
    last = history.records[-1]
    assert last["env_steps"] == 4 * 10 * 16 * 32
    assert last["train/updates"] == 10 * 4 * (16 * 32 // 128)
    assert last["eval/return"] > SOLVED_RETURN, history.curve("eval/return")
    assert last["eval/success"] >= 0.9
    for name in ("policy_loss", "value_loss", "approx_kl", "clip_fraction", "entropy"):
        assert np.isfinite(last[f"train/{name}"]), name


def test_vmapped_seeds_are_deterministic_and_key_sensitive():
    env = PointMass()
    config = TrainConfig(
        num_chunks=2,
        iterations_per_chunk=20,
        num_envs=2,
        batch_size=16,
        replay_capacity=1000,
        min_replay_size=16,
        eval_episodes=4,
        eval_max_steps=MAX_STEPS,
    )
    sac = make_sac(SACConfig(hidden_sizes=(16,)), (2,), jnp.float32, 2)
    state, history = run(
        config,
        env,
        env.default_params,
        sac,
        seeds=[0, 0, 1],
        progress=False,
        compiler_options=FAST_COMPILE,
    )
    assert state.env_steps.shape == (3,)
    for record in history.records:
        for name in ("train/critic_loss", "train/episode_return", "eval/return"):
            same_a, same_b, other = record[name]
            assert same_a == same_b, name
            assert same_a != other, name
    assert history.records[-1]["env_steps"] == 2 * 20 * 2


def test_updates_wait_for_min_replay_size_and_warmup_actions_ignore_the_actor():
    env = PointMass()
    config = TrainConfig(
        num_chunks=1,
        iterations_per_chunk=3,
        num_envs=2,
        rollout_steps=2,
        batch_size=4,
        replay_capacity=64,
        min_replay_size=8,
        random_steps=4,
    )
    sac = make_sac(SACConfig(hidden_sizes=(8,)), (2,), jnp.float32, 2)
    trainer = make_train(config, env, env.default_params, sac)
    iteration, init = fast_jit(trainer.iteration), fast_jit(trainer.init)
    ts = init(jax.random.key(0))
    sizes, updates = [], []
    for _ in range(3):
        ts, metrics = iteration(ts)
        sizes.append(int(metrics["replay_size"]))
        updates.append(float(metrics["updates"]))
    assert sizes == [4, 8, 12]
    assert updates == [0.0, 1.0, 1.0]
    assert int(ts.agent.num_updates) == 2

    # Slots 0..3 come from env steps 0..3 (< random_steps): uniform actions that do not depend
    # on the actor. Slots 4..7 come from the actor.
    ts_a = init(jax.random.key(0))
    ts_b = ts_a.replace(agent=init(jax.random.key(99)).agent)
    for _ in range(2):
        ts_a, _ = iteration(ts_a)
        ts_b, _ = iteration(ts_b)
    actions_a, actions_b = np.asarray(ts_a.replay.data.action), np.asarray(ts_b.replay.data.action)
    np.testing.assert_array_equal(actions_a[:4], actions_b[:4])
    assert not np.allclose(actions_a[4:8], actions_b[4:8])


def test_evaluate_matches_a_hand_computed_zero_action_rollout():
    env = PointMass()
    key = jax.random.key(7)
    num = 64
    episodes = fast_jit(
        lambda k: evaluate(env, env.default_params, lambda o, _: jnp.zeros_like(o), k, num, 30)
    )(key)
    reset_key, _ = jax.random.split(key)
    p0 = jax.vmap(lambda k: env.reset(k, env.default_params)[0])(jax.random.split(reset_key, num))
    d = np.linalg.norm(np.asarray(p0), axis=1)
    start_in_goal = d < 0.1
    returns = np.where(start_in_goal, -d, -MAX_STEPS * d)
    np.testing.assert_allclose(episodes["return"], returns, rtol=1e-5)
    np.testing.assert_array_equal(episodes["length"], np.where(start_in_goal, 1, MAX_STEPS))
    np.testing.assert_array_equal(episodes["success"], start_in_goal)
    np.testing.assert_allclose(episodes["final_distance"], d, rtol=1e-5)
    np.testing.assert_array_equal(episodes["ended"], 1.0)
    summary = summarise_episodes(episodes)
    np.testing.assert_allclose(summary["return"], returns.mean(), rtol=1e-5)
    np.testing.assert_allclose(summary["return_std"], returns.std(), rtol=1e-4)


def test_evaluate_with_a_short_budget_counts_unfinished_episodes_as_they_stand():
    env = PointMass()
    episodes = evaluate(
        env, env.default_params, lambda o, _: jnp.zeros_like(o), jax.random.key(0), 8, 5
    )
    unfinished = episodes["ended"] == 0
    assert unfinished.any()
    assert float(episodes["length"].max()) <= 5
    np.testing.assert_array_equal(episodes["length"][unfinished], 5)
    np.testing.assert_array_equal(episodes["success"][unfinished], 0.0)
    assert np.all(episodes["final_distance"][unfinished] > 0)


class _NoReset(PointMass):
    """The point mass without its auto-reset: an ended episode stands still."""

    def step(self, key, state, action, params):
        done_before = (state.time >= MAX_STEPS) | (jnp.linalg.norm(state.pos) < 0.1)
        obs, next_state, reward, terminated, truncated, info = super().step(
            key, state, action, params
        )
        kept = jax.tree.map(
            lambda a, b: jnp.where(done_before, a, b),
            state,
            next_state.replace(pos=info["scene"], time=state.time + 1),
        )
        return (
            info["final_observation"],
            kept,
            jnp.where(done_before, 0.0, reward),
            terminated | done_before,
            truncated,
            info,
        )


def test_one_evaluator_gives_the_same_episodes_with_and_without_auto_reset():
    policy = lambda o, _: -o  # drives to the goal
    auto = evaluate(PointMass(), PointMassParams(), policy, jax.random.key(2), 16, 30)
    frozen = evaluate(_NoReset(), PointMassParams(), policy, jax.random.key(2), 16, 30)
    chex.assert_trees_all_close(auto, frozen)


def test_compact_replay_trains_exactly_like_storing_observations():
    env = PointMass(image=True)
    config = TrainConfig(
        num_chunks=1,
        iterations_per_chunk=4,
        num_envs=2,
        rollout_steps=3,
        batch_size=8,
        replay_capacity=64,
        min_replay_size=8,
    )
    # MLP on the flattened 16×16×2 image keeps this test free of conv compile time.
    sac = make_sac(SACConfig(hidden_sizes=(16,)), env.observation_shape, jnp.uint8, 2)
    compact = CompactReplay(render_fn=render, scene_fn=lambda state: state.pos)
    full_trainer = make_train(config, env, env.default_params, sac)
    compact_trainer = make_train(config, env, env.default_params, sac, compact=compact)
    assert compact_trainer.replay.bytes_per_item * 30 < full_trainer.replay.bytes_per_item

    key = jax.random.key(3)
    full, _ = fast_jit(lambda k: full_trainer.chunk(full_trainer.init(k)))(key)
    small, _ = fast_jit(lambda k: compact_trainer.chunk(compact_trainer.init(k)))(key)
    assert small.replay.data.obs.shape == (64, 2)  # scenes, not images
    filled = int(small.replay.size)
    assert filled == 4 * 3 * 2
    for field in ("obs", "next_obs"):
        scenes = getattr(small.replay.data, field)[:filled]
        stored = getattr(full.replay.data, field)[:filled]
        np.testing.assert_array_equal(jax.vmap(render)(scenes), stored)
    # Same sampled batches after re-rendering → the very same SAC updates.
    jax.tree.map(np.testing.assert_array_equal, small.agent, full.agent)


def test_a_replay_larger_than_memory_fails_at_construction_naming_the_option():
    env = PointMass(image=True)
    sac = make_sac(SACConfig(hidden_sizes=(8,)), env.observation_shape, jnp.uint8, 2)
    config = TrainConfig(replay_capacity=10**10, min_replay_size=1)
    with pytest.raises(MemoryError, match=r"replay_capacity"):
        make_train(config, env, env.default_params, sac)


def test_mismatched_agent_and_env_are_rejected():
    env = PointMass()
    wrong_actions = make_sac(SACConfig(hidden_sizes=(8,)), (2,), jnp.float32, 3)
    with pytest.raises(ValueError, match="action_size"):
        make_train(TrainConfig(), env, env.default_params, wrong_actions)
    wrong_obs = make_sac(SACConfig(hidden_sizes=(8,)), (5,), jnp.float32, 2)
    with pytest.raises(ValueError, match="observation_shape"):
        make_train(TrainConfig(), env, env.default_params, wrong_obs)


def test_a_policy_with_the_wrong_action_shape_is_rejected():
    env = PointMass()
    with pytest.raises(ValueError, match="actions of shape"):
        evaluate(
            env,
            env.default_params,
            lambda o, _: jnp.zeros((o.shape[0], 3)),
            jax.random.key(0),
            4,
            5,
        )


def test_ppo_rollout_must_divide_into_minibatches():
    env = PointMass()
    ppo = make_ppo(PPOConfig(minibatch_size=64), (2,), jnp.float32, 2)
    with pytest.raises(ValueError, match="minibatch_size"):
        make_train(TrainConfig(num_envs=3, rollout_steps=7), env, env.default_params, ppo)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"num_envs": 0}, "num_envs"),
        ({"batch_size": 2.5}, "batch_size"),
        ({"random_steps": -1}, "random_steps"),
        ({"min_replay_size": 200, "replay_capacity": 100}, "min_replay_size"),
        (
            {"num_envs": 64, "rollout_steps": 4, "replay_capacity": 100, "min_replay_size": 1},
            "replay_capacity",
        ),
    ],
)
def test_bad_train_config_values_are_rejected(overrides, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**overrides)


def test_run_needs_exactly_one_of_key_and_seeds():
    env = PointMass()
    sac = make_sac(SACConfig(hidden_sizes=(8,)), (2,), jnp.float32, 2)
    with pytest.raises(ValueError, match="exactly one"):
        run(
            TrainConfig(),
            env,
            env.default_params,
            sac,
            progress=False,
            compiler_options=FAST_COMPILE,
        )


def test_run_starts_from_a_given_agent_state_and_critic_pretraining_keeps_the_actor():
    env = PointMass()
    sac = make_sac(SACConfig(hidden_sizes=(8,), freeze_actor_updates=10**6), (2,), jnp.float32, 2)
    pretrained = fast_jit(sac.init)(jax.random.key(42))
    init_state = fast_jit(sac.init_from)(jax.random.key(0), actor_params=pretrained.actor_params)
    config = TrainConfig(
        num_chunks=1,
        iterations_per_chunk=10,
        num_envs=2,
        batch_size=8,
        replay_capacity=100,
        min_replay_size=8,
        eval_every_chunks=0,
    )
    state, history = run(
        config,
        env,
        env.default_params,
        sac,
        key=jax.random.key(1),
        init_state=init_state,
        progress=False,
        compiler_options=FAST_COMPILE,
    )
    jax.tree.map(np.testing.assert_array_equal, state.agent.actor_params, pretrained.actor_params)
    assert float(state.agent.log_alpha) == float(init_state.log_alpha)
    assert int(state.agent.num_updates) == history.records[-1]["train/updates"] > 0
    assert history.records[-1]["train/actor_frozen"] == 1.0
    assert not np.allclose(
        jax.tree.leaves(state.agent.critic_params)[0], jax.tree.leaves(init_state.critic_params)[0]
    )


def test_non_finite_losses_stop_the_run_and_save_nothing(tmp_path):
    env = PointMass()
    sac = make_sac(SACConfig(hidden_sizes=(8,)), (2,), jnp.float32, 2)
    state = fast_jit(sac.init)(jax.random.key(0))
    broken = state.replace(critic_params=jax.tree.map(lambda x: x * jnp.nan, state.critic_params))
    config = TrainConfig(
        num_chunks=2,
        iterations_per_chunk=4,
        num_envs=2,
        batch_size=8,
        replay_capacity=100,
        min_replay_size=8,
        eval_every_chunks=0,
        checkpoint_every_chunks=1,
    )
    with pytest.raises(NonFiniteLossError, match=r"chunk 1 .*critic_loss=nan.*Likely causes"):
        run(
            config,
            env,
            env.default_params,
            sac,
            key=jax.random.key(1),
            init_state=broken,
            run_dir=tmp_path,
            progress=False,
            tensorboard=False,
            compiler_options=FAST_COMPILE,
        )
    checkpoints = tmp_path / "checkpoints"
    assert not checkpoints.exists() or not any(checkpoints.iterdir())


def test_programs_compiled_once_serve_several_runs_and_the_chunk_is_not_retraced():
    env = PointMass()
    config = TrainConfig(
        num_chunks=2,
        iterations_per_chunk=3,
        num_envs=2,
        batch_size=8,
        replay_capacity=64,
        min_replay_size=8,
        eval_episodes=2,
        eval_max_steps=4,
    )
    sac = _sac(env)
    programs = compile_run(config, env, env.default_params, sac, compiler_options=FAST_COMPILE)
    _, first = run(
        config,
        env,
        env.default_params,
        sac,
        key=jax.random.key(0),
        progress=False,
        programs=programs,
    )
    assert first.compile_time_s > 0 and env.traces["step"] > 0
    traced = dict(env.traces)  # while the chunk and the evaluator were compiled
    longer = dataclasses.replace(config, num_chunks=3)
    _, second = run(
        longer,
        env,
        env.default_params,
        sac,
        key=jax.random.key(1),
        progress=False,
        programs=programs,
    )
    assert second.compile_time_s == 0.0 and len(second.records) == 3
    assert env.traces == traced  # five chunks and two evaluations, nothing retraced


def test_programs_for_another_config_or_seed_count_are_refused():
    env = PointMass()
    config = TrainConfig(num_chunks=1, iterations_per_chunk=1, batch_size=8, min_replay_size=8)
    programs = compile_run(config, env, env.default_params, _sac(env))
    other = dataclasses.replace(config, batch_size=16)
    with pytest.raises(ValueError, match=r"batch_size: 8 \(programs\) vs 16 \(run\)"):
        run(other, env, env.default_params, _sac(env), key=jax.random.key(0), programs=programs)
    with pytest.raises(ValueError, match="programs for a single seed"):
        run(config, env, env.default_params, _sac(env), seeds=[0, 1], programs=programs)
