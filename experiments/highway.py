"""ASAP-RL on the highway, end to end (paper Algorithm 1): ``python -m experiments.highway``.

``experiments.roundabout`` and ``experiments.intersection`` are this command on the lane-graph
scenarios (``main(scenario=...)``): the same stages, presets, flags, outputs and ``--resume``.

Stages: (1) expert demonstrations in control space, (2) skill recovery of every segment,
(3) actor pretraining, (4) critic pretraining with the actor frozen, (5) SAC over skills from
both pretrained networks, (6) held-out evaluation with ``summary.json``, learning curves and a
GIF. Every stage caches its artifact in ``--run-dir``; a rerun with ``--resume`` skips finished
stages and continues an interrupted one (Ctrl-C saves a checkpoint first and exits with 130).

Every setting of ``experiments.presets.PipelineConfig`` is a flag (``--train.batch-size``,
``--sac.actor-lr``, ``--env.bev.size-px``, ``--env-params.idm-accel-max``, ...); ``--preset``
picks the values the others start from (and that ``--help`` shows).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import sys
import time
import traceback
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Annotated

import jax
import tyro

import asap_jax
import envs
import experiments
from asap_jax.files import FileValidationError
from asap_jax.training import distributed
from envs.junction.config import JunctionConfig, scenario_params
from envs.validation import NonFiniteLossError
from experiments.pipeline import (
    RunDirError,
    build_context,
    interruption_message,
    run_pipeline,
)
from experiments.presets import (
    PRESETS,
    EnvParamsOverrides,
    JunctionPipelineConfig,
    PipelineConfig,
    preset,
    resolve,
)
from experiments.summary import SUMMARY_METRICS

# Short and earlier flags, each the same as the flag it names.
FLAG_ALIASES = {
    "--critic-updates": "--critic-pretrain-updates",
    "--pretrain-epochs": "--actor-pretrain.epochs",
    "--entropy-weight": "--actor-pretrain.entropy-weight",
    "--rl-chunks": "--train.num-chunks",
    "--observation": "--env.observation",
    "--bev-size": "--env.bev.size-px",
    "--network": "--sac.architecture",
}


@dataclasses.dataclass(frozen=True)
class HighwayCommand:
    """Run the ASAP-RL pipeline on the highway (paper Algorithm 1).

    Attributes:
        run_dir: output folder.
        resume: continue the run in --run-dir: finished stages are skipped.
        progress: progress bars.
        num_envs: parallel environments of both SAC stages that collect experience (sets
            --critic-train.num-envs and --train.num-envs).
        devices: devices the training stages spread seeds and environments over (default:
            as many devices as split them evenly); not part of the run's settings, so a run
            resumes on another count.
        coordinator_address: host:port of process 0 of a multi-process run
            (`jax.distributed`; every process runs the same command with its --process-id).
        num_processes: processes of a multi-process run.
        process_id: this process's index in a multi-process run.
        config: every setting of the pipeline.
    """

    run_dir: Annotated[
        str | None, tyro.conf.arg(help_behavior_hint="(default: runs/highway-<preset>)")
    ] = None
    resume: bool = False
    progress: bool = True
    num_envs: Annotated[
        int | None, tyro.conf.arg(help_behavior_hint="(default: each stage's own)")
    ] = None
    devices: Annotated[
        int | None, tyro.conf.arg(help_behavior_hint="(default: all that split evenly)")
    ] = None
    coordinator_address: Annotated[
        str | None, tyro.conf.arg(help_behavior_hint="(default: one process)")
    ] = None
    num_processes: int | None = None
    process_id: int | None = None
    config: Annotated[PipelineConfig, tyro.conf.arg(name="")] = dataclasses.field(
        default_factory=PipelineConfig
    )


@dataclasses.dataclass(frozen=True)
class JunctionCommand(HighwayCommand):
    """Run the ASAP-RL pipeline on the roundabout or the intersection (paper Algorithm 1).

    Attributes:
        config: every setting of the pipeline (``env`` is a ``JunctionConfig``).
    """

    run_dir: Annotated[
        str | None, tyro.conf.arg(help_behavior_hint="(default: runs/<scenario>-<preset>)")
    ] = None
    config: Annotated[JunctionPipelineConfig, tyro.conf.arg(name="")] = dataclasses.field(
        default_factory=JunctionPipelineConfig
    )


def default_preset() -> str:
    """``paper`` on an accelerator, ``cpu`` otherwise."""
    return "cpu" if jax.default_backend() == "cpu" else "paper"


def chosen_preset(argv: Sequence[str]) -> str:
    """The preset named by ``--preset`` in ``argv`` (the last one), else ``default_preset()``.

    An unknown name gives the default preset here; the parser then refuses it.
    """
    name = None
    for i, arg in enumerate(argv):
        if arg == "--preset" and i + 1 < len(argv):
            name = argv[i + 1]
        elif arg.startswith("--preset="):
            name = arg.removeprefix("--preset=")
    return name if name in PRESETS else default_preset()


def expand_aliases(argv: Sequence[str]) -> list[str]:
    """``argv`` with the flags of ``FLAG_ALIASES`` replaced by the flags they stand for."""
    out = []
    for arg in argv:
        flag, eq, value = arg.partition("=")
        out.append(FLAG_ALIASES.get(flag, flag) + eq + value)
    return out


def _param_defaults(scenario: str) -> envs.EnvParams:
    """The traced parameters ``scenario``'s environment starts from."""
    if scenario == "highway":
        return envs.EnvParams()
    return scenario_params(JunctionConfig(scenario=scenario), envs.EnvParams())


