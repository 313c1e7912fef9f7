"""The main job end to end on the smoke preset, its caching, resume and bad input; interrupts,
failed start-ups and foreign or corrupt cached files (issue 16)."""

import dataclasses
import json
import re
import shutil
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest

from asap_jax import checkpoint as ckpt
from asap_jax.agents.sac import make_sac
from asap_jax.files import FileValidationError
from asap_jax.io import write_json_atomic
from asap_jax.training import History
from experiments import highway, stages
from experiments.artifacts import read_params, recovery_sections, write_recovered
from experiments.pipeline import RunDirError, build_context, interruption_message
from experiments.presets import preset
from experiments.stages import (
    StageInterrupted,
    double_init,
    stage_demos,
    stage_recovery,
    stage_rl,
)
from experiments.summary import SUMMARY_METRICS, stage_evaluate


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
        "summary.json",
        "learning_curves.png",
        "episode_0.gif",
        "recovery_stats.json",
    ):
        assert (smoke_run / name).is_file(), name
    for name in ("actor_params", "critic_params", "asap_rl/final_params"):
        assert (smoke_run / name / "commit_success.txt").is_file(), name
    assert any((smoke_run / "asap_rl" / "checkpoints").iterdir())
    assert (smoke_run / "asap_rl" / "metrics.jsonl").is_file()


