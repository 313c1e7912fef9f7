"""The main job end to end on the smoke preset, its caching, resume and bad input."""

import json

import jax
import numpy as np
import pytest

from experiments import highway
from experiments.pipeline import SUMMARY_NAMES, RunDirError, build_context, double_init, read_params
from experiments.presets import preset


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("smoke")
    code = highway.main(["--preset", "smoke", "--run-dir", str(run_dir), "--no-progress"])
    assert code == 0
    return run_dir


def test_smoke_pipeline_writes_every_artifact(smoke_run):
    for name in (
        "config.json",
        "demos.npz",
        "recovered.npz",
        "actor.msgpack",
        "critic.msgpack",
        "summary.json",
        "learning_curves.png",
        "episode_0.gif",
        "recovery_stats.json",
    ):
        assert (smoke_run / name).is_file(), name
    assert any((smoke_run / "asap_rl" / "checkpoints").iterdir())
    assert (smoke_run / "asap_rl" / "metrics.jsonl").is_file()


def test_summary_has_every_metric_with_mean_and_std(smoke_run):
    summary = json.loads((smoke_run / "summary.json").read_text())
    for name in SUMMARY_NAMES.values():
        m = summary["metrics"][name]
        assert np.isfinite(m["mean"]) and np.isfinite(m["std"]), name
    assert 0.0 <= summary["metrics"]["success_rate"]["mean"] <= 1.0
    assert summary["num_seeds"] == 2 and len(summary["per_seed"]) == 2
    for stage in (
        "demos",
        "recovery",
        "actor_pretrain",
        "critic_pretrain",
        "asap_rl",
        "evaluate",
        "total",
    ):
        assert summary["wall_clock_s"][stage] >= 0.0, stage
    assert summary["recovery_stats"]["segments"] > 0


def test_actor_pretraining_lowered_the_held_out_nll(smoke_run):
    history = json.loads((smoke_run / "actor_history.json").read_text())
    assert min(h["val_nll"] for h in history[1:]) < history[0]["val_nll"]


def test_double_initialisation_loads_both_pretrained_networks(smoke_run):
    ctx = build_context(
        preset("smoke"), smoke_run, resume=True, progress=False, log=lambda *_: None
    )
    fresh = ctx.sac.init(jax.random.PRNGKey(123))
    actor = read_params(smoke_run / "actor.msgpack", fresh.actor_params)
    critics = read_params(
        smoke_run / "critic.msgpack",
        {"critic": fresh.critic_params, "target": fresh.target_critic_params},
    )
    state = double_init(ctx, actor, critics["critic"], critics["target"])
    for loaded, saved in (
        (state.actor_params, actor),
        (state.critic_params, critics["critic"]),
        (state.target_critic_params, critics["target"]),
    ):
        for a, b in zip(
            jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(saved), strict=True
        ):
            np.testing.assert_array_equal(a, b)
    # Fresh optimisers and the initial temperature, as the original's double initialisation.
    assert int(state.num_updates) == 0
    assert float(jax.numpy.exp(state.log_alpha)) == pytest.approx(ctx.config.sac.init_alpha)
    # The pretrained networks are not the fresh ones.
    assert not np.array_equal(
        jax.tree_util.tree_leaves(actor)[0], jax.tree_util.tree_leaves(fresh.actor_params)[0]
    )


def test_resume_skips_finished_stages(smoke_run, capsys):
    code = highway.main(
        ["--preset", "smoke", "--run-dir", str(smoke_run), "--resume", "--no-progress"]
    )
    assert code == 0
    out = capsys.readouterr().out
    for stage in (
        "[1/6] demonstrations: cached",
        "[2/6] recovery: cached",
        "[3/6] actor pretraining: cached",
        "[4/6] critic pretraining: cached",
        "[5/6] asap_rl: cached",
        "[6/6] evaluation: cached",
    ):
        assert stage in out


def test_existing_run_dir_needs_resume_and_the_same_config(smoke_run, capsys):
    assert highway.main(["--preset", "smoke", "--run-dir", str(smoke_run)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert (
        highway.main(
            ["--preset", "smoke", "--run-dir", str(smoke_run), "--resume", "--horizon", "5"]
        )
        == 2
    )
    assert "horizon" in capsys.readouterr().err
    with pytest.raises(RunDirError):
        build_context(preset("smoke").replace(seed=9), smoke_run, resume=True)


def test_bad_options_fail_with_a_message(tmp_path, capsys):
    assert (
        highway.main(["--preset", "smoke", "--run-dir", str(tmp_path / "r"), "--num-seeds", "0"])
        == 2
    )
    assert "num_seeds" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        highway.main(["--preset", "huge"])
