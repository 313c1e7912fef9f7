"""The comparison suites: budgets, every method on the smoke budget, the three-stage ranking."""

import dataclasses
import json

import numpy as np
import pytest

from experiments import compare, report, suites
from experiments.arena import Arena
from experiments.claims import paper_claims
from experiments.pipeline import RunDirError
from experiments.presets import preset

# ----------------------------------------------------------------------------- pure helpers


def fake_metrics(reward, success, completion, collision, passed):
    """Per-seed final metrics; every argument is (mean, half-spread) over three seeds."""
    seeds = lambda m, d: [m - d, m, m + d]
    return {
        "return": seeds(*reward),
        "success": seeds(*success),
        "road_completion": seeds(*completion),
        "collision": seeds(*collision),
        "passed_cars": seeds(*passed),
    }


def test_clearly_better_needs_a_gap_above_the_sum_of_the_stds():
    a, b = report.Stat(1.0, 0.1), report.Stat(0.7, 0.2)
    assert not report.clearly_better(a, b, +1)  # gap 0.3 == 0.1 + 0.2: not clearly
    assert report.clearly_better(report.Stat(1.01, 0.1), b, +1)
    assert report.clearly_better(b, report.Stat(1.01, 0.1), -1)  # lower is better
    assert not report.clearly_better(b, a, +1)


def test_ranking_eliminates_at_stage_one_and_breaks_ties_at_stages_two_and_three():
    per_seed = {
        # Same reward band as B and C; wins stage 3 by colliding less.
        "a": fake_metrics((10.0, 1.0), (0.8, 0.05), (0.9, 0.02), (0.1, 0.02), (2.0, 0.2)),
        # Slightly higher mean reward than A, but collides clearly more: out at stage 3.
        "b": fake_metrics((10.5, 1.0), (0.8, 0.05), (0.9, 0.02), (0.4, 0.02), (2.0, 0.2)),
        # Reward ties with A and B; clearly lower success: out at stage 2.
        "c": fake_metrics((10.2, 1.0), (0.3, 0.05), (0.9, 0.02), (0.1, 0.02), (2.0, 0.2)),
        # Clearly lower reward: out at stage 1 although it passes many cars.
        "d": fake_metrics((2.0, 0.5), (0.8, 0.05), (0.9, 0.02), (0.0, 0.0), (9.0, 0.2)),
    }
    ranking = report.rank(per_seed)
    assert ranking.first_round.eliminated_at == {"a": None, "b": 3, "c": 2, "d": 1}
    assert ranking.first_round.eliminated_by["d"] == ("a", "b", "c")
    assert ranking.first_round.eliminated_by["b"] == ("a",)
    assert ranking.order == ((1, "a"), (2, "b"), (3, "c"), (4, "d"))


def test_a_trade_off_at_stage_three_is_a_tie():
    per_seed = {
        "safe": fake_metrics((10.0, 1.0), (0.8, 0.05), (0.9, 0.02), (0.1, 0.02), (1.0, 0.1)),
        "bold": fake_metrics((10.0, 1.0), (0.8, 0.05), (0.9, 0.02), (0.4, 0.02), (3.0, 0.1)),
    }
    ranking = report.rank(per_seed)
    assert ranking.first_round.survivors == ("safe", "bold")
    assert ranking.rank_of("safe") == ranking.rank_of("bold") == 1


def test_ranking_rejects_missing_metrics_and_non_finite_values():
    with pytest.raises(ValueError, match="lacks the metrics"):
        report.rank({"a": {"return": [1.0]}})
    bad = fake_metrics((1.0, 0.0), (0.5, 0.0), (0.5, 0.0), (0.1, 0.0), (1.0, 0.0))
    bad["success"] = [float("nan")] * 3
    with pytest.raises(ValueError, match="finite"):
        report.rank({"a": bad})


