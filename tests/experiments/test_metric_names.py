"""One vocabulary of metric names: the evaluator's, in the pipeline, the comparison and reports."""

import jax
import jax.numpy as jnp
import numpy as np

import envs
from asap_jax import acting
from asap_jax.skill_env import SkillEnv
from experiments import arena, report, summary


def test_the_pipeline_the_comparison_and_the_reports_use_the_evaluators_names():
    env, params = envs.make(
        "highway", num_blocks=0, first_block_m=80.0, spawn_range_m=60.0, max_vehicles=16
    )
    skill_env = SkillEnv(env, skill="paper", horizon=10)
    zeros = lambda obs, _: jnp.zeros((obs.shape[0], skill_env.action_size))
    per_episode = jax.eval_shape(
        lambda k: acting.evaluate(skill_env, params, zeros, k, 2, 3), jax.random.key(0)
    )
    names = set(per_episode)
    assert names == {*acting.EPISODE_NAMES, *envs.highway.env.METRIC_NAMES}
    assert set(summary.SUMMARY_METRICS) == names  # summary.json
    assert set(report.METRIC_TITLES) <= names and set(report.METRICS) <= names
    assert set(arena.FINAL_METRICS) <= names  # the comparison's final.json
    logged = jax.eval_shape(acting.summarise_episodes, per_episode)  # eval/<name> in training
    assert set(logged) == names | {"return_std"}


def test_the_summary_gives_mean_spread_and_standard_error():
    ones = {name: np.ones(2, np.float32) for name in summary.SUMMARY_METRICS}
    seeds = [dict(ones, success=np.array([1.0, 0.0])), dict(ones, success=np.array([1.0, 1.0]))]
    out = summary.summarise(seeds)
    success = out["metrics"]["success"]
    assert success["mean"] == 0.75 and success["std"] == np.sqrt(0.1875)
    assert np.isclose(success["sem"], np.std([1, 0, 1, 1], ddof=1) / 2.0)
    assert success["std_over_seeds"] == 0.25
    assert [s["success"] for s in out["per_seed"]] == [0.5, 1.0]
    single = summary.summarise([{name: np.ones(1) for name in summary.SUMMARY_METRICS}])
    assert single["metrics"]["success"]["sem"] == 0.0
