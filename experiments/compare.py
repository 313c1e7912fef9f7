"""The paper's experiments: baselines, ablations and the three-stage comparison.

``python -m experiments.compare --suite main|skill_length|priors --budget smoke|cpu|paper``

The suites, their methods and the budgets are in ``experiments.suites``; ``experiments.arena``
trains and evaluates one method; ``experiments.claims`` checks the paper's claims. Every method
writes into ``<out-dir>/<method>/`` (metrics, tensorboard, checkpoints and ``final.json``); the
methods with expert priors share one set of pipeline artifacts in ``<out-dir>/priors/``
(``priors-T<h>/`` for other skill lengths). A rerun with ``--resume`` skips methods whose
``final.json`` exists and resumes interrupted ones from their checkpoints. The suite ends with
``curves.png``, ``results.json`` and ``report.md`` (``experiments.report``).
"""

from __future__ import annotations

import dataclasses
import os
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any

import jax
import tyro

from asap_jax.files import FileValidationError
from asap_jax.io import machine_info, write_json_atomic
from asap_jax.training import FAST_COMPILE, distributed
from asap_jax.training.sharding import resolve_devices
from envs.validation import NonFiniteLossError
from experiments import report
from experiments.arena import (
    Arena,
    latent_dirname,
    priors_dirname,
    read_json_if_exists,
    run_method,
)
from experiments.claims import paper_claims
from experiments.latent_skills import SUMMARY_NAME
from experiments.pipeline import RunDirError, open_run_dir
from experiments.presets import ScenarioName
from experiments.stages import StageInterrupted
from experiments.suites import (
    SUITES,
    Budget,
    BudgetName,
    Method,
    ObservationName,
    SuiteName,
    budget,
    describe_budget,
    method_horizon,
    suite_methods,
    suite_title,
)