def test_bad_suite_and_budget_names_give_clear_errors(capsys):
    with pytest.raises(ValueError, match=r"unknown suite 'big'.*main"):
        suites.suite_methods("big")
    with pytest.raises(ValueError, match=r"unknown budget 'huge'.*smoke"):
        suites.budget("huge")
    with pytest.raises(SystemExit) as err:
        compare.parse_args(["--suite", "main", "--budget", "huge"])
    assert err.value.code == 2
    assert "invalid choice 'huge'" in capsys.readouterr().err


def test_the_command_line_keeps_its_flags():
    args = compare.parse_args(
        ["--suite", "priors", "--budget", "cpu", "--out-dir", "o", "--resume", "--no-progress"]
    )
    assert (args.suite, args.budget, args.out_dir) == ("priors", "cpu", "o")
    assert args.resume and not args.progress and args.analysis is None
    args = compare.parse_args(["--suite", "main", "--budget", "smoke", "--analysis", "a.md"])
    assert args.analysis == "a.md" and not args.resume and args.progress
    assert args.observation is None
    args = compare.parse_args(["--suite", "main", "--budget", "cpu", "--observation", "bev"])
    assert args.observation == "bev"


def test_observation_gives_every_method_the_same_input_and_networks():
    cpu = suites.budget("cpu", "bev")
    assert cpu.pipeline.env == preset("cpu-bev").env and cpu.pipeline.stores_scenes
    assert cpu.pipeline.sac.architecture == cpu.ppo.architecture == "patch"
    assert cpu.pipeline.train == suites.budget("cpu").pipeline.train  # the same budget
    smoke = suites.budget("smoke", "bev").pipeline
    assert smoke.env.observation == "bev" and smoke.env.bev.range_m == pytest.approx(100.0)
    assert smoke.sac.architecture == "patch"
    paper = suites.budget("paper", "vector")
    assert paper.pipeline.env.observation == "vector" and paper.ppo.architecture == "mlp"
    assert suites.budget("paper", "bev") == suites.budget("paper")
    with pytest.raises(ValueError, match=r"observation must be one of 'vector', 'bev', got 'rgb'"):
        suites.budget("cpu", "rgb")


@pytest.mark.parametrize("name", suites.BUDGETS)
def test_every_method_gets_the_same_simulation_steps_and_updates_per_chunk(name):
    b = suites.budget(name)
    assert b.pipeline.num_seeds == 3
    assert b.pipeline.env == preset(name).env and b.pipeline.sac == preset(name).sac
    sac_updates = b.pipeline.train.iterations_per_chunk * b.pipeline.train.updates_per_iteration
    for method in suites.METHODS.values():
        train = suites.method_train_config(b, method)
        horizon = suites.method_horizon(b, method)
        decisions = train.iterations_per_chunk * train.rollout_steps * train.num_envs
        assert decisions * horizon == b.sim_steps_per_chunk, method.name
        assert train.num_chunks == b.pipeline.train.num_chunks, method.name
        # Evaluation episodes keep their simulated time.
        assert train.eval_max_steps * horizon >= b.pipeline.train.eval_max_steps * b.base_horizon
        if method.algo == "sac":
            assert train.iterations_per_chunk * train.updates_per_iteration == sac_updates
    ppo_train, ppo_cfg = suites.ppo_setup(b)
    rollout = ppo_train.num_envs * ppo_train.rollout_steps
    assert rollout % ppo_cfg.minibatch_size == 0


def test_methods_and_budgets_refuse_inconsistent_latent_settings():
    with pytest.raises(ValueError, match=r"latent skills .* go with action 'latent'"):
        suites.Method("x", "X", "sac", "skill", None, "scratch", latent="taec")
    with pytest.raises(ValueError, match="init 'skill_prior' is SPiRL's"):
        suites.Method("x", "X", "sac", "latent", None, "skill_prior", latent="taec")
    b = suites.budget("smoke")
    with pytest.raises(ValueError, match=r"Budget\.latent\.horizon \(5\) must be the pipeline's T"):
        dataclasses.replace(b, latent=dataclasses.replace(b.latent, horizon=5))
    with pytest.raises(ValueError, match=r"Budget\.spirl_target_divergence"):
        dataclasses.replace(b, spirl_target_divergence=float("nan"))


