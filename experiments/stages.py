"""The stages of the ASAP-RL pipeline (paper Algorithm 1), each cached in the run directory.

    1 stage_demos     demos.npz            expert demonstrations in control space
    2 stage_recovery  recovered.npz        skill parameters θ of every T-step segment (D_θ)
    3 stage_actor     actor_params/        the actor pretrained on D_θ (+ actor_history.json)
    4 stage_critic    critic/, critic_params/  twin critics fitted with the actor frozen (D'_θ)
    5 stage_rl        asap_rl/             SAC over skills from both pretrained networks
    6 stage_evaluate  summary.json, learning_curves.png, episode_*.gif (experiments.summary)

Each stage takes the run's ``Context``, returns its result and skips the work when its artifact
is already there (validated by ``experiments.artifacts``). A training stage stopped by
SIGINT/SIGTERM saves a checkpoint, writes no artifact and raises ``StageInterrupted``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs
from asap_jax import demos as demos_lib
from asap_jax import skills
from asap_jax.agents.sac import SAC, make_sac
from asap_jax.files import FileValidationError, canonical, read_json
from asap_jax.io import to_jsonable, write_json_atomic
from asap_jax.priors import pretrain_actor
from asap_jax.skill_env import SkillEnv
from asap_jax.training import CompactReplay, TrainConfig, run
from experiments.artifacts import (
    demos_sections,
    read_params,
    read_recovered,
    recovery_sections,
    unfinished_chunks,
    write_params,
    write_recovered,
)
from experiments.presets import PipelineConfig


class StageInterrupted(KeyboardInterrupt):
    """A training stage stopped on SIGINT/SIGTERM after saving a checkpoint.

    Its artifact was not written; ``--resume`` continues the stage from the checkpoint.

    Attributes:
        stage: the stage's name.
        checkpoint_dir: where its checkpoint is.
    """

    def __init__(self, stage: str, checkpoint_dir: Path):
        super().__init__(
            f"interrupted during {stage}; checkpoint saved in {checkpoint_dir}; rerun with "
            "--resume to continue"
        )
        self.stage = stage
        self.checkpoint_dir = checkpoint_dir


# ------------------------------------------------------------------------------------ helpers


def _cached_result(
    ctx: Context, path: Path, ckpt_dir: Path | None, num_chunks: int, label: str
) -> bool:
    """Whether the stage result ``path`` can be used as cached.

    A result next to a training checkpoint short of ``num_chunks`` was written by an
    interrupted run of an older version (which saved results on interrupt): it is ignored, with
    a message, and the training continues from the checkpoint.
    """
    if not path.exists():
        return False
    unfinished = None if ckpt_dir is None else unfinished_chunks(ckpt_dir, num_chunks)
    if unfinished is None:
        return True
    ctx.log(
        f"{label}: {path.name} was written by an interrupted run (checkpoint after chunk "
        f"{unfinished} of {num_chunks}); ignoring it and continuing the training"
    )
    return False


@dataclasses.dataclass
class Context:
    """What every stage needs: config, environments, agent, output folder and a logger."""

    config: PipelineConfig
    run_dir: Path
    env: Any
    env_params: Any
    skill_env: SkillEnv
    sac: SAC
    progress: bool
    log: Callable[[str], None]
    timings: dict[str, float]
    stage: str = "start-up"  # the stage running now (for the interrupt message)
    stage_dir: Path | None = None  # its training folder, if it has checkpoints
    # What the running stage has saved so far outside a checkpoint (for the interrupt message).
    stage_kept: str | None = None
    # Devices the training stages spread their state over (None: as many as split evenly);
    # not part of the run's configuration, so a run resumes on any device count.
    devices: int | None = None
    # Compiled programs a stage builds once and calls again (e.g. every DAgger round's).
    cache: dict[str, Any] = dataclasses.field(default_factory=dict)

    def enter(self, stage: str, stage_dir: Path | None = None) -> None:
        """Mark ``stage`` as running, with its training folder if it has checkpoints.

        What an earlier stage kept outside its checkpoints is no longer its to report, so
        ``stage_kept`` starts empty (a stage that fails leaves nothing stale for the next).
        """
        self.stage, self.stage_dir, self.stage_kept = stage, stage_dir, None

    @functools.cached_property
    def train_env(self) -> Any:
        """The auto-resetting skill-space environment the trainers use (one object, so that a
        caller holding `asap_jax.training.Programs` built for it can reuse them)."""
        return envs.AutoResetWrapper(self.skill_env)

    @functools.cached_property
    def compact(self) -> CompactReplay | None:
        """The scene replay of ``train_env`` when ``config.stores_scenes``, else None."""
        if not self.config.stores_scenes:
            return None
        return scene_replay(self.env, self.env_params, self.train_env)


def scene_replay(env: Any, env_params: Any, train_env: Any) -> CompactReplay:
    """SAC replay of scenes for ``train_env`` (any auto-resetting wrapper of the scene env
    ``env``): its transitions store ``train_env.scene(state)``, each sampled batch is
    rendered back with ``env.observe`` (exactly the observation the env returned)."""
    return CompactReplay(
        render_fn=lambda scene: env.observe(scene, env_params), scene_fn=train_env.scene
    )


def timed(ctx: Context, stage: str, fn: Callable[[], Any]) -> Any:
    start = time.perf_counter()
    out = fn()
    ctx.timings[stage] = ctx.timings.get(stage, 0.0) + time.perf_counter() - start
    write_json_atomic(ctx.run_dir / "timings.json", ctx.timings)
    return out


def policy(sac: SAC, actor_params: Any, deterministic: bool) -> Callable:
    """``(obs (B, ...), key) -> actions (B, k)`` of an actor."""
    return lambda obs, key: sac.act(actor_params, obs, key, deterministic)


def fresh_actor(ctx: Context, seed_offset: int) -> Any:
    """Freshly initialised actor parameters from the key ``seed + seed_offset``."""
    return ctx.sac.init(jax.random.PRNGKey(ctx.config.seed + seed_offset)).actor_params


def rl_seeds(cfg: PipelineConfig) -> list[int]:
    """The training seeds of the final RL stage: ``seed + 100 + i`` for each of ``num_seeds``."""
    return [cfg.seed + 100 + i for i in range(cfg.num_seeds)]


def _train_config(base: TrainConfig, updates: int) -> TrainConfig:
    """``base`` with the number of chunks that gives at least ``updates`` updates."""
    per_chunk = base.iterations_per_chunk * base.updates_per_iteration
    return dataclasses.replace(base, num_chunks=max(1, -(-updates // per_chunk)))


# ------------------------------------------------------------------------------------ stages


def stage_demos(ctx: Context) -> demos_lib.Demonstrations:
    """Stage 1: expert demonstrations in control space.

    Raises:
        StageInterrupted: the RL expert's training was stopped (its checkpoint is saved, no
            demonstrations are written).
    """
    cfg = ctx.config
    path = ctx.run_dir / "demos.npz"
    expert_dir = ctx.run_dir / "expert_rl"
    expert_train = cfg.expert_train or cfg.train
    ctx.enter("demonstrations")
    if cfg.expert == "rl":
        ctx.enter("RL expert training", expert_dir)
    template = ctx.env.reset_state(jax.random.PRNGKey(0), ctx.env_params)
    sections = demos_sections(cfg)
    expert_ckpts = expert_dir / "checkpoints" if cfg.expert == "rl" else None
    if _cached_result(ctx, path, expert_ckpts, expert_train.num_chunks, "[1/6] demonstrations"):
        demos = demos_lib.load(path, template, config=sections)
        ctx.log(f"[1/6] demonstrations: cached {path.name} ({demos.num_episodes} episodes)")
        return demos
    key = jax.random.PRNGKey(cfg.seed + 1)

    def collect():
        if cfg.expert == "rule":
            return demos_lib.collect_rule_expert(
                ctx.env,
                ctx.env_params,
                key,
                num_episodes=cfg.demo_episodes,
                horizon=cfg.horizon,
                max_steps=cfg.demo_max_steps,
                expert=cfg.rule_expert,
            )
        # The paper's RL expert: skill-space SAC without priors, rolled out deterministically.
        state, history = run(
            expert_train,
            ctx.train_env,
            ctx.env_params,
            ctx.sac,
            key=jax.random.PRNGKey(cfg.seed + 11),
            run_dir=expert_dir,
            resume=True,
            progress=ctx.progress,
            devices=ctx.devices,
            compact=ctx.compact,
        )
        if history.interrupted:
            raise StageInterrupted("RL expert training", expert_dir / "checkpoints")
        ctx.enter("demonstrations (RL expert roll-outs)")
        return demos_lib.collect_skill_agent(
            ctx.skill_env,
            ctx.env_params,
            key,
            policy(ctx.sac, state.agent.actor_params, True),
            num_episodes=cfg.demo_episodes,
            max_decisions=-(-cfg.demo_max_steps // cfg.horizon),
        )

    demos = timed(ctx, "demos", collect)
    demos.metadata.update(
        env=to_jsonable(cfg.env), env_params=to_jsonable(cfg.env_params), seed=cfg.seed + 1
    )
    ctx.log(
        f"[1/6] demonstrations: {demos.num_episodes} {cfg.expert}-expert episodes, success "
        f"{demos.success.mean():.2f}, {demos.num_segments()} segments of {cfg.horizon} steps"
    )
    if cfg.demo_successful_only or cfg.expert == "rl":
        demos = demos.select(demos.success)
        if demos.num_episodes == 0:
            raise RuntimeError(
                "no successful expert episode to learn from; train the expert longer "
                "(expert_train) or use --expert rule."
            )
    demos_lib.save(demos, path, config=sections)
    return demos


def stage_recovery(ctx: Context, demos: demos_lib.Demonstrations) -> dict[str, np.ndarray]:
    """Stage 2: recover θ for every demonstration segment (batched, jitted)."""
    path = ctx.run_dir / "recovered.npz"
    cfg = ctx.config
    ctx.enter("recovery")
    action_size = ctx.skill_env.action_size
    sections = recovery_sections(cfg, action_size)
    if path.exists():
        data = read_recovered(path, sections, action_size=action_size, skill=cfg.skill, demos=demos)
        ctx.log(f"[2/6] recovery: cached {path.name} ({len(data['action'])} segments)")
        return data

    def recover_all():
        return recover_segments(cfg, ctx.skill_env, demos, jax.random.PRNGKey(cfg.seed + 2))

    data = timed(ctx, "recovery", recover_all)
    err = data["error"]
    stats = {
        "segments": len(err),
        "error_mean_m": float(err.mean()),
        "error_median_m": float(np.median(err)),
        "error_p95_m": float(np.percentile(err, 95)),
        "seconds": ctx.timings["recovery"],
    }
    write_json_atomic(ctx.run_dir / "recovery_stats.json", stats)
    ctx.log(
        f"[2/6] recovery: {len(err)} segments in {stats['seconds']:.1f} s, position error "
        f"mean {stats['error_mean_m']:.3f} m, median {stats['error_median_m']:.3f} m, "
        f"p95 {stats['error_p95_m']:.3f} m"
    )
    write_recovered(path, data, sections)
    return data


def recover_segments(
    cfg: PipelineConfig, skill_env: SkillEnv, demos: demos_lib.Demonstrations, key: jax.Array
) -> dict[str, np.ndarray]:
    """θ of every ``horizon``-step segment of ``demos`` (batched, jitted; one compiled shape).

    Returns:
        Host arrays over the M segments: ``episode`` and ``index`` (which scene each starts
        from), ``action`` (M, k) in [-1, 1] and ``error`` (M,) mean position error, m.

    Raises:
        RuntimeError: ``demos`` holds no complete segment.
    """
    seg = demos_lib.segments(demos)
    if len(seg["episode"]) == 0:
        raise RuntimeError("the demonstrations hold no complete skill segment.")
    world = seg["world"]
    origin = world[:, 0]
    local = jax.vmap(skills.to_ego)(world[:, 1:, :4], origin[:, :2], origin[:, 2])
    v0, a0 = origin[:, 3], origin[:, 4]
    actions, errors = [], []
    for start in range(0, len(v0), cfg.recovery_batch):
        sl = slice(start, start + cfg.recovery_batch)
        n = len(v0[sl])
        pad = cfg.recovery_batch - n  # one compiled shape for every batch
        padf = lambda x, pad=pad: np.concatenate([x, np.repeat(x[-1:], pad, 0)])
        key, k = jax.random.split(key)
        if cfg.skill == "paper":
            res = skills.recover(
                skill_env.space,
                padf(np.asarray(local[sl])),
                padf(v0[sl]),
                padf(a0[sl]),
                key=k,
                config=cfg.recovery,
            )
            actions.append(np.asarray(res.action)[:n])
            errors.append(np.asarray(res.error)[:n])
        else:
            windows = reference_windows(np.asarray(local[sl]))
            params, _ = skills.reference.recover(
                padf(windows), padf(v0[sl]), key=k, config=cfg.recovery
            )
            params = np.asarray(params)[:n]
            actions.append(np.asarray(jax.vmap(skills.reference.params_to_action)(params)))
            gen = jax.vmap(
                lambda p, v: skills.reference.generate(p[0], p[1], v, p[2], cfg.horizon)
            )(params, v0[sl])
            err = np.linalg.norm(np.asarray(gen)[:, 1:, :2] - windows[:, 1:, :2], axis=-1)
            errors.append(err.mean(-1))
    return {
        "episode": seg["episode"],
        "index": seg["index"],
        "action": np.concatenate(actions).astype(np.float32),
        "error": np.concatenate(errors).astype(np.float32),
    }


def reference_windows(local: np.ndarray) -> np.ndarray:
    """Ego-frame (M, T, 4) [x, y, heading, speed] to the original's (M, T + 1, 4) windows
    [x, y, speed, yaw_deg] with the start point at the origin."""
    m = local.shape[0]
    start = np.zeros((m, 1, 4), local.dtype)
    start[:, 0, 2] = local[:, 0, 3]
    body = np.stack([local[..., 0], local[..., 1], local[..., 3], np.degrees(local[..., 2])], -1)
    return np.concatenate([start, body], axis=1)


def demo_observations(ctx: Context, demos: demos_lib.Demonstrations, data: dict) -> Any:
    """The observation at the start of every recovered segment (rendered from the scenes)."""
    scenes = jax.tree_util.tree_map(
        lambda x: jnp.asarray(x)[data["episode"], data["index"]], demos.scenes
    )
    observe = jax.jit(jax.vmap(ctx.env.observe, in_axes=(0, None)))
    return observe(scenes, ctx.env_params)


def stage_actor(ctx: Context, demos: demos_lib.Demonstrations, data: dict) -> Any:
    """Stage 3: pretrain the actor on D_θ (paper Eq. 2), then refine it by ``config.dagger``.

    Each DAgger round's labelled states and their recovered skills are kept in ``dagger/``
    (``round_<r>.npz``, ``round_<r>_recovered.npz``), so a stopped stage resumes without
    rolling them out again; ``dagger.json`` records every round.
    """
    path = ctx.run_dir / "actor_params"
    cfg = ctx.config
    ctx.enter("actor pretraining")
    template = fresh_actor(ctx, 3)
    if path.exists():
        params = read_params(path, template, "actor network")
        ctx.log(f"[3/6] actor pretraining: cached {path.name}")
        return params
    inputs = [demo_observations(ctx, demos, data)]
    actions = [data["action"]]

    def fit():
        return pretrain_actor(
            ctx.sac,
            template,
            jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *inputs),
            np.concatenate(actions),
            jax.random.PRNGKey(cfg.seed + 3),
            cfg.actor_pretrain,
        )

    params, history = timed(ctx, "actor_pretrain", fit)
    ctx.log(
        f"[3/6] actor pretraining: held-out NLL {history[0]['val_nll']:.3f} -> "
        f"{min(h['val_nll'] for h in history):.3f} over {len(history) - 1} epochs"
    )
    rounds = []
    for r in range(1, cfg.dagger.rounds + 1):
        ctx.stage = f"actor pretraining (DAgger round {r} of {cfg.dagger.rounds})"
        labels, recovered = timed(ctx, "dagger", functools.partial(dagger_round, ctx, params, r))
        ctx.stage_kept = f"the labels of DAgger rounds 1-{r} in {ctx.run_dir / 'dagger'}"
        inputs.append(demo_observations(ctx, labels, recovered))
        actions.append(recovered["action"])
        params, history = timed(ctx, "dagger", fit)
        rounds.append(
            {
                "round": r,
                "policy_success": labels.metadata["policy_success"],
                "policy_collision": labels.metadata["policy_collision"],
                "labels": len(recovered["action"]),
                "label_error_mean_m": float(recovered["error"].mean()),
                "examples": int(sum(len(a) for a in actions)),
                "val_nll": min(h["val_nll"] for h in history),
            }
        )
        ctx.log(
            f"[3/6] DAgger round {r}/{cfg.dagger.rounds}: the actor succeeded in "
            f"{rounds[-1]['policy_success']:.2f} and collided in "
            f"{rounds[-1]['policy_collision']:.2f} of {cfg.dagger.episodes} episodes; "
            f"{rounds[-1]['labels']} expert labels (recovery error "
            f"{rounds[-1]['label_error_mean_m']:.3f} m), refit on {rounds[-1]['examples']}: "
            f"held-out NLL {rounds[-1]['val_nll']:.3f}"
        )
    if rounds:
        write_json_atomic(ctx.run_dir / "dagger.json", rounds)
    write_json_atomic(ctx.run_dir / "actor_history.json", history)
    write_params(path, params, "actor network")
    ctx.stage_kept = None
    return params


def dagger_sections(cfg: PipelineConfig, action_size: int, round_index: int) -> dict[str, Any]:
    """The settings DAgger round ``round_index``'s files depend on (their fingerprint)."""
    return canonical(
        to_jsonable(
            {
                "recovery": recovery_sections(cfg, action_size),
                "actor_pretrain": cfg.actor_pretrain,
                "sac": cfg.sac,
                "dagger": cfg.dagger,
                "eval_max_decisions": cfg.eval_max_decisions,
                "round": round_index,
            }
        )
    )