def test_summary_has_every_metric_with_mean_and_std(smoke_run):
    summary = json.loads((smoke_run / "summary.json").read_text())
    for name in SUMMARY_METRICS:
        m = summary["metrics"][name]
        assert np.isfinite(m["mean"]) and np.isfinite(m["std"]), name
    assert 0.0 <= summary["metrics"]["success"]["mean"] <= 1.0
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
    actor = read_params(smoke_run / "actor_params", fresh.actor_params)
    critics = read_params(
        smoke_run / "critic_params",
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
    resume = ["--preset", "smoke", "--run-dir", str(smoke_run), "--resume"]
    assert highway.main([*resume, "--env.num-maps", "2"]) == 2
    assert "env.num_maps: 0 in config.json, 2 now" in capsys.readouterr().err
    assert highway.main([*resume, "--env-params.reward-crash", "-1"]) == 2
    assert "env_params.reward_crash: None in config.json, -1.0 now" in capsys.readouterr().err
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


# ------------------------------------------------------------------ reliability (issue 16)


@pytest.fixture(scope="module")
def smoke_ctx(smoke_run):
    return build_context(
        preset("smoke"), smoke_run, resume=True, progress=False, log=lambda *_: None
    )


def _fake_run(calls, interrupted_in=()):
    """Stands in for ``asap_jax.training.run``: no training; the stage whose folder is named in
    ``interrupted_in`` reads as stopped by SIGINT (its checkpoint saved), the others finish
    with the state they started from."""

    def fake(train_config, env, env_params, agent, **kw):
        calls.append(kw)
        state = kw.get("init_state") or agent.init(kw["key"])
        stopped = Path(kw["run_dir"]).name in interrupted_in
        records = [{"chunk": 1, "env_steps": 8, "train/critic_loss": 1.0}]
        return SimpleNamespace(agent=state), History(records=records, interrupted=stopped)

    return fake


def _fake_checkpoint(ckpt_dir: Path, chunks: int) -> None:
    """A committed checkpoint after ``chunks`` chunks (its state is a stand-in)."""
    ckpt.save_checkpoint(ckpt_dir, chunks, {"x": np.zeros(1, np.float32)}, {})


def test_an_interrupted_critic_stage_writes_no_artifact_exits_130_and_resume_continues(
    smoke_run, tmp_path, monkeypatch, capsys
):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for name in ("demos.npz", "recovered.npz"):
        shutil.copy(smoke_run / name, run_dir / name)
    shutil.copytree(smoke_run / "actor_params", run_dir / "actor_params")
    args = ["--preset", "smoke", "--run-dir", str(run_dir), "--no-progress"]
    args += ["--critic-updates", "250"]  # 3 chunks of 100 updates
    calls = []
    monkeypatch.setattr(stages, "run", _fake_run(calls, interrupted_in=("critic",)))
    assert highway.main(args) == 130
    err = capsys.readouterr().err
    ckpt_dir = run_dir / "critic" / "checkpoints"
    assert f"interrupted during critic pretraining; checkpoint saved in {ckpt_dir}; rerun " in err
    assert not (run_dir / "critic_params").exists()

    # What the old code left: the artifact of an interrupted stage beside a checkpoint of 1 of
    # its 3 chunks. --resume must continue the training, not trust the artifact.
    shutil.copytree(smoke_run / "critic_params", run_dir / "critic_params")
    _fake_checkpoint(ckpt_dir, chunks=1)
    calls.clear()
    monkeypatch.setattr(stages, "run", _fake_run(calls, interrupted_in=("asap_rl",)))
    assert highway.main([*args, "--resume"]) == 130
    captured = capsys.readouterr()
    assert "written by an interrupted run (checkpoint after chunk 1 of 3)" in captured.out
    assert "interrupted during asap_rl" in captured.err
    critic_call, rl_call = calls
    assert critic_call["resume"] and Path(critic_call["run_dir"]) == run_dir / "critic"
    init = critic_call["init_state"]
    saved = read_params(
        run_dir / "critic_params",
        {"critic": init.critic_params, "target": init.target_critic_params},
    )
    np.testing.assert_array_equal(
        jax.tree_util.tree_leaves(saved["critic"])[0],
        jax.tree_util.tree_leaves(init.critic_params)[0],
    )
    assert not (run_dir / "asap_rl" / "final_params").exists()


def test_an_interrupted_rl_expert_writes_no_demonstrations(tmp_path, monkeypatch):
    cfg = preset("smoke").replace(expert="rl")
    lines = []
    ctx = build_context(cfg, tmp_path, resume=False, progress=False, log=lines.append)
    monkeypatch.setattr(stages, "run", _fake_run([], interrupted_in=("expert_rl",)))
    with pytest.raises(StageInterrupted, match="RL expert training; checkpoint saved in"):
        stage_demos(ctx)
    assert not (tmp_path / "demos.npz").exists()
    # Demonstrations the old code collected from an interrupted expert are not trusted.
    (tmp_path / "demos.npz").write_bytes(b"left by an interrupted expert")
    _fake_checkpoint(tmp_path / "expert_rl" / "checkpoints", chunks=1)
    with pytest.raises(StageInterrupted):
        stage_demos(ctx)
    assert any(
        line.startswith("[1/6] demonstrations: demos.npz was written by an interrupted run")
        and "checkpoint after chunk 1 of" in line
        for line in lines
    )


def test_a_command_refused_at_start_up_leaves_nothing_that_blocks_the_fix(tmp_path, capsys):
    run_dir = tmp_path / "run"
    base = ["--preset", "smoke", "--run-dir", str(run_dir), "--no-progress"]
    assert highway.main([*base, "--skill", "reference", "--horizon", "40"]) == 2
    assert "40" in capsys.readouterr().err
    assert highway.main([*base, "--observation", "bev", "--bev-size", "4"]) == 2
    assert "size_px" in capsys.readouterr().err
    assert not (run_dir / "config.json").exists()
    # A directory holding only config.json (no stage wrote anything) is taken over.
    run_dir.mkdir()
    write_json_atomic(run_dir / "config.json", {"preset": "smoke", "horizon": 40})
    lines = []
    build_context(preset("smoke"), run_dir, resume=False, progress=False, log=lines.append)
    assert any("replaced" in line for line in lines)
    assert json.loads((run_dir / "config.json").read_text())["horizon"] == 10


def test_a_run_with_work_under_another_config_is_refused_with_keys_and_what_to_delete(smoke_run):
    with pytest.raises(RunDirError, match=r"(?s)horizon: 10 in config.json, 5 now.*delete "):
        build_context(preset("smoke").replace(horizon=5), smoke_run, resume=True)


def test_network_files_are_validated_against_this_runs_networks(smoke_ctx, smoke_run, tmp_path):
    sac = smoke_ctx.sac
    wide_cfg = dataclasses.replace(sac.config, hidden_sizes=(64, 64))
    wide = make_sac(wide_cfg, sac.obs_shape, sac.obs_dtype, sac.action_size)
    with pytest.raises(FileValidationError, match=r"actor_params.*network width 32 but this run's"):
        read_params(
            smoke_run / "actor_params",
            jax.eval_shape(wide.init, jax.random.PRNGKey(0)).actor_params,
        )
    template = jax.eval_shape(sac.init, jax.random.PRNGKey(0)).actor_params
    empty = tmp_path / "empty"
    empty.mkdir()
    a_file = tmp_path / "a_file"
    a_file.write_bytes(b"\xc1\xff not a network")
    truncated = tmp_path / "truncated"
    shutil.copytree(smoke_run / "actor_params", truncated)
    for data in truncated.rglob("*"):
        if data.is_file() and data.name != "commit_success.txt" and data.stat().st_size > 64:
            data.write_bytes(data.read_bytes()[:32])
    foreign = tmp_path / "foreign"
    shutil.copytree(smoke_run / "asap_rl" / "checkpoints", foreign)
    for bad in (empty, a_file, truncated, foreign, tmp_path / "missing"):
        with pytest.raises(FileValidationError, match=re.escape(str(bad))):
            read_params(bad, template)


def test_a_recovered_file_of_another_skill_or_configuration_is_refused(smoke_ctx, tmp_path):
    demos = stage_demos(smoke_ctx)
    ctx = dataclasses.replace(smoke_ctx, run_dir=tmp_path)
    with np.load(smoke_ctx.run_dir / "recovered.npz") as f:
        data = {k: f[k] for k in f.files if k != "meta"}
    path = tmp_path / "recovered.npz"
    np.savez(path, **{**data, "action": data["action"][:, :3]})  # a 3-parameter run's file
    with pytest.raises(
        FileValidationError, match=r"recovered\.npz holds 3-parameter skills, but this run's"
    ):
        stage_recovery(ctx, demos)
    np.savez(path, **data)
    with pytest.raises(FileValidationError, match="older version of asap-jax"):
        stage_recovery(ctx, demos)
    other = recovery_sections(ctx.config.replace(recovery_batch=128), 4)
    write_recovered(path, data, other)
    with pytest.raises(FileValidationError, match=r"recovery_batch: 128 in file, 256 now"):
        stage_recovery(ctx, demos)
    path.write_bytes(b"")
    with pytest.raises(FileValidationError, match=r"recovered\.npz is not a readable"):
        stage_recovery(ctx, demos)


def test_cached_demos_and_json_of_another_configuration_are_refused(smoke_ctx, tmp_path):
    other = dataclasses.replace(smoke_ctx, config=smoke_ctx.config.replace(seed=3))
    with pytest.raises(FileValidationError, match=r"(?s)demos\.npz was made with another.*seed"):
        stage_demos(other)
    with pytest.raises(FileValidationError, match=r"summary\.json was made by another run"):
        stage_evaluate(other, None, None)
    ctx = dataclasses.replace(smoke_ctx, run_dir=tmp_path)
    shutil.copytree(smoke_ctx.run_dir / "asap_rl", tmp_path / "asap_rl")
    (tmp_path / "asap_rl" / "history.json").write_bytes(b"\x00\xff")
    with pytest.raises(FileValidationError, match=r"history\.json is not readable JSON"):
        stage_rl(ctx, None)


def test_dagger_rounds_refine_the_actor_and_a_stopped_stage_reuses_its_rounds(
    smoke_run, tmp_path, monkeypatch
):
    from asap_jax.demos import DemoFileError
    from asap_jax.priors import DaggerConfig

    cfg = preset("smoke").replace(dagger=DaggerConfig(rounds=2, episodes=4, max_decisions=20))
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for name in ("demos.npz", "recovered.npz"):  # they do not depend on the DAgger settings
        shutil.copy(smoke_run / name, run_dir / name)
    lines = []
    ctx = build_context(cfg, run_dir, resume=True, progress=False, log=lines.append)
    demos = stage_demos(ctx)
    data = stage_recovery(ctx, demos)
    actor = stages.stage_actor(ctx, demos, data)
    rounds = json.loads((run_dir / "dagger.json").read_text())
    assert [r["round"] for r in rounds] == [1, 2]
    assert all(r["labels"] > 0 for r in rounds)
    assert rounds[0]["examples"] == len(data["action"]) + rounds[0]["labels"]
    assert rounds[1]["examples"] == rounds[0]["examples"] + rounds[1]["labels"]
    assert any("DAgger round 2/2: the actor succeeded in" in line for line in lines)
    assert ctx.timings["dagger"] > 0.0
    # Stopped after round 1: the round's labels are read back, not rolled out again, and the
    # refit gives the same actor (same data, same keys).
    shutil.rmtree(run_dir / "actor_params")
    for name in ("dagger.json", "dagger/round_2.npz", "dagger/round_2_recovered.npz"):
        (run_dir / name).unlink()
    lines.clear()
    ctx = build_context(cfg, run_dir, resume=True, progress=False, log=lines.append)
    again = stages.stage_actor(ctx, demos, data)
    assert "[3/6] DAgger round 1: cached round_1.npz" in lines
    assert not any("DAgger round 2: cached" in line for line in lines)
    for a, b in zip(
        jax.tree_util.tree_leaves(actor), jax.tree_util.tree_leaves(again), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    # Ctrl-C in round 2: the message names the rounds kept, and nothing of round 2 is written.
    shutil.rmtree(run_dir / "actor_params")
    for name in ("dagger/round_2.npz", "dagger/round_2_recovered.npz"):
        (run_dir / name).unlink()

    def stopped(*_):
        raise KeyboardInterrupt

    monkeypatch.setattr(stages, "_relabeller", lambda ctx: stopped)
    ctx = build_context(cfg, run_dir, resume=True, progress=False, log=lines.append)
    with pytest.raises(KeyboardInterrupt) as err:
        stages.stage_actor(ctx, demos, data)
    message = interruption_message(ctx, err.value)
    assert "DAgger round 2 of 2" in message and "DAgger rounds 1-1" in message, message
    assert "are kept" in message and "--resume" in message
    assert not (run_dir / "dagger" / "round_2.npz").exists()
    assert not (run_dir / "actor_params").exists()
    # The next stage does not inherit what this one kept.
    ctx.enter("critic pretraining")
    message = interruption_message(ctx, KeyboardInterrupt())
    assert "DAgger" not in message and "nothing of this stage was saved" in message, message
    monkeypatch.undo()
    # A round file made under other settings, or a broken one, is refused with its path.
    other = ctx.config.replace(dagger=DaggerConfig(rounds=2, episodes=4, label_noise_std=0.1))
    with pytest.raises(DemoFileError, match=r"round_1\.npz was made with another"):
        stages.dagger_round(dataclasses.replace(ctx, config=other), actor, 1)
    (run_dir / "dagger" / "round_1.npz").write_bytes(b"broken")
    with pytest.raises(DemoFileError, match=r"round_1\.npz is not a readable"):
        stages.dagger_round(ctx, actor, 1)