def run_suite(
    suite: str,
    b: Budget,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    methods: Sequence[Method] | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    commands: Sequence[str] = (),
    analysis: str | None = None,
    compiler_options: dict[str, Any] | None = None,
    devices: int | None = None,
) -> dict[str, Any] | None:
    """Run every method of ``suite`` (or ``methods``) and write plots, results and report.

    Args:
        suite: suite name (report title and the paper claims checked).
        b: the budget.
        out_dir: output folder.
        resume: continue the comparison in ``out_dir``.
        methods: run these instead of the suite's methods (no paper claims are checked).
        progress: progress bars.
        log: where progress lines go.
        commands: command lines recorded in the report.
        analysis: markdown for the report's "Analysis" section.
        compiler_options: XLA options of the RL stages and evaluators (the smoke budget uses
            ``FAST_COMPILE``: its runs are compile-bound).
        devices: devices every training run spreads its seeds and environments over (None:
            as many local devices as split them evenly).

    Returns:
        The ``results.json`` payload, or None if a method was interrupted.

    Raises:
        RunDirError: ``out_dir`` holds another comparison, or one with work in it and
            ``resume`` is not set.
    """
    out_dir = Path(out_dir)
    chosen = list(methods) if methods is not None else suite_methods(suite)
    spec = {"suite": suite, "budget": b.name, "config": b}
    opened = open_run_dir(
        out_dir, spec, resume=resume, spec_name="compare.json", dir_option="--out-dir"
    )
    opened.commit(log)
    suite_start = time.perf_counter()
    arena = Arena(
        b, out_dir, progress=progress, log=log, compiler_options=compiler_options, devices=devices
    )
    results = {}
    # The load average shows whether other jobs shared the cores (wall clocks then overstate
    # the budget's cost); sampled after each method this session trains.
    loads = []
    for method in chosen:
        trained = not (out_dir / method.name / "final.json").exists()
        payload = run_method(b, method, arena)
        if payload is None:
            log(f"{method.name} interrupted; rerun with --resume to continue.")
            return None
        results[method.name] = payload
        if trained:
            loads.append(os.getloadavg()[0])
        # Each method compiles its own programs and never runs them again: freeing them keeps
        # a long suite's memory at one method's.
        jax.clear_caches()

    shared = {}
    for h in sorted({method_horizon(b, m) for m in chosen if m.uses_priors}):
        timings = read_json_if_exists(out_dir / priors_dirname(b, h) / "timings.json")
        if timings:
            shared[priors_dirname(b, h)] = timings
    for kind in sorted({m.latent for m in chosen if m.latent is not None}):
        summary = read_json_if_exists(out_dir / latent_dirname(kind) / SUMMARY_NAME)
        if summary:
            shared[latent_dirname(kind)] = {"latent_skills": summary["seconds"]}
    ranking = report.rank({m: r["final_per_seed"] for m, r in results.items()})
    report.plot_suite(
        {m: r["records"] for m, r in results.items()},
        out_dir / "curves.png",
        horizon={m: r["horizon"] for m, r in results.items()},
        labels={m: r["label"] for m, r in results.items()},
        eliminated_at=ranking.first_round.eliminated_at,
        title=f"{suite_title(suite, b.pipeline.scenario)}: {b.name} budget, mean ± std over seeds",
    )
    previous = read_json_if_exists(out_dir / "results.json") or {}
    payload = {
        "title": suite_title(suite, b.pipeline.scenario),
        "suite": suite,
        "scenario": b.pipeline.scenario,
        "figure": "curves.png",
        "budget": {
            "name": b.name,
            "num_seeds": b.pipeline.num_seeds,
            "final_eval_episodes": b.pipeline.eval_episodes,
            "sim_steps_per_seed": b.pipeline.train.num_chunks * b.sim_steps_per_chunk,
            "description": describe_budget(b),
        },
        "machine": machine_info(),
        "commands": list(dict.fromkeys([*previous.get("commands", []), *commands])),
        # A resumed suite adds this session's time to the earlier sessions' (methods it skips
        # cost nothing now).
        "suite_wall_clock_s": sum(
            r["wall_clock_s"]["train"] + r["wall_clock_s"]["evaluate"] for r in results.values()
        )
        + sum(sum(t.values()) for t in shared.values()),
        "session_wall_clock_s": time.perf_counter() - suite_start,
        "max_load_average_1min": max(
            [*loads, previous.get("max_load_average_1min") or 0.0], default=None
        )
        or None,
        "shared_wall_clock_s": shared,
        "ranking": [{"rank": r, "method": m} for r, m in ranking.order],
        "eliminated_at": ranking.first_round.eliminated_at,
        "claims": paper_claims(suite, results, ranking) if methods is None else [],
        "methods": {
            m: {k: v for k, v in r.items() if k not in ("records", "train_config")}
            | {"records": [_eval_record(x) for x in r["records"]]}
            for m, r in results.items()
        },
    }
    write_json_atomic(out_dir / "results.json", payload)
    (out_dir / "report.md").write_text(report.render_report(payload, analysis))
    log(f"report: {out_dir / 'report.md'}")
    return payload


def _eval_record(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k in ("chunk", "env_steps") or k.startswith("eval/")}


# ------------------------------------------------------------------------------------ CLI