def dagger_round(
    ctx: Context, actor_params: Any, round_index: int
) -> tuple[demos_lib.Demonstrations, dict[str, np.ndarray]]:
    """DAgger round ``round_index``: the states ``actor_params`` (sampling) visits, labelled by
    the rule expert, and the skills recovered from the labels; read from ``dagger/`` when a
    stopped stage already made them."""
    cfg = ctx.config
    folder = ctx.run_dir / "dagger"
    demo_path = folder / f"round_{round_index}.npz"
    rec_path = folder / f"round_{round_index}_recovered.npz"
    action_size = ctx.skill_env.action_size
    sections = dagger_sections(cfg, action_size, round_index)
    if demo_path.exists() and rec_path.exists():
        template = ctx.env.reset_state(jax.random.PRNGKey(0), ctx.env_params)
        labels = demos_lib.load(demo_path, template, config=sections)
        recovered = read_recovered(
            rec_path, sections, action_size=action_size, skill=cfg.skill, demos=labels
        )
        ctx.log(f"[3/6] DAgger round {round_index}: cached {demo_path.name}")
        return labels, recovered
    relabel = _relabeller(ctx)
    labels = relabel(actor_params, jax.random.PRNGKey(cfg.seed + 1000 + round_index))
    recovered = recover_segments(
        cfg, ctx.skill_env, labels, jax.random.PRNGKey(cfg.seed + 2000 + round_index)
    )
    demos_lib.save(labels, demo_path, config=sections)
    write_recovered(rec_path, recovered, sections)
    return labels, recovered


