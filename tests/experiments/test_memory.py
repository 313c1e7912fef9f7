"""Start-up memory check of every pipeline stage (issue 16): arithmetic only, nothing allocated."""

import jax
import numpy as np
import pytest

from asap_jax.agents.replay import replay_memory_bytes
from asap_jax.training import replay_item_spec
from experiments import highway, memory
from experiments.pipeline import build_context
from experiments.presets import preset

GIB = 2**30


PAPER_OBS_REPLAY = preset("paper").replace(replay_scenes=False)


@pytest.fixture(scope="module")
def paper_needs():
    """The paper preset with observations (not scenes) in replay."""
    return {n.stage: n for n in memory.pipeline_needs(PAPER_OBS_REPLAY)}


def test_the_paper_preset_fits_one_gpu_by_storing_scenes():
    cfg = preset("paper")
    assert cfg.stores_scenes  # the default for the BEV
    needs = {n.stage: n for n in memory.pipeline_needs(cfg)}
    env, params = cfg.make_env()
    scene = jax.eval_shape(lambda k: env.reset_state(k, params), jax.random.PRNGKey(0))
    item = replay_item_spec(scene, 4)
    assert needs["critic"].bytes == replay_memory_bytes(100_000, item)
    assert needs["asap_rl"].bytes == replay_memory_bytes(100_000, item, 3)
    assert needs["critic"].bytes < 2 * GIB and needs["asap_rl"].bytes < 4 * GIB
    memory.check_needs(needs.values(), available=80 * GIB, where="an 80 GB GPU")
    assert not preset("cpu").stores_scenes  # vector observations are smaller than scenes


def test_the_paper_preset_needs_are_the_replay_formulas(paper_needs):
    obs = jax.ShapeDtypeStruct((200, 200, 5), np.uint8)
    item = replay_item_spec(obs, 4)
    assert paper_needs["critic"].bytes == replay_memory_bytes(100_000, item)
    assert paper_needs["asap_rl"].bytes == replay_memory_bytes(100_000, item, 3)
    assert paper_needs["critic"].bytes / GIB == pytest.approx(37.26, abs=0.01)
    assert paper_needs["asap_rl"].bytes / GIB == pytest.approx(111.77, abs=0.01)
    assert list(paper_needs) == [
        "demos",
        "recovery",
        "actor",
        "critic",
        "asap_rl",
        "evaluate",
    ]


def test_the_paper_preset_is_refused_at_start_up_with_every_stage_listed(
    paper_needs, tmp_path, capsys
):
    with pytest.raises(MemoryError) as info:
        memory.check_needs(paper_needs.values(), available=24 * GIB, where="host RAM")
    msg = str(info.value)
    assert "critic pretraining: 37.3 GiB, asap_rl: 111.8 GiB" in msg
    assert "available: 24.0 GiB of host RAM" in msg
    assert "Too big: critic pretraining, asap_rl" in msg
    memory.check_needs(paper_needs.values(), available=200 * GIB)  # fits a big machine

    # build_context refuses before config.json exists, after printing one line per stage.
    run_dir = tmp_path / "paper"
    lines = []
    with pytest.raises(MemoryError, match=r"critic pretraining: 37\.3 GiB"):
        build_context(
            PAPER_OBS_REPLAY, run_dir, resume=False, log=lines.append, available_memory=8 * GIB
        )
    assert not (run_dir / "config.json").exists()
    assert lines[0].startswith("memory per stage (available: 8.0 GiB")
    assert any(line.split()[:2] == ["critic", "pretraining"] for line in lines[1:])


def test_the_cli_exits_2_on_a_refusal(tmp_path, monkeypatch, capsys):
    # The smoke preset on the full 200 x 200 BEV: 2 seeds x 512 transitions x 400 KB = 0.38 GiB.
    monkeypatch.setattr(
        "experiments.pipeline.available_memory_bytes", lambda: (GIB * 3 // 10, "host RAM")
    )
    args = ["--preset", "smoke", "--run-dir", str(tmp_path / "r"), "--no-progress"]
    bev = ["--observation", "bev", "--bev-size", "200", "--replay-scenes", "False"]
    assert highway.main([*args, *bev]) == 2
    captured = capsys.readouterr()
    assert "Too big: asap_rl." in captured.err
    assert "asap_rl" in captured.out  # the per-stage table came first
    assert not (tmp_path / "r" / "config.json").exists()


def test_dagger_rounds_add_their_labels_to_the_actor_stage():
    from asap_jax.priors import DaggerConfig

    cfg = preset("cpu")
    base = {n.stage: n for n in memory.pipeline_needs(cfg)}
    dagger = DaggerConfig(rounds=3, episodes=256, max_decisions=100)
    more = {n.stage: n for n in memory.pipeline_needs(cfg.replace(dagger=dagger))}
    labels = 3 * 256 * 100
    assert "76,800 DAgger labels" in more["actor"].detail
    assert more["actor"].bytes > base["actor"].bytes
    env, params = cfg.make_env()
    scene = jax.eval_shape(lambda k: env.reset_state(k, params), jax.random.PRNGKey(0))
    scene_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(scene))
    per_example = np.prod(env.observation_shape) * 4 + scene_bytes + 4 * 4
    rollout = 2 * 256 * 100 * (scene_bytes + 11 * 7 * 4)
    assert more["actor"].bytes - base["actor"].bytes == labels * per_example + rollout
    # Every other stage is unchanged.
    assert all(more[s].bytes == base[s].bytes for s in base if s != "actor")
