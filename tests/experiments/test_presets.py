"""The typed pipeline configuration: presets, ``resolve``, the generated command line and the
run-directory check (host-side only: nothing is compiled)."""

import dataclasses
import json

import pytest

import envs
from experiments import highway
from experiments.pipeline import RunDirError, open_run_dir
from experiments.presets import (
    PRESETS,
    EnvParamsOverrides,
    PipelineConfig,
    critic_train_like,
    preset,
    resolve,
)


def test_env_params_overrides_has_one_optional_field_per_env_param():
    names = [f.name for f in dataclasses.fields(EnvParamsOverrides)]
    assert names == [f.name for f in dataclasses.fields(envs.EnvParams)]
    assert all(v is None for v in dataclasses.asdict(EnvParamsOverrides()).values())
    doc = EnvParamsOverrides.__doc__
    assert all(f"        {name}: " in doc for name in names)


def test_a_config_builds_its_env_from_the_static_config_and_the_set_params():
    cfg = preset("smoke").replace(env_params=EnvParamsOverrides(idm_accel_max=2.5))
    env, params = cfg.make_env()
    assert env.config == cfg.env
    assert float(params.idm_accel_max) == 2.5
    assert float(params.idm_decel_comfort) == envs.EnvParams().idm_decel_comfort
    assert cfg.env_overrides() == {
        "first_block_m": 80.0,
        "num_blocks": 0,
        "max_vehicles": 16,
        "spawn_range_m": 60.0,
        "idm_accel_max": 2.5,
    }
    bev = preset("smoke").replace(env=envs.HighwayConfig(bev=envs.BEVConfig(size_px=64)))
    assert bev.env_overrides() == {"bev": {"size_px": 64}}


@pytest.mark.parametrize("name", PRESETS)
def test_critic_pretraining_collects_like_the_rl_stage(name):
    cfg = preset(name)
    assert cfg.preset == name
    critic = cfg.critic_train
    expected = critic_train_like(cfg.train, critic.checkpoint_every_chunks)
    assert critic == expected
    assert critic.eval_every_chunks == 0


def test_unknown_presets_are_refused():
    with pytest.raises(ValueError, match=r"unknown preset 'huge'"):
        preset("huge")
    with pytest.raises(ValueError, match=r"PipelineConfig\.preset"):
        PipelineConfig(preset="huge")


def test_resolve_shares_num_envs_between_the_collecting_stages():
    cfg = preset("smoke")
    assert resolve(cfg) == cfg
    out = resolve(cfg, num_envs=5)
    assert out.train.num_envs == out.critic_train.num_envs == 5
    assert out.train == dataclasses.replace(cfg.train, num_envs=5)
    with pytest.raises(ValueError, match=r"TrainConfig\.num_envs"):
        resolve(cfg, num_envs=0)


def test_resolve_gives_a_bev_the_shared_patch_encoder_instead_of_the_mlp():
    cfg = preset("smoke")
    bev = cfg.replace(env=cfg.env.replace(observation="bev"))
    assert resolve(bev).sac.architecture == "patch"
    assert resolve(cfg).sac.architecture == "mlp"
    paper = bev.replace(sac=dataclasses.replace(bev.sac, architecture="paper"))
    assert resolve(paper).sac.architecture == "paper"


def test_cpu_bev_preset_is_the_cpu_preset_seen_through_a_small_bev():
    cpu, bev = preset("cpu"), preset("cpu-bev")
    assert bev.env.observation == "bev" and bev.stores_scenes
    assert bev.env.bev.size_px == 64
    assert bev.env.bev.range_m == pytest.approx(preset("paper").env.bev.range_m)  # 100 m
    assert bev.sac.architecture == "patch"
    assert bev.train == dataclasses.replace(cpu.train, num_chunks=20)
    assert bev.critic_train == cpu.critic_train
    assert bev.demo_episodes == cpu.demo_episodes and bev.num_seeds == cpu.num_seeds
    assert bev.env.replace(observation="vector", bev=cpu.env.bev) == cpu.env


# ------------------------------------------------------------------------ the command line


@pytest.mark.parametrize("name", PRESETS)
def test_the_command_line_without_options_gives_the_preset(name):
    assert highway.config_from_args(highway.parse_args(["--preset", name])) == preset(name)
    assert highway.config_from_args(highway.parse_args([f"--preset={name}"])) == preset(name)


def test_the_default_preset_depends_on_the_backend():
    assert highway.parse_args([]).config == preset(highway.default_preset())