@dataclasses.dataclass(frozen=True)
class CompareCommand:
    """Run one suite of the paper's experiments and write its curves, results and report.

    Attributes:
        suite: main: PPO, SAC, Constant-SAC, TaEc-RL, SPiRL, ASAP-RL; skill_length: ASAP-RL with
            T = 1, 5, 10, 20; priors: No Prior, BC only, Initiate Actor, KL + Initiate Actor,
            ASAP-RL.
        budget: smoke: about 2 min per suite (tests); cpu: about 20 min per suite on 2 CPU
            cores (vector observation); paper: the paper preset (BEV, paper networks), for a
            GPU.
        scenario: highway, roundabout or intersection (the paper's Fig. 5 columns; its
            ablations, Figs. 7 and 8, ran on the roundabout).
        observation: what every method sees: vector, or bev (the 5-channel BEV with the same
            image networks for all: under cpu the cpu-bev preset's 64 x 64 raster and shared
            patch encoder); default: the budget's own (vector for smoke and cpu, bev for paper).
        out_dir: output folder: one subfolder per method, shared priors, curves.png,
            results.json, report.md.
        resume: continue the comparison in --out-dir: finished methods are skipped,
            interrupted ones resume from their checkpoints, the report is rewritten.
        analysis: markdown file whose text becomes the report's 'Analysis' section.
        progress: progress bars.
        devices: devices each training run spreads its seeds and environments over (default:
            as many devices as split them evenly).
        coordinator_address: host:port of process 0 of a multi-process run
            (`jax.distributed`; every process runs the same command with its --process-id).
        num_processes: processes of a multi-process run.
        process_id: this process's index in a multi-process run.
    """

    suite: SuiteName
    budget: BudgetName
    scenario: ScenarioName = "highway"
    observation: Annotated[
        ObservationName | None, tyro.conf.arg(help_behavior_hint="(default: the budget's own)")
    ] = None
    out_dir: Annotated[
        str | None,
        tyro.conf.arg(
            help_behavior_hint="(default: runs/compare-[<scenario>-]<suite>-<budget>"
            "[-<observation>], no scenario for the highway)"
        ),
    ] = None
    resume: bool = False
    analysis: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: none)")] = None
    progress: bool = True
    devices: Annotated[
        int | None, tyro.conf.arg(help_behavior_hint="(default: all that split evenly)")
    ] = None
    coordinator_address: Annotated[
        str | None, tyro.conf.arg(help_behavior_hint="(default: one process)")
    ] = None
    num_processes: int | None = None
    process_id: int | None = None


def parse_args(argv: Sequence[str] | None = None) -> CompareCommand:
    """The command line as a ``CompareCommand``.

    Raises:
        SystemExit: ``--help``, or a malformed command line (e.g. an unknown suite).
    """
    suites = "; ".join(f"{s}: {', '.join(m)}" for s, m in SUITES.items())
    return tyro.cli(
        CompareCommand,
        args=sys.argv[1:] if argv is None else list(argv),
        prog="python -m experiments.compare",
        description="The paper's experiments: baselines, ablations and the three-stage "
        f"comparison. Suites: {suites}.",
    )


def main(argv: list[str] | None = None) -> int:
    try:
        distributed.join_from_argv(sys.argv[1:] if argv is None else argv)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    args = parse_args(argv)
    suffix = "" if args.observation is None else f"-{args.observation}"
    where = "" if args.scenario == "highway" else f"{args.scenario}-"
    out_dir = Path(args.out_dir or f"runs/compare-{where}{args.suite}-{args.budget}{suffix}")
    analysis = None
    if args.analysis is not None:
        try:
            analysis = Path(args.analysis).read_text()
        except OSError as err:
            print(f"error: cannot read --analysis: {err}", file=sys.stderr)
            return 2
    command = "python -m experiments.compare " + shlex.join(sys.argv[1:] if argv is None else argv)
    b = budget(args.budget, args.observation, args.scenario)
    if args.devices is not None:
        try:
            resolve_devices(args.devices)
        except ValueError as err:
            print(f"error: --devices: {err}", file=sys.stderr)
            return 2
    print(
        f"asap-jax compare: {args.scenario}, suite {args.suite}, budget {args.budget}, "
        "observation "
        f"{b.pipeline.env.observation} on "
        f"{jax.default_backend()}, out dir {out_dir}"
    )
    try:
        payload = run_suite(
            args.suite,
            b,
            out_dir,
            resume=args.resume,
            progress=args.progress,
            commands=[command],
            analysis=analysis,
            compiler_options=FAST_COMPILE if args.budget == "smoke" else None,
            devices=args.devices,
        )
    except (RunDirError, FileValidationError, MemoryError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except NonFiniteLossError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as err:
        # A prior stage (e.g. critic pretraining) stopped: its checkpoint is saved, its
        # artifact not written.
        if isinstance(err, StageInterrupted):
            print(err, file=sys.stderr)
        else:
            print(
                "interrupted; finished methods and stages are kept; rerun with --resume to "
                "continue",
                file=sys.stderr,
            )
        return 130
    if payload is None:
        return 130
    print(
        "ranking: "
        + ", ".join(
            f"{r['rank']}. {payload['methods'][r['method']]['label']}" for r in payload["ranking"]
        )
    )
    print(f"suite wall clock {payload['suite_wall_clock_s']:.0f} s; report in {out_dir}/report.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
