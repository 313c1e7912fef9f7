"""``python -m experiments.evaluate``: its command line, and evaluating a run's checkpoint, its
final actors and an exported policy without building a trainer."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest
import tyro

from asap_jax import checkpoint as ckpt
from asap_jax.agents.sac import make_sac
from asap_jax.files import canonical, config_diff
from asap_jax.policy import actor_template
from asap_jax.skill_env import SkillEnv
from experiments import evaluate
from experiments.artifacts import to_jsonable
from experiments.presets import preset


def test_the_command_line_keeps_its_flags_and_defaults(tmp_path, capsys):
    args = tyro.cli(evaluate.EvaluateArgs, args=["--run", str(tmp_path)])
    assert args == evaluate.EvaluateArgs(run=tmp_path)
    assert (args.stage, args.source, args.episodes, args.seed) == (
        "asap_rl",
        "checkpoint",
        100,
        12345,
    )
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(["--run", str(tmp_path), "--episodes", "0"])
    assert exit_info.value.code == 2
    assert "--episodes must be an integer >= 1" in capsys.readouterr().err
    assert evaluate.main(["--run", str(tmp_path / "nowhere")]) == 2
    assert "has no config.json" in capsys.readouterr().err


def test_a_junction_run_from_before_the_junction_block_loads_without_it(tmp_path):
    cfg = preset("smoke", "roundabout")
    saved = canonical(to_jsonable(cfg))
    (tmp_path / "config.json").write_text(json.dumps(saved))
    assert evaluate.load_config(tmp_path).env.num_conflicts == cfg.env.num_conflicts == 4
    del saved["env"]["num_conflicts"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    assert evaluate.load_config(tmp_path).env.num_conflicts == 0
    # A resume compares the same way: the old run is the run without the block.
    without = canonical(to_jsonable(cfg.replace(env=dataclasses.replace(cfg.env, num_conflicts=0))))
    assert config_diff(saved, without, new_unset_ok=True) == []
    assert config_diff(saved, canonical(to_jsonable(cfg)), new_unset_ok=True) == [
        "env.num_conflicts: missing in file, now 4"
    ]


@pytest.mark.slow
def test_a_checkpoint_its_final_actors_and_an_exported_policy_evaluate_alike(tmp_path, capsys):
    cfg = preset("smoke")
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(canonical(to_jsonable(cfg))))
    env, _ = cfg.make_env()
    action_size = SkillEnv(env, skill=cfg.skill, horizon=cfg.horizon).action_size
    sac = make_sac(cfg.sac, tuple(env.observation_shape), env.observation_dtype, action_size)
    rng = np.random.default_rng(0)
    actors = jax.tree.map(
        lambda s: (0.1 * rng.standard_normal(s.shape)).astype(s.dtype),
        actor_template(sac, cfg.num_seeds),
    )
    state = {"agent": {"actor_params": actors, "log_alpha": np.zeros(cfg.num_seeds)}}
    ckpt.save_checkpoint(run / "asap_rl" / "checkpoints", 3, state, {})
    ckpt.save_params(run / "asap_rl" / "final_params", actors)

    def summary(*flags):
        out = tmp_path / "summary.json"
        assert evaluate.main(["--run", str(run), "--episodes", "1", "--out", str(out), *flags]) == 0
        return json.loads(out.read_text())

    from_checkpoint = summary("--export", str(tmp_path / "policies"))
    assert from_checkpoint["source"] == "asap_rl/checkpoints/chunk_00000003"
    assert len(from_checkpoint["per_seed"]) == cfg.num_seeds
    assert summary("--source", "final")["per_seed"] == from_checkpoint["per_seed"]
    exported = summary("--policy", str(tmp_path / "policies" / "seed_0"))
    assert exported["per_seed"] == from_checkpoint["per_seed"][:1]
    assert "success" in capsys.readouterr().out
    # Asking where the collisions were changes no metric, and lists every one of them.
    found = tmp_path / "collisions.json"
    assert summary("--collisions", str(found))["per_seed"] == from_checkpoint["per_seed"]
    listed = json.loads(found.read_text())
    expected = round(sum(s["collision"] for s in from_checkpoint["per_seed"]))
    assert len(listed["collisions"]) == listed["summary"]["collisions"] == expected
    assert listed["summary"]["episodes"] == cfg.num_seeds
    # The speed profile: every decision of an episode in one of its bins; without the run's
    # demonstrations, no expert profile.
    profiled = tmp_path / "profile.json"
    assert summary("--profile", str(profiled))["per_seed"] == from_checkpoint["per_seed"]
    rows = json.loads(profiled.read_text())
    assert len(rows["agent"]) == 10 and rows["expert"] is None
    total = sum(r["decisions_per_episode"] for r in rows["agent"])
    assert 1 <= total <= cfg.eval_max_decisions
    assert "completion | agent" in capsys.readouterr().out
    # A corrupt demonstration file costs the expert's profile only, with the reason.
    (run / "demos.npz").write_bytes(b"broken")
    summary("--profile", str(profiled))
    assert json.loads(profiled.read_text())["expert"] is None
    assert "demos.npz is not a readable" in capsys.readouterr().err


def test_ctrl_c_ends_in_a_message_and_status_130(tmp_path, monkeypatch, capsys):
    def stopped(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "_evaluate", stopped)
    assert evaluate.main(["--run", str(tmp_path)]) == 130
    assert "interrupted: the outputs written so far are complete" in capsys.readouterr().err
