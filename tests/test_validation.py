"""Validation at the edge: every impossible or mistyped setting is refused with its field and value.

Host-side checks only (no compiled programs), so the whole file runs in a few seconds.
"""

from __future__ import annotations

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from asap_jax.agents.ppo import PPOConfig
from asap_jax.agents.replay import make_replay_buffer
from asap_jax.agents.sac import SACConfig
from asap_jax.experts import RuleExpertConfig
from asap_jax.priors import ActorPretrainConfig
from asap_jax.skills import RecoveryConfig, SkillSpace
from asap_jax.training import TrainConfig, check_chunk_metrics
from envs import validation
from envs.highway.config import BEVConfig, EnvParams, HighwayConfig, validate_params
from experiments import highway
from experiments.presets import EnvParamsOverrides, preset

NAN, INF = float("nan"), float("inf")


def _named(owner_field: str, value: str) -> str:
    """A regex: the message names ``owner_field`` and, after it, the value given."""
    return re.escape(owner_field) + r"\b.*got " + re.escape(value)


# ------------------------------------------------------------------ the examples


@pytest.mark.parametrize(
    ("override", "field", "value"),
    [
        ({"lane_width_range_m": (3.0, INF)}, "HighwayConfig.lane_width_range_m", "(3.0, inf)"),
        ({"first_block_m": NAN}, "HighwayConfig.first_block_m", "nan"),
        ({"idm_accel_max": 0.0}, "EnvParams.idm_accel_max", "0.0"),
        ({"lane_change_time": 0.0}, "EnvParams.lane_change_time", "0.0"),
        ({"traffic_max_speed": -1.0}, "EnvParams.traffic_max_speed", "-1.0"),
        ({"reward_crash": 1e39}, "EnvParams.reward_crash", "1e+39"),
        ({"slot_spacing_m": 1.0}, "HighwayConfig.slot_spacing_m", "1.0"),
        ({"lane_width_range_m": (2.0, 3.0)}, "lane_width_range_m", "(2.0, 3.0)"),
        ({"lane_change_min_length_m": 2.0}, "EnvParams.lane_change_min_length_m", "2.0"),
        ({"num_blocks": "3"}, "HighwayConfig.num_blocks", "'3' (str)"),
        ({"max_vehicles": 2.5}, "HighwayConfig.max_vehicles", "2.5 (float)"),
        ({"timeout_is_terminal": 1}, "HighwayConfig.timeout_is_terminal", "1 (int)"),
        ({"lane_counts": [4, 5.5]}, "HighwayConfig.lane_counts", "[4, 5.5] (list)"),
        ({"dt": INF}, "HighwayConfig.dt", "inf"),
        ({"bev": {"size_px": 4}}, "BEVConfig.size_px", "4"),
        ({"bev": {"meters_per_px": NAN}}, "BEVConfig.meters_per_px", "nan"),
        ({"idm_accel_max": "3"}, "EnvParams.idm_accel_max", "'3' (str)"),
        ({"idm_min_gap": 1e39}, "EnvParams.idm_min_gap", "1e+39"),  # finite, but not in float32
        ({"mobil_politeness": 1.5}, "EnvParams.mobil_politeness", "1.5"),
        ({"idm_delta": NAN}, "EnvParams.idm_delta", "nan"),
    ],
)
def test_impossible_env_settings_name_the_field_and_the_value(override, field, value):
    with pytest.raises(ValueError, match=_named(field, value)):
        envs.make("highway", **override)


def test_wrong_types_are_type_errors_too():
    with pytest.raises(TypeError, match=r"HighwayConfig\.num_blocks"):
        HighwayConfig(num_blocks="3")
    with pytest.raises(TypeError, match=r"SACConfig\.hidden_sizes"):
        SACConfig(hidden_sizes=(64.5,))
    with pytest.raises(TypeError, match=r"TrainConfig\.num_envs"):
        TrainConfig(num_envs=True)  # a bool is not a count


def test_slot_spacing_message_says_why():
    with pytest.raises(ValueError, match=r"longest vehicle is 5\.8 m.*overlapping"):
        HighwayConfig(slot_spacing_m=5.0)


def test_lane_speeds_must_stay_non_negative():
    with pytest.raises(ValueError, match=r"lane_speed_spread.*lane_speed_mean"):
        envs.make("highway", lane_speed_mean=2.0, lane_speed_spread=3.0)


def test_the_road_length_and_time_limit_stay_representable():
    with pytest.raises(ValueError, match="longest road"):
        HighwayConfig(first_block_m=1e30)
    with pytest.raises(ValueError, match="int32"):
        HighwayConfig(time_limit_speed=1e-9)


# ------------------------------------------------------------------ validate_params