def _relabeller(ctx: Context) -> Callable[[Any, jax.Array], demos_lib.Demonstrations]:
    """The run's DAgger roll-out, compiled once for all its rounds (keyed by the settings it
    is built from, so a context copied with another configuration builds its own)."""
    cfg = ctx.config
    key = ("relabeller", cfg.dagger, cfg.eval_max_decisions, cfg.rule_expert, cfg.env, cfg.sac)
    if key not in ctx.cache:
        ctx.cache[key] = demos_lib.make_relabeller(
            ctx.skill_env,
            ctx.env_params,
            lambda params, obs, key: ctx.sac.act(params, obs, key, False),
            num_episodes=cfg.dagger.episodes,
            max_decisions=cfg.dagger.max_decisions or cfg.eval_max_decisions,
            expert=dataclasses.replace(cfg.rule_expert, noise_std=cfg.dagger.label_noise_std),
        )
    return ctx.cache[key]


def stage_critic(ctx: Context, actor_params: Any) -> tuple[Any, Any]:
    """Stage 4: fit the twin critics by SAC policy evaluation with the pretrained actor frozen.

    The frozen actor collects D'_θ in the environment; only the critics (and their targets)
    learn, for ``critic_pretrain_updates`` updates (the original: 4000).

    Raises:
        StageInterrupted: training was stopped; its checkpoint is in ``critic/checkpoints``
            and ``critic_params`` is not written.
    """
    path = ctx.run_dir / "critic_params"
    cfg = ctx.config
    stage_dir = ctx.run_dir / "critic"
    ctx.enter("critic pretraining", stage_dir)
    fresh = ctx.sac.init(jax.random.PRNGKey(cfg.seed + 4))
    template = {"critic": fresh.critic_params, "target": fresh.target_critic_params}
    train_cfg = _train_config(cfg.critic_train, cfg.critic_pretrain_updates)
    ckpts = stage_dir / "checkpoints"
    if _cached_result(ctx, path, ckpts, train_cfg.num_chunks, "[4/6] critic pretraining"):
        saved = read_params(path, template, "critic networks")
        ctx.log(f"[4/6] critic pretraining: cached {path.name}")
        return saved["critic"], saved["target"]
    # Every update of the stage keeps the actor (and a shared encoder) frozen, also those that
    # round the update count up to whole chunks.
    stage_updates = (
        train_cfg.num_chunks * train_cfg.iterations_per_chunk * train_cfg.updates_per_iteration
    )
    frozen_cfg = dataclasses.replace(cfg.sac, freeze_actor_updates=stage_updates)
    frozen = make_sac(frozen_cfg, ctx.sac.obs_shape, ctx.sac.obs_dtype, ctx.sac.action_size)
    init = frozen.init_from(jax.random.PRNGKey(cfg.seed + 4), actor_params=actor_params)

    def train():
        return run(
            train_cfg,
            ctx.train_env,
            ctx.env_params,
            frozen,
            key=jax.random.PRNGKey(cfg.seed + 4),
            run_dir=stage_dir,
            resume=True,
            init_state=init,
            progress=ctx.progress,
            devices=ctx.devices,
            compact=ctx.compact,
        )

    state, history = timed(ctx, "critic_pretrain", train)
    if history.interrupted:
        raise StageInterrupted("critic pretraining", stage_dir / "checkpoints")
    losses = [r.get("train/critic_loss") for r in history.records]
    losses = [x for x in losses if x is not None]
    if losses:
        ctx.log(f"[4/6] critic pretraining: TD loss {losses[0]:.3f} -> {losses[-1]:.3f}")
    params = {"critic": state.agent.critic_params, "target": state.agent.target_critic_params}
    write_json_atomic(ctx.run_dir / "critic_history.json", history.records)
    # Written last: its presence marks the stage as finished.
    write_params(path, params, "critic networks")
    return params["critic"], params["target"]