def _filled(overrides: EnvParamsOverrides, scenario: str = "highway") -> EnvParamsOverrides:
    """Every field set: the scenario's default where ``overrides`` has None."""
    defaults = _param_defaults(scenario)
    return EnvParamsOverrides(
        **{
            f.name: getattr(defaults, f.name) if v is None else v
            for f in dataclasses.fields(overrides)
            for v in [getattr(overrides, f.name)]
        }
    )


def _unfilled(overrides: EnvParamsOverrides, scenario: str = "highway") -> EnvParamsOverrides:
    """None wherever ``overrides`` holds the scenario's default."""
    defaults = _param_defaults(scenario)
    return EnvParamsOverrides(
        **{
            f.name: None if v == getattr(defaults, f.name) else v
            for f in dataclasses.fields(overrides)
            for v in [getattr(overrides, f.name)]
        }
    )


@contextlib.contextmanager
def _setting_errors_raised() -> Iterator[None]:
    """Turn the parser's exit on an invalid setting into the ``ValueError`` that the setting's
    config raised (its message names the field and the value); other parser exits, e.g.
    an unknown flag, print their message and exit as usual."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            yield
    except SystemExit as exit_:
        cause = exit_.__context__
        while cause is not None and not isinstance(cause, ValueError):
            cause = cause.__cause__ or cause.__context__
        if cause is not None and _raised_by_a_config(cause):
            raise cause from None
        # A value the parser itself cannot read (e.g. "abc" for an int): its message names
        # the flag.
        sys.stderr.write(captured.getvalue())
        raise
    sys.stderr.write(captured.getvalue())


def _raised_by_a_config(err: BaseException) -> bool:
    """Whether ``err`` was raised by this project's validation (a config's ``__post_init__``),
    not by the parser converting a string."""
    roots = {Path(m.__file__).resolve().parent for m in (envs, asap_jax, experiments)}
    frames = traceback.extract_tb(err.__traceback__)
    return any(any(r in Path(f.filename).resolve().parents for r in roots) for f in frames)


def parse_args(argv: Sequence[str] | None = None, scenario: str = "highway") -> HighwayCommand:
    """The command line as a ``HighwayCommand`` (a ``JunctionCommand`` for the roundabout and
    the intersection); its defaults are those of ``--preset``.

    Raises:
        SystemExit: ``--help``, or a malformed command line (unknown flag or choice).
        ValueError: an invalid setting, named with its value.
    """
    argv = expand_aliases(sys.argv[1:] if argv is None else argv)
    cfg = preset(chosen_preset(argv), scenario)
    command_type = HighwayCommand if scenario == "highway" else JunctionCommand
    default = command_type(config=cfg.replace(env_params=_filled(cfg.env_params, scenario)))
    with _setting_errors_raised():
        command = tyro.cli(
            command_type,
            default=default,
            args=argv,
            prog=f"python -m experiments.{scenario}",
            description=_description(scenario),
        )
    config = command.config
    if config.scenario != scenario:
        raise ValueError(
            f"--env.scenario must be {scenario!r} for experiments.{scenario}, got "
            f"{config.scenario!r}; run python -m experiments.{config.scenario} instead."
        )
    return dataclasses.replace(
        command, config=config.replace(env_params=_unfilled(config.env_params, scenario))
    )


def _description(scenario: str = "highway") -> str:
    aliases = ", ".join(f"{old} = {new}" for old, new in FLAG_ALIASES.items())
    return (
        f"ASAP-RL on the {scenario}, end to end (paper Algorithm 1): expert demonstrations, skill "
        "recovery, actor and critic pretraining, SAC over skills, held-out evaluation. Every "
        "stage caches its artifact in --run-dir; --resume continues a run. --preset picks the "
        "defaults of every other flag (--help shows those of the preset given). Short flags: "
        + aliases
        + "."
    )


def config_from_args(command: HighwayCommand) -> PipelineConfig:
    """The pipeline configuration of ``command`` (``presets.resolve`` applied).

    Raises:
        ValueError: an invalid resulting setting, named with its value.
    """
    return resolve(command.config, num_envs=command.num_envs)


def print_table(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(
        title=f"ASAP-RL, {summary.get('scenario', 'highway')}, {summary['preset']} preset: "
        f"{summary['num_seeds']} seed(s) x "
        f"{summary['eval_episodes_per_seed']} held-out episodes"
    )
    table.add_column("metric")
    table.add_column("mean", justify="right")
    table.add_column("std", justify="right")
    table.add_column("std. error", justify="right")
    for name in SUMMARY_METRICS:
        m = summary["metrics"][name]
        sem = f"{m['sem']:.3f}" if "sem" in m else "-"  # not in a summary written before it
        table.add_row(name, f"{m['mean']:.3f}", f"{m['std']:.3f}", sem)
    Console().print(table)
    wall = summary["wall_clock_s"]
    print("wall clock per stage (s): " + ", ".join(f"{k} {v:.0f}" for k, v in wall.items()))


def main(argv: list[str] | None = None, scenario: str = "highway") -> int:
    """The command line of ``python -m experiments.<scenario>``; returns the exit status (0
    done, 1 a non-finite loss, 2 a refused setting, file or run directory, 130 interrupted)."""
    try:
        distributed.join_from_argv(sys.argv[1:] if argv is None else argv)
        command = parse_args(argv, scenario)
        cfg = config_from_args(command)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    run_dir = command.run_dir or f"runs/{scenario}-{cfg.preset}"
    start = time.perf_counter()
    print(
        f"asap-jax: {scenario}, {cfg.preset} preset on {jax.default_backend()}, run dir {run_dir}"
    )
    ctx = None
    try:
        # Every start-up check (run dir, settings, memory) comes before config.json is written,
        # so a refused command leaves nothing that blocks the corrected one.
        ctx = build_context(
            cfg,
            run_dir,
            resume=command.resume,
            progress=command.progress,
            devices=command.devices,
        )
    except (RunDirError, ValueError, MemoryError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        print(interruption_message(ctx, err), file=sys.stderr)
        return 130
    try:
        summary = run_pipeline(ctx)
    except KeyboardInterrupt as err:
        print(interruption_message(ctx, err), file=sys.stderr)
        return 130
    except FileValidationError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except NonFiniteLossError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print_table(summary)
    print(f"done in {time.perf_counter() - start:.0f} s; summary in {run_dir}/summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