def test_validate_params_checks_every_element_of_batched_params():
    params = EnvParams(idm_delta=np.array([4.0, 4.0, -1.0]))
    with pytest.raises(ValueError, match=r"EnvParams\.idm_delta.*got -1\.0 \(element \[2\]"):
        validate_params(params)
    ok = envs.make("highway")[1].replace(idm_accel_max=jnp.full((3,), 2.0))
    assert validate_params(ok) is ok


def test_validate_params_skips_tracers_and_rejects_other_types():
    _, params = envs.make("highway")
    bad = params.replace(idm_accel_max=jnp.float32(-1.0))
    # Inside a trace the values are unknown: nothing is checked (no error, no compile).
    jax.eval_shape(lambda p: validate_params(p).idm_accel_max, bad)
    with pytest.raises(ValueError, match="idm_accel_max"):
        validate_params(bad)
    with pytest.raises(TypeError, match="EnvParams"):
        validate_params({"idm_accel_max": 1.0})


def test_every_params_field_has_a_check():
    # Fields added later fall back to "finite", so none slips through.
    for field in EnvParams.__dataclass_fields__:
        with pytest.raises(ValueError, match=rf"EnvParams\.{field}\b"):
            validate_params(EnvParams(**{field: NAN}))


# ------------------------------------------------------------------ agents, skills, pipeline


@pytest.mark.parametrize(
    ("make", "field", "value"),
    [
        (lambda: SACConfig(gamma=NAN), "SACConfig.gamma", "nan"),
        (lambda: SACConfig(target_entropy=INF), "SACConfig.target_entropy", "inf"),
        (lambda: SACConfig(max_grad_norm=-1.0), "SACConfig.max_grad_norm", "-1.0"),
        (lambda: SACConfig(prior_kl="yes"), "SACConfig.prior_kl", "'yes' (str)"),
        (lambda: PPOConfig(learning_rate=INF), "PPOConfig.learning_rate", "inf"),
        (lambda: PPOConfig(ent_coef=NAN), "PPOConfig.ent_coef", "nan"),
        (lambda: PPOConfig(minibatch_size=2.0), "PPOConfig.minibatch_size", "2.0 (float)"),
        (lambda: TrainConfig(eval_episodes=-4), "TrainConfig.eval_episodes", "-4"),
        (lambda: ActorPretrainConfig(entropy_weight=NAN), "entropy_weight", "nan"),
        (lambda: ActorPretrainConfig(reference_sigma=0.0), "reference_sigma", "0.0"),
        (lambda: RuleExpertConfig(desired_speed=INF), "RuleExpertConfig.desired_speed", "inf"),
        (lambda: RuleExpertConfig(noise_std=NAN), "RuleExpertConfig.noise_std", "nan"),
        (lambda: RecoveryConfig(lm_damping=NAN), "RecoveryConfig.lm_damping", "nan"),
        (lambda: RecoveryConfig(analytic_start=0), "RecoveryConfig.analytic_start", "0 (int)"),
        (lambda: SkillSpace(dt="0.1"), "SkillSpace.dt", "'0.1' (str)"),
        (lambda: SkillSpace(max_speed_mps=NAN), "SkillSpace.max_speed_mps", "nan"),
        (lambda: make_replay_buffer(2.5, {}), "make_replay_buffer.capacity", "2.5 (float)"),
        (lambda: preset("smoke").replace(seed=-1), "PipelineConfig.seed", "-1"),
        (lambda: preset("smoke").replace(gif_episodes=-1), "PipelineConfig.gif_episodes", "-1"),
        (
            lambda: preset("smoke").replace(skill="reference", horizon=40),
            "PipelineConfig.horizon",
            "40",
        ),
        (
            lambda: preset("smoke").replace(env=preset("smoke").env.replace(first_block_m=NAN)),
            "HighwayConfig.first_block_m",
            "nan",
        ),
        (
            lambda: preset("smoke").replace(env={"first_block_m": 80.0}),
            "PipelineConfig.env",
            "{'first_block_m': 80.0} (dict)",
        ),
        (lambda: EnvParamsOverrides(idm_accel_max=NAN), "EnvParams.idm_accel_max", "nan"),
        (lambda: EnvParamsOverrides(mobil_politeness=2.0), "EnvParams.mobil_politeness", "2.0"),
    ],
)
def test_agent_skill_and_pipeline_settings_name_the_field_and_the_value(make, field, value):
    with pytest.raises(ValueError, match=_named(field, value)):
        make()


# ------------------------------------------------------------------ the command line


