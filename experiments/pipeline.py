"""The ASAP-RL pipeline (paper Algorithm 1) as cached stages over a run directory.

Stages and their artifacts in ``run_dir``:

    1 demos      demos.npz            expert demonstrations in control space
    2 recovery   recovered.npz        skill parameters θ of every T-step segment (D_θ)
    3 actor      actor.msgpack        the actor pretrained on D_θ (+ actor_history.json)
    4 critic     critic/, critic.msgpack  twin critics fitted with the actor frozen (D'_θ)
    5 asap_rl    asap_rl/             SAC over skills from both pretrained networks
    6 evaluate   summary.json, learning_curves.png, episode_*.gif

A stage whose artifact exists is skipped, so a rerun (or ``--resume``) continues where the run
stopped; the training stages (the RL expert, critic pretraining, ASAP-RL) resume from their own
checkpoints. An artifact is written atomically and only once its stage has finished: a stage
stopped by SIGINT/SIGTERM saves a training checkpoint, writes no artifact and raises
``StageInterrupted``. Every cached file is validated when it is read (format, shapes against
this run's networks and skills, the fingerprint of the configuration that made it) and refused
with its path otherwise.

``config.json`` holds the pipeline configuration. It is written only after the configuration,
the environment, the agent and the memory every stage needs (``experiments.memory``) have been
checked, so a command that fails at start-up leaves nothing behind; a run directory holding
only ``config.json`` (no stage wrote anything) is taken over by the next command, and a resume
of a run with work in it under a different configuration is refused with the differences.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

import envs
from asap_jax import checkpoint as ckpt
from asap_jax import demos as demos_lib
from asap_jax import skills
from asap_jax.agents.replay import available_memory_bytes
from asap_jax.agents.sac import SAC, make_sac
from asap_jax.files import (
    READ_ERRORS,
    FileValidationError,
    canonical,
    check_fingerprint,
    config_diff,
    fingerprint,
    load_params,
    read_json,
)
from asap_jax.priors import pretrain_actor
from asap_jax.skill_env import SkillEnv
from asap_jax.train import TrainConfig, run
from experiments import memory
from experiments.presets import PipelineConfig
from experiments.report import METRIC_TITLES, METRICS

RECOVERED_FORMAT_VERSION = 1


class RunDirError(RuntimeError):
    """The run directory belongs to another configuration or is unusable."""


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


def to_jsonable(value: Any) -> Any:
    """Dataclasses, tuples and NumPy scalars to plain JSON values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_bytes(path: Path, data: bytes) -> None:
    """Write bytes atomically (temp file, fsync, rename): a crash leaves the old file or none,
    never a truncated one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json(path: Path, payload: Any) -> None:
    """Write JSON atomically (temp file, fsync, rename)."""
    write_bytes(path, json.dumps(to_jsonable(payload), indent=2).encode())


def read_params(path: Path, template: Any, what: str = "network") -> Any:
    """Network parameters saved by ``write_bytes(flax.serialization.to_bytes(...))``, checked
    against ``template`` (tree structure, every leaf's shape and dtype).

    Raises:
        FileValidationError: naming the file and the first mismatching leaf (e.g. a network of
            another width), or saying that it is truncated or not a network file.
    """
    return load_params(path, template, what=what)


def demos_sections(cfg: PipelineConfig) -> dict[str, Any]:
    """The settings ``demos.npz`` depends on (stored as its fingerprint)."""
    sections: dict[str, Any] = {
        "env": cfg.env,
        "seed": cfg.seed,
        "horizon": cfg.horizon,
        "expert": cfg.expert,
        "demo_episodes": cfg.demo_episodes,
        "demo_max_steps": cfg.demo_max_steps,
        "demo_successful_only": cfg.demo_successful_only,
    }
    if cfg.expert == "rule":
        sections["rule_expert"] = cfg.rule_expert
    else:
        sections.update(expert_train=cfg.expert_train or cfg.train, sac=cfg.sac, skill=cfg.skill)
    return canonical(to_jsonable(sections))


def recovery_sections(cfg: PipelineConfig, action_size: int) -> dict[str, Any]:
    """The settings ``recovered.npz`` depends on (stored as its fingerprint)."""
    return canonical(
        to_jsonable(
            {
                "demos": demos_sections(cfg),
                "skill": cfg.skill,
                "action_size": action_size,
                "recovery": cfg.recovery,
                "recovery_batch": cfg.recovery_batch,
            }
        )
    )


def write_recovered(path: Path, data: dict[str, np.ndarray], sections: dict[str, Any]) -> None:
    """``recovered.npz`` atomically, with its format version and configuration fingerprint."""
    meta = {
        "format_version": RECOVERED_FORMAT_VERSION,
        "fingerprint": fingerprint(sections),
        "config": sections,
    }
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **data, meta=np.asarray(json.dumps(meta)))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_recovered(
    path: Path,
    sections: dict[str, Any],
    *,
    action_size: int,
    skill: str,
    demos: demos_lib.Demonstrations,
) -> dict[str, np.ndarray]:
    """``recovered.npz``, validated against this run: arrays and shapes (``action_size``
    parameters per segment, segments inside ``demos``), format version and fingerprint.

    Raises:
        FileValidationError: naming the file, what is wrong and what to delete.
    """
    redo = "recover the skills again"
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except READ_ERRORS as err:
        raise FileValidationError(
            f"{path} is not a readable recovery file ({type(err).__name__}: {err}); it is "
            f"truncated or corrupt: delete it to {redo}."
        ) from err
    missing = [k for k in ("episode", "index", "action", "error") if k not in data]
    if missing:
        raise FileValidationError(
            f"{path} lacks the arrays {', '.join(missing)}: it is not a recovery file; delete "
            f"it to {redo}."
        )
    action = data["action"]
    m = len(data["episode"])
    if action.ndim != 2 or action.dtype.kind != "f" or action.shape[0] != m:
        raise FileValidationError(
            f"{path}: action is {action.dtype}{list(action.shape)}, expected float ({m}, "
            f"{action_size}); delete it to {redo}."
        )
    if action.shape[1] != action_size:
        raise FileValidationError(
            f"{path} holds {action.shape[1]}-parameter skills, but this run's {skill!r} skills "
            f"have {action_size} parameters: it was made by another configuration. Delete it "
            f"to {redo}."
        )
    for name in ("index", "error"):
        if data[name].shape != (m,):
            raise FileValidationError(
                f"{path}: {name} has shape {data[name].shape}, expected ({m},); delete it to "
                f"{redo}."
            )
    num_scenes = jax.tree_util.tree_leaves(demos.scenes)[0].shape[1]
    if m and (
        data["episode"].min() < 0
        or data["episode"].max() >= demos.num_episodes
        or data["index"].min() < 0
        or data["index"].max() >= num_scenes
    ):
        raise FileValidationError(
            f"{path} refers to segments outside this run's demonstrations ({demos.num_episodes} "
            f"episodes of {num_scenes} skills): it belongs to other demonstrations. Delete it "
            f"to {redo}."
        )
    if "meta" not in data:
        raise FileValidationError(
            f"{path} was written by an older version of asap-jax (no format version or "
            f"configuration fingerprint); delete it to {redo}."
        )
    try:
        meta = json.loads(str(data.pop("meta")))
    except (ValueError, TypeError) as err:
        raise FileValidationError(f"{path} has unreadable metadata ({err}); delete it.") from err
    if not isinstance(meta, dict) or meta.get("format_version") != RECOVERED_FORMAT_VERSION:
        version = meta.get("format_version") if isinstance(meta, dict) else None
        raise FileValidationError(
            f"{path} has format version {version!r}; this asap-jax reads version "
            f"{RECOVERED_FORMAT_VERSION}. Delete it to {redo}."
        )
    check_fingerprint(path, meta, sections, redo=redo)
    return data


def _stage_work(run_dir: Path) -> list[str]:
    """What in ``run_dir`` some stage produced: every file but ``config.json`` (and temp
    files), and every folder holding a checkpoint or a file other than the logs a training run
    writes when it starts."""
    if not run_dir.is_dir():
        return []
    work = []
    for entry in sorted(run_dir.iterdir()):
        if entry.name == "config.json" or entry.name.endswith(".tmp"):
            continue
        if entry.is_dir():
            if ckpt.list_checkpoints(entry / "checkpoints") or any(
                p.name not in ("metrics.jsonl", "tb", "checkpoints") for p in entry.iterdir()
            ):
                work.append(entry.name + "/")
        else:
            work.append(entry.name)
    return work


def _unfinished_chunks(ckpt_dir: Path, num_chunks: int) -> int | None:
    """Chunks of the newest checkpoint in ``ckpt_dir`` if fewer than ``num_chunks``, else None
    (no checkpoint, or a finished run)."""
    latest = ckpt.latest_checkpoint(ckpt_dir)
    if latest is None:
        return None
    done = int(latest.name.removeprefix("chunk_"))
    return done if done < num_chunks else None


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
    unfinished = None if ckpt_dir is None else _unfinished_chunks(ckpt_dir, num_chunks)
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

    @functools.cached_property
    def train_env(self) -> Any:
        """The auto-resetting skill-space environment the trainers use (one object, so that
        ``asap_jax.train.run`` reuses its compiled programs across calls)."""
        return envs.AutoResetWrapper(self.skill_env)


def build_context(
    config: PipelineConfig,
    run_dir: str | os.PathLike,
    *,
    resume: bool,
    progress: bool = True,
    log: Callable[[str], None] = print,
    check_memory: bool = True,
    available_memory: int | None = None,
) -> Context:
    """Create (or reopen with ``resume``) the run directory and build env and agent.

    Everything that can fail at start-up is checked before ``config.json`` is written: the run
    directory, the environment, skill and agent settings, and the memory every stage still to
    run needs (one line per stage is logged). A directory holding only ``config.json`` (a
    command that failed before its first stage) is taken over.

    Args:
        config: the pipeline configuration.
        run_dir: the run directory.
        resume: continue the run in ``run_dir``.
        progress: progress bars in the training stages.
        log: where messages go.
        check_memory: refuse a run whose stages do not fit in memory.
        available_memory: free bytes to check against (default: measured).

    Raises:
        RunDirError: ``run_dir`` holds another run (with the differences and what to delete).
        ValueError: invalid environment, skill or agent settings.
        MemoryError: some stage does not fit (every stage's need is listed).
    """
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    config_json = canonical(to_jsonable(config))
    work = _stage_work(run_dir)
    taking_over = False
    if config_path.exists():
        if not work:
            taking_over = True  # a command that failed before its first stage left it
        else:
            try:
                saved = read_json(config_path, dict)
            except FileValidationError as err:
                raise RunDirError(
                    f"{err} It describes the run in {run_dir} ({', '.join(work)}); delete "
                    f"{run_dir} to start over or choose another --run-dir."
                ) from err
            if not resume:
                raise RunDirError(
                    f"{run_dir} already holds a run ({', '.join(work)}); pass --resume to "
                    f"continue it, choose another --run-dir, or delete {run_dir} to start over."
                )
            if saved != config_json:
                diff = config_diff(saved, config_json, where="config.json")
                raise RunDirError(
                    f"{run_dir} holds a run with a different configuration (differs in: "
                    + ", ".join(sorted({d.split(":")[0].split(".")[0] for d in diff}))
                    + "):\n  "
                    + "\n  ".join(diff)
                    + f"\nResume it with the same options, use another --run-dir, or delete "
                    f"{run_dir} (it holds {', '.join(work)}) to start over."
                )
    env, env_params = envs.make("highway", **config.env)
    skill_env = SkillEnv(env, skill=config.skill, horizon=config.horizon)
    obs_shape = tuple(env.observation_shape)
    sac = make_sac(config.sac, obs_shape, env.observation_dtype, skill_env.action_size)
    needs = [
        n
        for n in memory.needs_of(config, env, env_params, skill_env.action_size)
        if not _stage_finished(run_dir, n.stage)
    ]
    if needs:
        if available_memory is None:
            available, where = available_memory_bytes()
        else:
            available, where = available_memory, "memory (as given)"
        for line in memory.describe(needs, available, where):
            log(line)
        if check_memory:
            memory.check_needs(needs, available=available, where=where)
    if taking_over:
        saved_text = config_path.read_bytes()
        try:
            differs = json.loads(saved_text) != config_json
        except READ_ERRORS:
            differs = True
        if differs:
            log(
                f"{config_path}: replaced: it was left by a command that failed before its "
                "first stage (no stage had written anything)"
            )
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(config_path, config_json)
    timings = {}
    timing_path = run_dir / "timings.json"
    if timing_path.exists():
        try:
            timings = read_json(timing_path, dict)
        except FileValidationError as err:
            log(f"warning: {err} (wall clocks start again from 0)")
    return Context(config, run_dir, env, env_params, skill_env, sac, progress, log, timings)


def _stage_finished(run_dir: Path, stage: str) -> bool:
    """Whether ``stage``'s artifact is in ``run_dir`` (it will be read, not recomputed)."""
    artifacts = {
        "expert_rl": ("demos.npz",),
        "demos": ("demos.npz",),
        "recovery": ("recovered.npz",),
        "actor": ("actor.msgpack",),
        "critic": ("critic.msgpack",),
        "asap_rl": ("asap_rl/final.msgpack", "asap_rl/history.json"),
        "evaluate": ("summary.json",),
    }[stage]
    return all((run_dir / a).is_file() for a in artifacts)


def interruption_message(ctx: Context | None, err: KeyboardInterrupt) -> str:
    """One line for a stopped pipeline: the stage, where its checkpoint is, how to go on."""
    if isinstance(err, StageInterrupted):
        return str(err)
    stage = ctx.stage if ctx is not None else "start-up"
    if ctx is not None and ctx.stage_dir is not None:
        latest = ckpt.latest_checkpoint(ctx.stage_dir / "checkpoints")
        if latest is not None:
            return (
                f"interrupted during {stage}; its newest checkpoint is {latest}; rerun with "
                "--resume to continue"
            )
    return (
        f"interrupted during {stage}; nothing of this stage was saved (finished stages are "
        "kept); rerun with --resume to continue"
    )


def _timed(ctx: Context, stage: str, fn: Callable[[], Any]) -> Any:
    start = time.perf_counter()
    out = fn()
    ctx.timings[stage] = ctx.timings.get(stage, 0.0) + time.perf_counter() - start
    write_json(ctx.run_dir / "timings.json", ctx.timings)
    return out


def policy(sac: SAC, actor_params: Any, deterministic: bool) -> Callable:
    """``(obs (B, ...), key) -> actions (B, k)`` of an actor."""
    return lambda obs, key: sac.act(actor_params, obs, key, deterministic)


def fresh_actor(ctx: Context, seed_offset: int) -> Any:
    return ctx.sac.init(jax.random.PRNGKey(ctx.config.seed + seed_offset)).actor_params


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
    ctx.stage, ctx.stage_dir = "demonstrations", None
    if cfg.expert == "rl":
        ctx.stage, ctx.stage_dir = "RL expert training", expert_dir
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
        )
        if history.interrupted:
            raise StageInterrupted("RL expert training", expert_dir / "checkpoints")
        ctx.stage, ctx.stage_dir = "demonstrations (RL expert roll-outs)", None
        return demos_lib.collect_skill_agent(
            ctx.skill_env,
            ctx.env_params,
            key,
            policy(ctx.sac, state.agent.actor_params, True),
            num_episodes=cfg.demo_episodes,
            max_decisions=-(-cfg.demo_max_steps // cfg.horizon),
        )

    demos = _timed(ctx, "demos", collect)
    demos.metadata.update(env=to_jsonable(cfg.env), seed=cfg.seed + 1)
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
    ctx.stage, ctx.stage_dir = "recovery", None
    action_size = ctx.skill_env.action_size
    sections = recovery_sections(cfg, action_size)
    if path.exists():
        data = read_recovered(path, sections, action_size=action_size, skill=cfg.skill, demos=demos)
        ctx.log(f"[2/6] recovery: cached {path.name} ({len(data['action'])} segments)")
        return data

    def recover_all():
        seg = demos_lib.segments(demos)
        if len(seg["episode"]) == 0:
            raise RuntimeError("the demonstrations hold no complete skill segment.")
        world = seg["world"]
        origin = world[:, 0]
        local = jax.vmap(skills.to_ego)(world[:, 1:, :4], origin[:, :2], origin[:, 2])
        v0, a0 = origin[:, 3], origin[:, 4]
        actions, errors = [], []
        key = jax.random.PRNGKey(cfg.seed + 2)
        for start in range(0, len(v0), cfg.recovery_batch):
            sl = slice(start, start + cfg.recovery_batch)
            n = len(v0[sl])
            pad = cfg.recovery_batch - n  # one compiled shape for every batch
            padf = lambda x, pad=pad: np.concatenate([x, np.repeat(x[-1:], pad, 0)])
            key, k = jax.random.split(key)
            if cfg.skill == "paper":
                space = ctx.skill_env.space
                res = skills.recover(
                    space,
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
                params, _ = skills.recover_reference(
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

    data = _timed(ctx, "recovery", recover_all)
    err = data["error"]
    stats = {
        "segments": len(err),
        "error_mean_m": float(err.mean()),
        "error_median_m": float(np.median(err)),
        "error_p95_m": float(np.percentile(err, 95)),
        "seconds": ctx.timings["recovery"],
    }
    write_json(ctx.run_dir / "recovery_stats.json", stats)
    ctx.log(
        f"[2/6] recovery: {len(err)} segments in {stats['seconds']:.1f} s, position error "
        f"mean {stats['error_mean_m']:.3f} m, median {stats['error_median_m']:.3f} m, "
        f"p95 {stats['error_p95_m']:.3f} m"
    )
    write_recovered(path, data, sections)
    return data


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
    """Stage 3: pretrain the actor on D_θ (paper Eq. 2)."""
    path = ctx.run_dir / "actor.msgpack"
    ctx.stage, ctx.stage_dir = "actor pretraining", None
    template = fresh_actor(ctx, 3)
    if path.exists():
        params = read_params(path, template, "actor network")
        ctx.log(f"[3/6] actor pretraining: cached {path.name}")
        return params

    def train():
        obs = demo_observations(ctx, demos, data)
        return pretrain_actor(
            ctx.sac,
            template,
            obs,
            data["action"],
            jax.random.PRNGKey(ctx.config.seed + 3),
            ctx.config.actor_pretrain,
        )

    params, history = _timed(ctx, "actor_pretrain", train)
    write_json(ctx.run_dir / "actor_history.json", history)
    ctx.log(
        f"[3/6] actor pretraining: held-out NLL {history[0]['val_nll']:.3f} -> "
        f"{min(h['val_nll'] for h in history):.3f} over {len(history) - 1} epochs"
    )
    write_bytes(path, flax.serialization.to_bytes(params))
    return params


def stage_critic(ctx: Context, actor_params: Any) -> tuple[Any, Any]:
    """Stage 4: fit the twin critics by SAC policy evaluation with the pretrained actor frozen.

    The frozen actor collects D'_θ in the environment; only the critics (and their targets)
    learn, for ``critic_pretrain_updates`` updates (the original: 4000).

    Raises:
        StageInterrupted: training was stopped; its checkpoint is in ``critic/checkpoints``
            and ``critic.msgpack`` is not written.
    """
    path = ctx.run_dir / "critic.msgpack"
    cfg = ctx.config
    stage_dir = ctx.run_dir / "critic"
    ctx.stage, ctx.stage_dir = "critic pretraining", stage_dir
    fresh = ctx.sac.init(jax.random.PRNGKey(cfg.seed + 4))
    template = {"critic": fresh.critic_params, "target": fresh.target_critic_params}
    train_cfg = _train_config(cfg.critic_train, cfg.critic_pretrain_updates)
    ckpts = stage_dir / "checkpoints"
    if _cached_result(ctx, path, ckpts, train_cfg.num_chunks, "[4/6] critic pretraining"):
        saved = read_params(path, template, "critic networks")
        ctx.log(f"[4/6] critic pretraining: cached {path.name}")
        return saved["critic"], saved["target"]
    frozen_cfg = dataclasses.replace(cfg.sac, freeze_actor_updates=cfg.critic_pretrain_updates)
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
        )

    state, history = _timed(ctx, "critic_pretrain", train)
    if history.interrupted:
        raise StageInterrupted("critic pretraining", stage_dir / "checkpoints")
    losses = [r.get("train/critic_loss") for r in history.records]
    losses = [x for x in losses if x is not None]
    if losses:
        ctx.log(f"[4/6] critic pretraining: TD loss {losses[0]:.3f} -> {losses[-1]:.3f}")
    params = {"critic": state.agent.critic_params, "target": state.agent.target_critic_params}
    write_json(ctx.run_dir / "critic_history.json", history.records)
    # Written last: its presence marks the stage as finished.
    write_bytes(path, flax.serialization.to_bytes(params))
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
        per-chunk records. A finished stage is cached in ``<name>/final.msgpack`` and
        ``<name>/history.json``; an interrupted one resumes from its checkpoints.

    Raises:
        StageInterrupted: training was stopped; its checkpoint is in ``<name>/checkpoints``.
    """
    cfg = ctx.config
    seeds = [cfg.seed + 100 + i for i in range(cfg.num_seeds)]
    final_path = ctx.run_dir / name / "final.msgpack"
    history_path = ctx.run_dir / name / "history.json"
    template = jax.vmap(lambda k: ctx.sac.init(k).actor_params)(
        jax.random.split(jax.random.PRNGKey(0), cfg.num_seeds)
    )
    ctx.stage, ctx.stage_dir = name, ctx.run_dir / name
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
        )

    state, history = _timed(ctx, name, train)
    if history.interrupted:
        raise StageInterrupted(name, ctx.run_dir / name / "checkpoints")
    ctx.log(
        f"[5/6] {name}: {len(history.records)} chunks, "
        f"{history.records[-1]['env_steps'] if history.records else 0:,} skill steps per seed"
    )
    write_json(history_path, history.records)
    # Written last: with history.json, its presence marks the stage as finished.
    write_bytes(final_path, flax.serialization.to_bytes(state.agent.actor_params))
    return state.agent.actor_params, history.records


# ---------------------------------------------------------------------------------- evaluation


def evaluate_episodes(
    skill_env: SkillEnv,
    env_params: Any,
    act: Callable,
    actor_params: Any,
    key: jax.Array,
    num_episodes: int,
    max_decisions: int,
) -> dict[str, np.ndarray]:
    """Per-episode results of ``num_episodes`` fresh episodes of the deterministic policy.

    One jitted scan over vmapped episodes; the actor parameters are traced, so every seed and
    every checkpoint of one agent reuses one compiled program. Episodes that have not ended
    after ``max_decisions`` skills count as they stand.

    Args:
        skill_env, env_params: the skill-space environment (not auto-resetting).
        act: ``act(actor_params, obs, key, deterministic) -> actions`` (e.g. ``sac.act``).
        actor_params: the actor's parameters.
        key: PRNG key of the episodes.
        num_episodes, max_decisions: static sizes.

    Returns:
        Host arrays (num_episodes,): ``return``, every env metric, and ``decisions``.
    """
    return jax.device_get(
        _evaluate(skill_env, env_params, act, actor_params, key, num_episodes, max_decisions)
    )


def _evaluate(skill_env, env_params, act, actor_params, key, num_episodes, max_decisions):
    reset_key, run_key = jax.random.split(key)
    obs, state = jax.vmap(skill_env.reset, in_axes=(0, None))(
        jax.random.split(reset_key, num_episodes), env_params
    )

    def body(carry, k):
        obs, state, total, count = carry
        act_key, step_key = jax.random.split(k)
        active = ~state.done
        actions = act(actor_params, obs, act_key, True)
        obs, state, reward, *_ = jax.vmap(skill_env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(step_key, num_episodes), state, actions, env_params
        )
        return (obs, state, total + reward, count + active), None

    zeros = jnp.zeros((num_episodes,))
    (_, state, total, count), _ = jax.lax.scan(
        body, (obs, state, zeros, zeros), jax.random.split(run_key, max_decisions)
    )
    out = {"return": total, "decisions": count}
    out.update(jax.vmap(skill_env.env.metrics)(state))
    return out


_evaluate = jax.jit(_evaluate, static_argnums=(0, 2, 5, 6))


def record_episode(
    skill_env: SkillEnv, env_params: Any, policy_fn: Callable, key: jax.Array, max_decisions: int
) -> list[np.ndarray]:
    """RGB frames of one episode, one per skill, with the planned skill drawn (paper Fig. 6)."""
    from envs.render import render_rgb

    @jax.jit
    def rollout(key):
        reset_key, run_key = jax.random.split(key)
        obs, state = skill_env.reset(reset_key, env_params)

        def body(carry, k):
            obs, state = carry
            act_key, step_key = jax.random.split(k)
            action = policy_fn(obs[None], act_key)[0]
            plan, _ = skill_env.plan(state, action)
            nxt_obs, nxt, *_ = skill_env.step(step_key, state, action, env_params)
            return (nxt_obs, nxt), (state, plan)

        _, (states, plans) = jax.lax.scan(
            body, (obs, state), jax.random.split(run_key, max_decisions)
        )
        return states, plans

    states, plans = rollout(key)
    draw = jax.jit(lambda s, p: render_rgb(skill_env.config, s, trajectory=p))
    frames = []
    done = np.asarray(states.done)
    for i in range(max_decisions):
        scene = jax.tree_util.tree_map(lambda x, i=i: x[i], states)
        frames.append(np.asarray(draw(scene, plans[i])))
        if done[i]:
            break
    return frames


def stage_evaluate(
    ctx: Context, actor_params: Any, records: list[dict] | None, name: str = "asap_rl"
) -> dict:
    """Stage 6: held-out evaluation, summary.json, learning curves and a GIF (cached)."""
    cfg = ctx.config
    summary_path = ctx.run_dir / "summary.json"
    ctx.stage, ctx.stage_dir = "evaluation", None
    config_fp = fingerprint(to_jsonable(cfg))
    if summary_path.exists():
        summary = read_json(summary_path, dict)
        if "metrics" not in summary:
            raise FileValidationError(
                f"{summary_path} holds no metrics: it is not a summary of this pipeline; "
                "delete it to evaluate again."
            )
        if summary.get("config_fingerprint") != config_fp:
            older = "config_fingerprint" not in summary
            raise FileValidationError(
                f"{summary_path} was "
                + ("written by an older version of asap-jax" if older else "made by another run")
                + f" (configuration fingerprint {summary.get('config_fingerprint')!r}, this run "
                f"{config_fp!r}); delete it to evaluate again."
            )
        ctx.log("[6/6] evaluation: cached summary.json")
        return summary
    per_seed = []
    key = jax.random.PRNGKey(cfg.seed + 10_000)  # seeds no training stage uses

    def evaluate_all():
        for s in range(cfg.num_seeds):
            params = jax.tree_util.tree_map(lambda x, s=s: x[s], actor_params)
            per_seed.append(
                evaluate_episodes(
                    ctx.skill_env,
                    ctx.env_params,
                    ctx.sac.act,
                    params,
                    jax.random.fold_in(key, s),
                    cfg.eval_episodes,
                    cfg.eval_max_decisions,
                )
            )

    _timed(ctx, "evaluate", evaluate_all)
    summary = summarise(per_seed)
    summary.update(
        preset=cfg.preset,
        method=name,
        config_fingerprint=config_fp,
        eval_episodes_per_seed=cfg.eval_episodes,
        num_seeds=cfg.num_seeds,
        wall_clock_s={**ctx.timings, "total": sum(ctx.timings.values())},
    )
    for extra in ("recovery_stats.json",):
        p = ctx.run_dir / extra
        if p.exists():
            summary[extra.removesuffix(".json")] = read_json(p, dict)
    if records:
        plot_learning_curves(
            {name: records}, ctx.run_dir / "learning_curves.png", horizon=cfg.horizon
        )
    for g in range(cfg.gif_episodes):
        params = jax.tree_util.tree_map(lambda x: x[0], actor_params)
        frames = record_episode(
            ctx.skill_env,
            ctx.env_params,
            policy(ctx.sac, params, True),
            jax.random.fold_in(key, 1000 + g),
            cfg.eval_max_decisions,
        )
        from envs.render import write_episode_gif

        write_episode_gif(frames, ctx.run_dir / f"episode_{g}.gif", fps=4)
    # Written last: its presence marks the whole pipeline as finished.
    write_json(summary_path, summary)
    return summary


SUMMARY_NAMES = {
    "return": "episode_reward",
    "success": "success_rate",
    "road_completion": "road_completion",
    "collision": "collision_rate",
    "passed_cars": "passed_cars_per_episode",
    "timeout": "timeout_rate",
    "mean_speed": "mean_speed_mps",
}


def summarise(per_seed: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """Mean and std over all evaluation episodes of all seeds, plus per-seed means."""
    out: dict[str, Any] = {"metrics": {}, "per_seed": []}
    for key, name in SUMMARY_NAMES.items():
        values = np.concatenate([np.asarray(r[key], np.float64) for r in per_seed])
        seed_means = [float(np.mean(r[key])) for r in per_seed]
        out["metrics"][name] = {
            "mean": float(values.mean()),
            "std": float(values.std()),
            "std_over_seeds": float(np.std(seed_means)),
        }
    for r in per_seed:
        out["per_seed"].append({name: float(np.mean(r[k])) for k, name in SUMMARY_NAMES.items()})
    return out


def plot_learning_curves(
    runs: dict[str, list[dict[str, Any]]],
    path: Path,
    *,
    horizon: int = 1,
    title: str | None = None,
) -> None:
    """Eval metrics against simulation steps, mean ± std over seeds (paper Figs. 5, 7, 8).

    Args:
        runs: method name → history records (``asap_jax.train.History.records``).
        path: PNG to write.
        horizon: simulation steps per decision of each run (a dict per method, or one int).
        title: figure title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(4.2 * len(METRICS), 3.4))
    for name, records in runs.items():
        h = horizon[name] if isinstance(horizon, dict) else horizon
        rows = [r for r in records if r.get("eval/return_mean") is not None]
        if not rows:
            continue
        steps = np.asarray([r["env_steps"] for r in rows], np.float64) * h
        for ax, metric in zip(axes, METRICS, strict=True):
            key = "eval/return_mean" if metric == "return" else f"eval/{metric}"
            vals = np.asarray([np.atleast_1d(np.asarray(r.get(key), np.float64)) for r in rows])
            mean, std = np.nanmean(vals, axis=1), np.nanstd(vals, axis=1)
            (line,) = ax.plot(steps, mean, label=name)
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    for ax, metric in zip(axes, METRICS, strict=True):
        ax.set_title(METRIC_TITLES[metric])
        ax.set_xlabel("simulation steps (per seed)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def run_pipeline(ctx: Context) -> dict[str, Any]:
    """Stages 1–6 (Algorithm 1) with caching; returns the summary."""
    demos = stage_demos(ctx)
    data = stage_recovery(ctx, demos)
    actor = stage_actor(ctx, demos, data)
    critic, target = stage_critic(ctx, actor)
    actors, records = stage_rl(ctx, double_init(ctx, actor, critic, target))
    return stage_evaluate(ctx, actors, records)
