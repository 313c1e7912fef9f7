"""The main job on the lane-graph scenarios: ``python -m experiments.roundabout`` runs every
stage of the smoke preset with the junction expert, writes the highway's outputs, evaluates
with ``experiments.evaluate`` and resumes as a no-op. ``experiments.intersection`` is the same
code on the other maps of the same ``JunctionEnv``: its presets, flags and entry point are
checked here, its expert and environment in ``tests/envs/junction``."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from envs.junction.config import JunctionConfig
from envs.junction.expert import JunctionExpertConfig
from experiments import evaluate, highway
from experiments.presets import JunctionPipelineConfig, preset
from experiments.summary import SUMMARY_METRICS

# The smoke preset with shorter episodes: the stages, not the driving, are under test.
SHORT = [
    "--preset",
    "smoke",
    "--demo-max-steps",
    "100",
    "--eval-max-decisions",
    "12",
    "--train.eval-max-steps",
    "12",
    "--no-progress",
]


def run_scenario(scenario: str, run_dir) -> None:
    assert highway.main([*SHORT, "--run-dir", str(run_dir)], scenario=scenario) == 0


def check_run(scenario: str, run_dir, capsys) -> None:
    config = json.loads((run_dir / "config.json").read_text())
    assert config["env"]["scenario"] == scenario
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["scenario"] == scenario and summary["preset"] == "smoke"
    for name in SUMMARY_METRICS:
        assert np.isfinite(summary["metrics"][name]["mean"]), name
    assert (run_dir / "episode_0.gif").is_file() and (run_dir / "learning_curves.png").is_file()
    demos = np.load(run_dir / "demos.npz")
    meta = json.loads(str(demos["metadata"]))
    assert meta["expert"] == "rule" and "patience_s" in meta["expert_config"]  # junction expert

    cfg = evaluate.load_config(run_dir)
    assert isinstance(cfg, JunctionPipelineConfig) and cfg.scenario == scenario
    out = run_dir / "eval.json"
    assert evaluate.main(["--run", str(run_dir), "--episodes", "2", "--out", str(out)]) == 0
    assert len(json.loads(out.read_text())["per_seed"]) == cfg.num_seeds
    capsys.readouterr()
    # Every stage is cached: a resume does no work and reports the same summary.
    assert highway.main([*SHORT, "--run-dir", str(run_dir), "--resume"], scenario=scenario) == 0
    assert "cached summary.json" in capsys.readouterr().out


@pytest.mark.slow
def test_the_roundabout_runs_every_stage_evaluates_and_resumes(tmp_path, capsys):
    run_scenario("roundabout", tmp_path)
    check_run("roundabout", tmp_path, capsys)


# ------------------------------------------------------------------------- configuration


def test_the_intersection_entry_point_runs_the_pipeline_on_the_intersection():
    def run(*flags):
        command = [sys.executable, "-m", "experiments.intersection", *flags]
        return subprocess.run(command, capture_output=True, text=True, timeout=300)

    refused = run("--env.scenario", "roundabout")
    assert refused.returncode == 2 and "experiments.roundabout" in refused.stderr
    shown = run("--help")
    assert shown.returncode == 0 and "--rule-expert.patience-s" in shown.stdout


@pytest.mark.parametrize("scenario", ["roundabout", "intersection"])
def test_the_command_line_gives_the_scenarios_preset(scenario):
    for name in ("smoke", "cpu"):
        command = highway.parse_args(["--preset", name], scenario=scenario)
        assert highway.config_from_args(command) == preset(name, scenario)
    cfg = preset("cpu", scenario)
    assert isinstance(cfg.env, JunctionConfig) and cfg.env.scenario == scenario
    assert isinstance(cfg.rule_expert, JunctionExpertConfig)
    assert cfg.env.timeout_is_terminal and cfg.env.observation == "vector"
    assert preset("paper", scenario).env.observation == "bev"


def test_junction_flags_are_the_junction_configs():
    command = highway.parse_args(
        [
            "--preset",
            "smoke",
            "--env.traffic-density",
            "0.2",
            "--rule-expert.patience-s",
            "3",
            "--env-params.reward-destination",
            "2",
        ],
        scenario="intersection",
    )
    cfg = command.config
    assert cfg.env.traffic_density == 0.2 and cfg.rule_expert.patience_s == 3.0
    assert cfg.env_params.reward_destination == 2.0
    # The intersection's own destination bonus (+1) is its default, not an override.
    same = highway.parse_args(
        ["--preset", "smoke", "--env-params.reward-destination", "1"], scenario="intersection"
    )
    assert same.config.env_params.reward_destination is None
    _, params = same.config.make_env()
    assert float(params.reward_destination) == 1.0


def test_another_scenario_or_a_highway_setting_is_refused(capsys):
    with pytest.raises(ValueError, match=r"--env\.scenario must be 'roundabout'"):
        highway.parse_args(["--env.scenario", "intersection"], scenario="roundabout")
    with pytest.raises(SystemExit):  # a highway field the junction config does not have
        highway.parse_args(["--env.num-blocks", "3"], scenario="roundabout")
    assert "num-blocks" in capsys.readouterr().err
    assert highway.main(["--env.ego-spawn-lane", "9"], scenario="roundabout") == 2
    assert "ego_spawn_lane" in capsys.readouterr().err