def test_main_suite_claims_about_the_latent_skill_baselines():
    """The paper's Fig. 5 ordering (ASAP-RL > TaEc-RL > SPiRL) makes every latent-skill claim
    hold; swapping TaEc-RL and SPiRL breaks them."""
    rows = {
        "asap_rl": ((20.0, 0.2), (0.6, 0.02), (0.9, 0.01), (0.05, 0.01), (3.0, 0.1)),
        "taec_rl": ((19.5, 0.2), (0.6, 0.02), (0.9, 0.01), (0.05, 0.01), (1.0, 0.1)),
        "constant_sac": ((18.0, 0.2), (0.3, 0.02), (0.7, 0.01), (0.05, 0.01), (0.5, 0.1)),
        "spirl": ((8.0, 0.5), (0.1, 0.02), (0.4, 0.01), (0.5, 0.01), (0.2, 0.1)),
        "sac": ((6.0, 0.5), (0.1, 0.02), (0.3, 0.01), (0.5, 0.01), (0.2, 0.1)),
        "ppo": ((5.0, 0.5), (0.1, 0.02), (0.3, 0.01), (0.5, 0.01), (0.2, 0.1)),
    }

    def claims(table):
        results = {
            m: {"label": suites.METHODS[m].label, "final_per_seed": fake_metrics(*v)}
            for m, v in table.items()
        }
        ranking = report.rank({m: r["final_per_seed"] for m, r in results.items()})
        return {c["claim"]: c["holds"] for c in paper_claims("main", results, ranking)}

    held = claims(rows)
    latent = {k: v for k, v in held.items() if "TaEc-RL" in k or "SPiRL" in k}
    assert len(latent) == 4 and all(latent.values()), latent
    swapped = claims(rows | {"taec_rl": rows["spirl"], "spirl": rows["taec_rl"]})
    assert not swapped["SPiRL is clearly below TaEc-RL in reward"]
    assert not next(v for k, v in swapped.items() if k.startswith("TaEc-RL is the strongest"))


def test_scaled_train_config_refuses_horizons_that_do_not_divide():
    base = suites.budget("smoke").pipeline.train
    with pytest.raises(ValueError, match="divide one another"):
        suites.scaled_train_config(base, 10, 3)


# ----------------------------------------------------------------------- smoke-budget runs


def tiny_budget(**train_changes) -> suites.Budget:
    """The smoke budget with one training chunk (a few iterations) and two final episodes;
    updates start after 8 transitions so that one chunk of 16 skill decisions learns."""
    b = suites.budget("smoke")
    changes = dict(num_chunks=1, min_replay_size=8) | train_changes
    train = dataclasses.replace(b.pipeline.train, **changes)
    return dataclasses.replace(b, pipeline=b.pipeline.replace(train=train, eval_episodes=2))


ALL_AT_T0 = [m for m in suites.METHODS.values() if m.horizon is None or m.action == "control"]


@pytest.fixture(scope="module")
def every_method(tmp_path_factory):
    """Every method at the budget's T (and the control baselines) in one out dir."""
    out_dir = tmp_path_factory.mktemp("compare")
    lines = []
    payload = compare.run_suite(
        "main",
        tiny_budget(),
        out_dir,
        methods=ALL_AT_T0,
        progress=False,
        log=lines.append,
        commands=["python -m experiments.compare --suite main --budget smoke"],
        compiler_options=compare.FAST_COMPILE,
    )
    return out_dir, payload, lines


def test_every_method_trains_and_is_evaluated_on_equal_simulation_steps(every_method):
    out_dir, payload, _ = every_method
    methods = payload["methods"]
    assert set(methods) == {m.name for m in ALL_AT_T0}
    steps = {m: v["sim_steps_per_seed"] for m, v in methods.items()}
    assert len(set(steps.values())) == 1, steps
    assert methods["sac"]["decisions_per_seed"] == 10 * methods["asap_rl"]["decisions_per_seed"]
    for name, v in methods.items():
        for metric, values in v["final_per_seed"].items():
            assert len(values) == 3 and np.all(np.isfinite(values)), (name, metric)
        assert (out_dir / name / "final.json").is_file()
        if name != "bc":
            assert v["updates_per_seed"] > 0, name
            assert any((out_dir / name / "checkpoints").iterdir()), name