def double_init(ctx: Context, actor_params: Any, critic_params: Any, target_params: Any):
    """The ASAP-RL start: both pretrained networks, fresh optimisers, α back to its initial
    value (as the original's double initialisation)."""
    return ctx.sac.init_from(
        jax.random.PRNGKey(ctx.config.seed + 5),
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=target_params,
    )


def stage_rl(ctx: Context, init_state: Any, name: str = "asap_rl") -> tuple[Any, list[dict]]:
    """Stage 5: SAC over skills from ``init_state``, ``num_seeds`` seeds in one vmap.

    Returns:
        ``(actor_params, history_records)``: the final actors (leading seed axis) and the
        per-chunk records. A finished stage is cached in ``<name>/final_params`` and
        ``<name>/history.json``; an interrupted one resumes from its checkpoints.

    Raises:
        StageInterrupted: training was stopped; its checkpoint is in ``<name>/checkpoints``.
    """
    cfg = ctx.config
    seeds = rl_seeds(cfg)
    final_path = ctx.run_dir / name / "final_params"
    history_path = ctx.run_dir / name / "history.json"
    template = jax.vmap(lambda k: ctx.sac.init(k).actor_params)(
        jax.random.split(jax.random.PRNGKey(0), cfg.num_seeds)
    )
    ctx.enter(name, ctx.run_dir / name)
    if final_path.exists() and history_path.exists():
        params = read_params(final_path, template, f"{name} actor networks")
        records = read_json(history_path, list)
        if not all(isinstance(r, dict) and "env_steps" in r for r in records):
            raise FileValidationError(
                f"{history_path} does not hold training records (dicts with env_steps); delete "
                f"it and {final_path} to redo the stage's end from its checkpoint."
            )
        ctx.log(f"[5/6] {name}: cached {final_path.parent.name}/{final_path.name}")
        return params, records

    def train():
        return run(
            cfg.train,
            ctx.train_env,
            ctx.env_params,
            ctx.sac,
            seeds=seeds,
            run_dir=ctx.run_dir / name,
            resume=True,
            init_state=init_state,
            progress=ctx.progress,
            devices=ctx.devices,
            compact=ctx.compact,
        )

    state, history = timed(ctx, name, train)
    if history.interrupted:
        raise StageInterrupted(name, ctx.run_dir / name / "checkpoints")
    ctx.log(
        f"[5/6] {name}: {len(history.records)} chunks, "
        f"{history.records[-1]['env_steps'] if history.records else 0:,} skill steps per seed"
    )
    write_json_atomic(history_path, history.records)
    # Written last: with history.json, its presence marks the stage as finished.
    write_params(final_path, state.agent.actor_params, f"{name} actor networks")
    return state.agent.actor_params, history.records