def test_every_setting_is_a_flag():
    command = highway.parse_args(
        [
            "--preset",
            "smoke",
            "--train.batch-size",
            "64",
            "--sac.actor-lr",
            "1e-4",
            "--env.bev.size-px",
            "64",
            "--env.lane-counts",
            "3",
            "4",
            "--env-params.idm-accel-max",
            "2.5",
            "--rule-expert.noise-std",
            "0.1",
            "--no-progress",
            "--resume",
            "--run-dir",
            "r",
        ]
    )
    cfg = command.config
    assert cfg.train.batch_size == 64 and cfg.sac.actor_lr == 1e-4
    assert cfg.env.bev.size_px == 64 and cfg.env.lane_counts == (3, 4)
    assert cfg.env_params == EnvParamsOverrides(idm_accel_max=2.5)
    assert cfg.rule_expert.noise_std == 0.1
    assert (command.run_dir, command.resume, command.progress) == ("r", True, False)


def test_the_flags_of_earlier_versions_still_work():
    args = ["--preset", "smoke", "--seed", "4", "--num-seeds", "1", "--expert", "rl"]
    args += ["--skill", "reference", "--horizon", "5", "--demo-episodes", "7"]
    args += ["--critic-updates", "9", "--pretrain-epochs", "2", "--entropy-weight", "0.5"]
    args += ["--rl-chunks", "3", "--eval-episodes", "6", "--num-envs", "3"]
    args += ["--observation", "bev", "--bev-size=64"]
    cfg = highway.config_from_args(highway.parse_args(args))
    smoke = preset("smoke")
    assert cfg == smoke.replace(
        seed=4,
        num_seeds=1,
        expert="rl",
        skill="reference",
        horizon=5,
        demo_episodes=7,
        critic_pretrain_updates=9,
        actor_pretrain=dataclasses.replace(smoke.actor_pretrain, epochs=2, entropy_weight=0.5),
        train=dataclasses.replace(smoke.train, num_chunks=3, num_envs=3),
        critic_train=dataclasses.replace(smoke.critic_train, num_envs=3),
        eval_episodes=6,
        env=smoke.env.replace(observation="bev", bev=envs.BEVConfig(size_px=64)),
        sac=dataclasses.replace(smoke.sac, architecture="patch"),
    )