def test_latent_skill_baselines_train_over_their_cached_skills(every_method):
    out_dir, payload, _ = every_method
    taec, spirl = out_dir / "latent-taec", out_dir / "latent-spirl"
    assert (taec / "vae_params").is_dir() and not (taec / "prior_params").exists()
    assert (spirl / "vae_params").is_dir() and (spirl / "prior_params").is_dir()
    summary = json.loads((spirl / "latent_skills.json").read_text())
    # SPiRL's skills come from the expert demonstrations ASAP-RL's priors use.
    assert summary["data"] == summary["data"] | {"source": "demonstrations", "episodes": 4}
    assert json.loads((taec / "latent_skills.json").read_text())["data"]["source"] == (
        "task_agnostic"
    )
    for name in ("latent-taec", "latent-spirl"):
        assert payload["shared_wall_clock_s"][name]["latent_skills"] > 0.0
    for name in ("taec_rl", "spirl"):
        assert payload["methods"][name]["horizon"] == 10
    lines = []
    arena = Arena(tiny_budget(), out_dir, progress=False, log=lines.append)
    spirl_setting = arena.setting(suites.METHODS["spirl"])
    taec_setting = arena.setting(suites.METHODS["taec_rl"])
    assert sum("cached" in line for line in lines) == 2
    assert spirl_setting.agent.config.prior_kl
    assert spirl_setting.agent.config.target_entropy == -arena.budget.spirl_target_divergence
    assert not taec_setting.agent.config.prior_kl
    assert taec_setting.train_env.action_size == spirl_setting.agent.action_size == 5


def test_priors_are_built_once_and_shared(every_method):
    out_dir, _, lines = every_method
    assert sum(line.startswith("priors for T=10") for line in lines) == 1
    for name in ("demos.npz", "recovered.npz", "actor_params", "critic_params"):
        assert (out_dir / "priors" / name).exists(), name


def test_bc_is_a_flat_curve_without_updates(every_method):
    _, payload, _ = every_method
    bc = payload["methods"]["bc"]
    assert bc["updates_per_seed"] == 0
    rewards = [r["eval/return"] for r in bc["records"]]
    assert rewards and all(r == rewards[0] for r in rewards)


def test_the_suite_writes_plot_results_and_a_ranked_report(every_method):
    out_dir, payload, _ = every_method
    assert (out_dir / "curves.png").stat().st_size > 10_000
    saved = json.loads((out_dir / "results.json").read_text())
    assert saved["ranking"] == payload["ranking"]
    assert sorted(r["method"] for r in saved["ranking"]) == sorted(payload["methods"])
    text = (out_dir / "report.md").read_text()
    for v in payload["methods"].values():
        assert f"| {v['label']} |" in text
    for needle in ("Stage 1", "clearly better", "simulation steps", "python -m experiments"):
        assert needle in text, needle
    assert saved["machine"]["cores"] >= 1


def test_a_rerun_needs_resume_and_then_skips_finished_methods(every_method):
    out_dir, payload, _ = every_method
    with pytest.raises(RunDirError, match="--resume"):
        compare.run_suite("main", tiny_budget(), out_dir, methods=ALL_AT_T0, log=lambda _: None)
    with pytest.raises(
        RunDirError, match=r"different configuration.*\n.*eval_episodes: 2 in compare\.json, 3 now"
    ):
        compare.run_suite(
            "main", tiny_budget(eval_episodes=3), out_dir, resume=True, log=lambda _: None
        )
    lines = []
    again = compare.run_suite(
        "main", tiny_budget(), out_dir, resume=True, methods=ALL_AT_T0, log=lines.append
    )
    assert sum("finished earlier" in line for line in lines) == len(ALL_AT_T0)
    assert (
        again["methods"]["asap_rl"]["final_per_seed"]
        == (payload["methods"]["asap_rl"]["final_per_seed"])
    )
