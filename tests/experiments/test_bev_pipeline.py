"""The main job learning from the BEV, end to end: the smoke preset with ``--observation bev``
and a tiny 16 × 16 raster runs every stage with the shared patch encoder and scene replay, and
its saved networks and checkpoints are the BEV ones."""

import json

import jax
import numpy as np
import pytest

from asap_jax.agents import networks
from experiments import highway
from experiments.artifacts import read_params
from experiments.pipeline import build_context
from experiments.summary import SUMMARY_METRICS

ARGS = ["--preset", "smoke", "--observation", "bev", "--bev-size", "16", "--no-progress"]


@pytest.fixture(scope="module")
def bev_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("smoke-bev")
    assert highway.main([*ARGS, "--run-dir", str(run_dir)]) == 0
    return run_dir


def test_bev_smoke_pipeline_trains_the_shared_encoder_from_scenes(bev_run):
    config = json.loads((bev_run / "config.json").read_text())
    assert config["env"]["observation"] == "bev" and config["sac"]["architecture"] == "patch"
    summary = json.loads((bev_run / "summary.json").read_text())
    for name in SUMMARY_METRICS:
        assert np.isfinite(summary["metrics"][name]["mean"]), name
    assert (bev_run / "episode_0.gif").is_file() and (bev_run / "learning_curves.png").is_file()

    cfg = highway.config_from_args(highway.parse_args([*ARGS, "--run-dir", str(bev_run)]))
    ctx = build_context(cfg, bev_run, resume=True, progress=False, log=lambda *_: None)
    assert ctx.sac.obs_shape == (16, 16, 5) and ctx.compact is not None
    fresh = ctx.sac.init(jax.random.PRNGKey(0))
    actor = read_params(bev_run / "actor_params", fresh.actor_params)
    assert "encoder" in actor["params"]
    critic = read_params(
        bev_run / "critic_params",
        {"critic": fresh.critic_params, "target": fresh.target_critic_params},
    )
    assert set(critic["target"]["params"]) == {"heads"}
    # Critic pretraining held the encoder at the pretrained actor's (it is the actor's input).
    encoder_gap = jax.tree.map(
        lambda a, c: float(np.max(np.abs(np.asarray(a) - np.asarray(c)))),
        actor["params"]["encoder"],
        critic["critic"]["params"]["encoder"],
    )
    assert max(jax.tree.leaves(encoder_gap)) == 0.0
    records = [json.loads(line) for line in (bev_run / "asap_rl" / "metrics.jsonl").open()]
    # null where a chunk ran no update yet (replay below its minimum size)
    losses = [x for r in records for x in r.get("train/critic_loss", []) if x is not None]
    assert losses and np.all(np.isfinite(losses))
    assert networks.shares_encoder(ctx.sac.config.architecture)