def test_help_shows_the_presets_values_and_the_env_param_defaults(capsys):
    with pytest.raises(SystemExit) as info:
        highway.parse_args(["--preset", "smoke", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--train.batch-size", "--sac.actor-lr", "--env.bev.size-px", "--critic-updates"):
        assert flag in text, flag
    flat = " ".join(text.replace("│", " ").split())
    assert "--demo-episodes INT expert episodes rolled out (vmapped). (default: 4)" in flat
    idm = flat[flat.index("--env-params.idm-accel-max") :]
    assert idm[: idm.index("--env-params.idm-decel-comfort")].endswith("(default: 3.0) ")


def test_bad_command_lines_exit_with_the_parsers_message(capsys):
    with pytest.raises(SystemExit) as info:
        highway.parse_args(["--preset", "huge"])
    assert info.value.code == 2
    assert "huge" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        highway.parse_args(["--train.no-such-setting", "1"])
    assert "no-such-setting" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:  # a value the parser cannot read names its flag
        highway.parse_args(["--train.batch-size", "abc"])
    assert info.value.code == 2
    assert "--train.batch-size" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"TrainConfig.batch_size must be an integer >= 1"):
        highway.parse_args(["--train.batch-size", "-3"])  # a readable value the config refuses


# ------------------------------------------------------------------------ the run directory


def test_a_run_dir_with_work_is_refused_under_another_env_and_kept_under_the_same(tmp_path):
    cfg = preset("smoke")
    open_run_dir(tmp_path, cfg, resume=False).commit(lambda _: None)
    (tmp_path / "demos.npz").write_bytes(b"work")
    assert json.loads((tmp_path / "config.json").read_text())["env"]["num_blocks"] == 0
    with pytest.raises(RunDirError, match="--resume"):
        open_run_dir(tmp_path, cfg, resume=False)
    open_run_dir(tmp_path, cfg, resume=True)
    other = cfg.replace(env=cfg.env.replace(num_maps=3))
    with pytest.raises(RunDirError, match=r"differs in: env\).*\n  env\.num_maps: 0 in config"):
        open_run_dir(tmp_path, other, resume=True)


def test_a_run_dir_without_work_is_taken_over(tmp_path):
    (tmp_path / "config.json").write_text('{"preset": "smoke"}')
    lines = []
    opened = open_run_dir(tmp_path, preset("smoke"), resume=False)
    assert opened.taking_over
    opened.commit(lines.append)
    assert "replaced" in lines[0]
    assert json.loads((tmp_path / "config.json").read_text())["horizon"] == 10


def test_dagger_settings_are_checked_and_need_the_rule_expert():
    from asap_jax.priors import DaggerConfig

    for bad, match in (
        (dict(rounds=-1), r"DaggerConfig\.rounds must be an integer >= 0"),
        (dict(episodes=0), r"DaggerConfig\.episodes must be an integer >= 1"),
        (dict(max_decisions=0), r"DaggerConfig\.max_decisions must be an integer >= 1"),
        (dict(label_noise_std=float("nan")), r"DaggerConfig\.label_noise_std"),
    ):
        with pytest.raises(ValueError, match=match):
            DaggerConfig(**bad)
    with pytest.raises(ValueError, match=r"dagger\.rounds=2 needs expert='rule'.*got expert='rl'"):
        preset("smoke").replace(expert="rl", dagger=DaggerConfig(rounds=2))
    with pytest.raises(ValueError, match=r"PipelineConfig\.dagger"):
        preset("smoke").replace(dagger={"rounds": 1})


def test_a_run_saved_before_dagger_resumes_as_behaviour_cloning(tmp_path):
    from asap_jax.files import canonical, config_diff
    from asap_jax.io import to_jsonable
    from asap_jax.priors import DaggerConfig

    cfg = preset("smoke")
    saved = canonical(to_jsonable(cfg))
    del saved["dagger"]
    cloning = canonical(to_jsonable(cfg.replace(dagger=DaggerConfig(rounds=0))))
    assert config_diff(saved, cloning, new_unset_ok=True) == []
    refining = canonical(to_jsonable(cfg.replace(dagger=DaggerConfig(rounds=3))))
    (diff,) = config_diff(saved, refining, new_unset_ok=True)
    assert diff.startswith("dagger: missing in file, now {") and "'rounds': 3" in diff


def test_a_junction_run_saved_before_the_lane_change_closing_term_resumes_with_it_off():
    from asap_jax.files import (
        FileValidationError,
        canonical,
        check_fingerprint,
        config_diff,
        fingerprint,
    )
    from asap_jax.io import to_jsonable
    from experiments.artifacts import demos_sections

    cfg = preset("smoke", "roundabout")
    saved = canonical(to_jsonable(cfg))
    del saved["rule_expert"]["safe_time_ahead_s"]
    (diff,) = config_diff(saved, canonical(to_jsonable(cfg)), new_unset_ok=True)
    assert diff == "rule_expert.safe_time_ahead_s: missing in file, now 1.5"
    before = cfg.replace(rule_expert=dataclasses.replace(cfg.rule_expert, safe_time_ahead_s=0.0))
    assert config_diff(saved, canonical(to_jsonable(before)), new_unset_ok=True) == []
    # Its demonstrations, fingerprinted without the setting, are that configuration's.
    old_sections = demos_sections(cfg)
    del old_sections["rule_expert"]["safe_time_ahead_s"]
    del old_sections["env"]["bev"]["draw_past_end"]  # added later still
    stored = {"fingerprint": fingerprint(old_sections), "config": old_sections}
    check_fingerprint("demos.npz", stored, demos_sections(before), redo="recollect them")
    with pytest.raises(FileValidationError, match=r"safe_time_ahead_s: missing in file, now 1\.5"):
        check_fingerprint("demos.npz", stored, demos_sections(cfg), redo="recollect them")
    # A file written between the two additions has the later one's key missing only.
    between = demos_sections(before)
    del between["env"]["bev"]["draw_past_end"]
    stored = {"fingerprint": fingerprint(between), "config": between}
    check_fingerprint("demos.npz", stored, demos_sections(before), redo="recollect them")


def test_only_the_highway_cpu_presets_charge_a_timeout_and_draw_the_road_past_its_end():
    cpu, bev = preset("cpu"), preset("cpu-bev")
    for p in (cpu, bev):
        assert p.env_params.overrides() == {"reward_timeout": -4.0}, p.preset
        assert envs.EnvParams().reward_crash < p.env_params.reward_timeout < 0  # a crash is worse
        assert p.env.timeout_is_terminal
    assert cpu.env.observation == "vector" and cpu.train.num_chunks == 60  # it sees the time
    assert bev.env.bev.draw_past_end and not cpu.env.bev.draw_past_end
    # The paper's setting keeps the original's free timeout and MetaDrive's road end; the
    # junctions, where the penalty did not help, the original's rewards.
    for other in (preset("paper"), preset("smoke")):
        assert other.env_params.overrides() == {}, other.preset
        assert not other.env.bev.draw_past_end
    for scenario in ("roundabout", "intersection"):
        for name in ("cpu", "cpu-bev"):
            junction = preset(name, scenario)
            assert junction.env_params.overrides() == {}, (scenario, name)
            assert not junction.env.bev.draw_past_end
        assert preset("cpu", scenario).train.num_chunks == 30