@pytest.mark.parametrize(
    ("argv", "field", "value"),
    [
        (["--entropy-weight", "nan"], "ActorPretrainConfig.entropy_weight", "nan"),
        (["--entropy-weight", "inf"], "ActorPretrainConfig.entropy_weight", "inf"),
        (["--horizon", "40", "--skill", "reference"], "PipelineConfig.horizon", "40"),
        (["--bev-size", "4"], "BEVConfig.size_px", "4"),
        (["--num-envs", "-2"], "TrainConfig.num_envs", "-2"),
        (["--demo-episodes", "0"], "PipelineConfig.demo_episodes", "0"),
        (["--rl-chunks", "0"], "TrainConfig.num_chunks", "0"),
        (["--train.batch-size", "0"], "TrainConfig.batch_size", "0"),
        (["--env.first-block-m", "nan"], "HighwayConfig.first_block_m", "nan"),
        (["--env-params.idm-accel-max", "-1"], "EnvParams.idm_accel_max", "-1.0"),
        (["--sac.gamma", "nan"], "SACConfig.gamma", "nan"),
    ],
)
def test_cli_values_are_refused_while_parsing(argv, field, value):
    with pytest.raises(ValueError, match=_named(field, value)):
        highway.config_from_args(highway.parse_args(["--preset", "smoke", *argv]))


def test_cli_error_is_one_line_and_nothing_is_written(tmp_path, capsys):
    run_dir = tmp_path / "run"
    argv = ["--preset", "smoke", "--entropy-weight", "nan", "--run-dir", str(run_dir)]
    assert highway.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    assert "entropy_weight" in err and "got nan" in err
    assert not run_dir.exists()


# ------------------------------------------------------------------ non-finite losses


def test_chunk_metrics_check_names_the_metric_and_the_chunk():
    metrics = {
        "train/episodes": np.float32(0.0),
        "train/updates": np.float32(4.0),
        "train/episode_return": np.float32(NAN),  # no episode finished: fine
        "train/success": np.float32(NAN),  # an environment metric, fine too
        "train/critic_loss": np.float32(1.0),
        "train/actor_loss": np.float32(NAN),
    }
    with pytest.raises(validation.NonFiniteLossError, match=r"chunk 3.*actor_loss=nan"):
        check_chunk_metrics(metrics, ("success",), 3, 1200)
    assert issubclass(validation.NonFiniteLossError, FloatingPointError)
    # Without updates the losses are undefined (NaN), which is not an error...
    check_chunk_metrics({**metrics, "train/updates": np.float32(0.0)}, ("success",), 1, 8)
    # ...and per-seed metrics are checked per seed.
    seeds = {"train/updates": np.array([0.0, 2.0]), "train/q_mean": np.array([NAN, 1.0])}
    check_chunk_metrics(seeds, (), 1, 8)
    seeds["train/q_mean"] = np.array([1.0, INF])
    with pytest.raises(validation.NonFiniteLossError, match="q_mean=inf"):
        check_chunk_metrics(seeds, (), 1, 8)


# ------------------------------------------------------------------ the helpers themselves


def test_helpers_accept_valid_values_unchanged():
    assert validation.check_number("C", "x", 0.5, lo=0.0, hi=1.0) == 0.5
    assert validation.check_number("C", "x", None, allow_none=True) is None
    assert validation.check_int("C", "n", np.int64(3), lo=1) == 3
    assert validation.check_pair("C", "r", [1, 2.0]) == (1, 2.0)
    assert validation.check_int_tuple("C", "t", [1, 2]) == (1, 2)
    assert validation.check_choice("C", "c", "a", ("a", "b")) == "a"
    assert validation.check_bool("C", "b", np.bool_(True)) is True
    validation.check_array("C", "a", np.ones((2, 3)), lo=0.0, lo_open=True)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: validation.check_number("C", "x", 0.0, lo=0.0, lo_open=True), r"> 0, got 0\.0"),
        (lambda: validation.check_number("C", "x", 2.0, hi=1.0), r"<= 1, got 2\.0"),
        (lambda: validation.check_number("C", "x", [1.0]), r"\(list\)"),
        (lambda: validation.check_number("C", "x", True), r"\(bool\)"),
        (lambda: validation.check_int("C", "n", 3.0), r"an integer, got 3\.0 \(float\)"),
        (lambda: validation.check_pair("C", "r", (2.0, 1.0)), r"low <= high, got \(2\.0, 1\.0\)"),
        (lambda: validation.check_pair("C", "r", (1.0,)), r"\(tuple\)"),
        (lambda: validation.check_int_tuple("C", "t", ()), "non-empty"),
        (lambda: validation.check_choice("C", "c", "z", ("a", "b")), r"'a', 'b', got 'z'"),
        (lambda: validation.check_type("C", "k", 1, BEVConfig), r"BEVConfig, got 1 \(int\)"),
        (lambda: validation.check_array("C", "a", [1.0, math.inf]), r"got inf \(element \[1\]"),
    ],
)
def test_helper_messages_say_what_is_allowed(call, message):
    with pytest.raises(ValueError, match=r"C\.\w+ .*" + message):
        call()
