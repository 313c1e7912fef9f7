"""The comparison in the lane-graph scenarios: ``experiments.compare --scenario roundabout``
runs the main suite's methods on the smoke budget from the roundabout's demonstrations and
reports them as the roundabout's. The intersection runs the same code on other maps of the same
``JunctionEnv``; its budgets are checked here."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from experiments import compare, suites


def tiny_junction_budget(scenario: str) -> suites.Budget:
    """The smoke budget in ``scenario`` with one chunk, short episodes and two final episodes."""
    b = suites.budget("smoke", scenario=scenario)
    train = dataclasses.replace(b.pipeline.train, num_chunks=1, min_replay_size=8, eval_max_steps=8)
    pipeline = b.pipeline.replace(
        train=train, eval_episodes=2, eval_max_decisions=8, demo_max_steps=100
    )
    return dataclasses.replace(b, pipeline=pipeline)


# One method of each kind whose data or environment the scenario changes: control-space SAC
# (the plain env), SPiRL (latent skills learnt from the scenario's demonstrations) and ASAP-RL
# (skills and priors); PPO, Constant-SAC and TaEc-RL run the same code on the highway
# (``test_compare``).
JUNCTION_METHODS = ("sac", "spirl", "asap_rl")


def check_main_suite(scenario: str, out_dir) -> None:
    b = tiny_junction_budget(scenario)
    assert b.pipeline.scenario == scenario
    payload = compare.run_suite(
        "main",
        b,
        out_dir,
        methods=[suites.METHODS[name] for name in JUNCTION_METHODS],
        progress=False,
        log=lambda *_: None,
        commands=[f"python -m experiments.compare --scenario {scenario} --suite main"],
        compiler_options=compare.FAST_COMPILE,
    )
    assert payload["scenario"] == scenario and scenario in payload["title"]
    assert set(payload["methods"]) == set(JUNCTION_METHODS) <= set(suites.SUITES["main"])
    steps = {m: v["sim_steps_per_seed"] for m, v in payload["methods"].items()}
    assert len(set(steps.values())) == 1, steps
    for name, v in payload["methods"].items():
        for metric, values in v["final_per_seed"].items():
            assert len(values) == 3 and np.all(np.isfinite(values)), (name, metric)
    saved = json.loads((out_dir / "results.json").read_text())
    assert saved["scenario"] == scenario
    assert f"Scenario {scenario}" in saved["budget"]["description"]
    assert (out_dir / "report.md").is_file() and (out_dir / "curves.png").is_file()


def test_a_scenario_budget_is_the_highway_budget_on_the_scenarios_road():
    highway, roundabout = suites.budget("cpu"), suites.budget("cpu", scenario="roundabout")
    assert roundabout.pipeline.scenario == "roundabout"
    assert roundabout.pipeline.sac == highway.pipeline.sac
    assert roundabout.pipeline.num_seeds == highway.pipeline.num_seeds
    assert roundabout.pipeline.train.num_chunks == highway.pipeline.train.num_chunks
    bev = suites.budget("cpu", "bev", scenario="intersection").pipeline
    assert bev.scenario == "intersection" and bev.env.bev.size_px == 64
    assert bev.sac.architecture == "patch"
    with pytest.raises(ValueError, match="scenario"):
        suites.budget("cpu", scenario="parking")


def test_the_command_line_takes_a_scenario():
    args = compare.parse_args(["--suite", "priors", "--budget", "cpu", "--scenario", "roundabout"])
    assert args.scenario == "roundabout"
    assert compare.parse_args(["--suite", "main", "--budget", "cpu"]).scenario == "highway"


@pytest.mark.slow
def test_the_main_suite_runs_on_the_roundabout(tmp_path):
    check_main_suite("roundabout", tmp_path)
