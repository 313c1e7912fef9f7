"""The ASAP-RL pipeline (paper Algorithm 1) as cached stages over a run directory.

Stages (``experiments.stages``) and their artifacts in ``run_dir``:

    1 demos      demos.npz            expert demonstrations in control space
    2 recovery   recovered.npz        skill parameters θ of every T-step segment (D_θ)
    3 actor      actor_params/        the actor pretrained on D_θ (+ actor_history.json)
    4 critic     critic/, critic_params/  twin critics fitted with the actor frozen (D'_θ)
    5 asap_rl    asap_rl/             SAC over skills from both pretrained networks
    6 evaluate   summary.json, learning_curves.png, episode_*.gif

A stage whose artifact exists is skipped, so a rerun (or ``--resume``) continues where the run
stopped; the training stages (the RL expert, critic pretraining, ASAP-RL) resume from their own
checkpoints. An artifact is written atomically and only once its stage has finished: a stage
stopped by SIGINT/SIGTERM saves a training checkpoint, writes no artifact and raises
``StageInterrupted``. Every cached file is validated when it is read (format, shapes against
this run's networks and skills, the fingerprint of the configuration that made it) and refused
with its path otherwise (``experiments.artifacts``).

``config.json`` holds the pipeline configuration. It is written only after the configuration,
the environment, the agent and the memory every stage needs (``experiments.memory``) have been
checked, so a command that fails at start-up leaves nothing behind; a run directory holding
only ``config.json`` (no stage wrote anything) is taken over by the next command, and a resume
of a run with work in it under a different configuration is refused with the differences
(``open_run_dir``, which ``experiments.compare`` uses for its output folders too).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from asap_jax import checkpoint as ckpt
from asap_jax.agents.replay import available_memory_bytes
from asap_jax.agents.sac import make_sac
from asap_jax.files import READ_ERRORS, FileValidationError, canonical, config_diff, read_json
from asap_jax.io import to_jsonable, write_json_atomic
from asap_jax.skill_env import SkillEnv
from asap_jax.training.sharding import resolve_devices
from experiments import memory
from experiments.artifacts import stage_finished
from experiments.presets import PipelineConfig
from experiments.stages import (
    Context,
    StageInterrupted,
    double_init,
    stage_actor,
    stage_critic,
    stage_demos,
    stage_recovery,
    stage_rl,
)
from experiments.summary import stage_evaluate

# Also the names ``experiments.evaluate`` takes from here.
__all__ = [
    "Context",
    "RunDir",
    "RunDirError",
    "StageInterrupted",
    "build_context",
    "interruption_message",
    "open_run_dir",
    "run_pipeline",
    "work_in",
]


class RunDirError(RuntimeError):
    """The run directory belongs to another configuration or is unusable."""


# ------------------------------------------------------------------------------ run directory


def work_in(run_dir: Path, spec_name: str = "config.json") -> list[str]:
    """What in ``run_dir`` some stage produced: every file but the spec file ``spec_name`` (and
    temp files), and every folder holding a checkpoint or a file other than the logs a training
    run writes when it starts."""
    if not run_dir.is_dir():
        return []
    work = []
    for entry in sorted(run_dir.iterdir()):
        if entry.name == spec_name or entry.name.endswith(".tmp") or entry.name.startswith("."):
            continue
        if ".orbax-checkpoint-tmp" in entry.name:
            continue  # a save that was killed before it committed
        if entry.is_dir():
            if ckpt.list_checkpoints(entry / "checkpoints") or any(
                p.name not in ("metrics.jsonl", "tb", "checkpoints") for p in entry.iterdir()
            ):
                work.append(entry.name + "/")
        else:
            work.append(entry.name)
    return work


@dataclasses.dataclass(frozen=True)
class RunDir:
    """A run directory that may hold the run described by ``spec`` (see ``open_run_dir``).

    Attributes:
        path: the directory.
        spec_path: the file that describes its run (``config.json``, ``compare.json``).
        spec: the run's settings as they read back from JSON.
        taking_over: ``spec_path`` was left by a command that failed before any stage wrote
            something; ``commit`` replaces it.
    """

    path: Path
    spec_path: Path
    spec: Any
    taking_over: bool

    def commit(self, log: Callable[[str], None] = print) -> None:
        """Create the directory and write the spec file (once every start-up check passed)."""
        if self.taking_over:
            try:
                differs = json.loads(self.spec_path.read_bytes()) != self.spec
            except READ_ERRORS:
                differs = True
            if differs:
                log(
                    f"{self.spec_path}: replaced: it was left by a command that failed before "
                    "its first stage (no stage had written anything)"
                )
        self.path.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.spec_path, self.spec)


def open_run_dir(
    path: str | os.PathLike,
    spec: Any,
    *,
    resume: bool,
    spec_name: str = "config.json",
    dir_option: str = "--run-dir",
) -> RunDir:
    """Check that ``path`` is free for the run described by ``spec``, or holds it.

    A directory without work in it (``work_in``) is free, even if it holds a spec file. One with
    work is refused unless ``resume`` is set and its spec file equals ``spec``. Nothing is
    written: ``RunDir.commit`` writes the spec file.

    Args:
        path: the run directory.
        spec: JSON-able settings of the run (compared as they read back from JSON).
        resume: continue the run in ``path``.
        spec_name: the file in ``path`` that describes its run.
        dir_option: the command-line option that chooses the directory (for messages).

    Raises:
        RunDirError: ``path`` holds another run or a finished one without ``resume`` (with the
            differences and what to delete), or an unreadable spec file.
    """
    path = Path(path)
    spec_path = path / spec_name
    spec = canonical(to_jsonable(spec))
    work = work_in(path, spec_name)
    if not spec_path.exists():
        return RunDir(path, spec_path, spec, taking_over=False)
    if not work:
        return RunDir(path, spec_path, spec, taking_over=True)
    held = ", ".join(work)
    try:
        saved = read_json(spec_path, dict)
    except FileValidationError as err:
        raise RunDirError(
            f"{err} It describes the run in {path} ({held}); delete {path} to start over or "
            f"choose another {dir_option}."
        ) from err
    if not resume:
        raise RunDirError(
            f"{path} already holds a run ({held}); pass --resume to continue it, choose "
            f"another {dir_option}, or delete {path} to start over."
        )
    # A setting added since the run started, left unset, is the run's own behaviour.
    diff = config_diff(saved, spec, where=spec_name, new_unset_ok=True)
    if diff:
        raise RunDirError(
            f"{path} holds a run with a different configuration (differs in: "
            + ", ".join(sorted({d.split(":")[0].split(".")[0] for d in diff}))
            + "):\n  "
            + "\n  ".join(diff)
            + f"\nResume it with the same options, use another {dir_option}, or delete "
            f"{path} (it holds {held}) to start over."
        )
    return RunDir(path, spec_path, spec, taking_over=False)


def build_context(
    config: PipelineConfig,
    run_dir: str | os.PathLike,
    *,
    resume: bool,
    progress: bool = True,
    log: Callable[[str], None] = print,
    check_memory: bool = True,
    available_memory: int | None = None,
    devices: int | None = None,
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
        devices: devices the training stages spread over (None: as many of ``jax.devices()``
            as each stage's seeds and envs split over evenly).

    Raises:
        RunDirError: ``run_dir`` holds another run (with the differences and what to delete).
        ValueError: invalid environment, skill or agent settings.
        MemoryError: some stage does not fit (every stage's need is listed).
    """
    if devices is not None:
        resolve_devices(devices)  # a count this machine cannot give is refused up front
    opened = open_run_dir(run_dir, config, resume=resume)
    run_dir = opened.path
    env, env_params = config.make_env()
    skill_env = SkillEnv(env, skill=config.skill, horizon=config.horizon)
    obs_shape = tuple(env.observation_shape)
    sac = make_sac(config.sac, obs_shape, env.observation_dtype, skill_env.action_size)
    needs = [
        n
        for n in memory.needs_of(config, env, env_params, skill_env.action_size)
        if not stage_finished(run_dir, n.stage)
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
    opened.commit(log)
    timings = {}
    timing_path = run_dir / "timings.json"
    if timing_path.exists():
        try:
            timings = read_json(timing_path, dict)
        except FileValidationError as err:
            log(f"warning: {err} (wall clocks start again from 0)")
    return Context(
        config, run_dir, env, env_params, skill_env, sac, progress, log, timings, devices=devices
    )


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
    if ctx is not None and ctx.stage_kept:
        return (
            f"interrupted during {stage}; {ctx.stage_kept} are kept (and finished stages); "
            "rerun with --resume to continue from them"
        )
    return (
        f"interrupted during {stage}; nothing of this stage was saved (finished stages are "
        "kept); rerun with --resume to continue"
    )


def run_pipeline(ctx: Context) -> dict[str, Any]:
    """Stages 1–6 (Algorithm 1) with caching; returns the summary."""
    demos = stage_demos(ctx)
    data = stage_recovery(ctx, demos)
    actor = stage_actor(ctx, demos, data)
    critic, target = stage_critic(ctx, actor)
    actors, records = stage_rl(ctx, double_init(ctx, actor, critic, target))
    return stage_evaluate(ctx, actors, records)
