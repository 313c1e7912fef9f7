"""The host side of training: compile once, then loop over chunks with logging, evaluation,
checkpoints, SIGINT/SIGTERM handling and exact resume.

`compile_run` builds the jitted programs of one (config, env, agent) combination and returns
them as `Programs`; `run` takes them (or builds them) and drives the chunks. A caller that runs
the same combination again (a resumed run, several seeds or stages of one experiment) keeps its
`Programs` and pays the compile time once.

``devices`` spreads the state over a device mesh (`asap_jax.training.sharding`: seeds first,
then each seed's environments); the results are those of one device. Under `jax.distributed`
the mesh spans every process's devices, every process runs the same loop, metrics are gathered
to each process and files are written by process 0.
"""

from __future__ import annotations

import dataclasses
import functools
import signal
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap_jax import acting
from asap_jax import checkpoint as ckpt
from asap_jax.io import to_jsonable
from asap_jax.metrics_log import MetricsLogger, ProgressBar
from asap_jax.training.history import History, check_chunk_metrics, to_host
from asap_jax.training.loop import Agent, make_train
from asap_jax.training.sharding import Placement, make_placement
from asap_jax.training.state import CompactReplay, TrainConfig, Trainer, TrainState
from asap_jax.types import Environment, EnvParams, PyTree

# Evaluation keys are derived from the run's key with this constant and the chunk index, apart
# from the training stream, so evaluating never changes training and resumes reproduce it.
EVAL_KEY_SALT = 0x5EED

# XLA's lowest CPU backend optimisation level: about half the compile time for slower programs;
# for smoke runs and tests (``compiler_options=FAST_COMPILE``).
FAST_COMPILE: dict[str, Any] = {"xla_backend_optimization_level": 0}


def run_config_dict(
    train_config: TrainConfig, env: Environment, agent: Agent, seeds: Sequence[int] | None
) -> dict[str, Any]:
    """The configuration stored with (and compared against) checkpoints.

    `num_chunks` is left out so that a finished run can be extended by resuming with more.
    """
    cfg = to_jsonable(train_config)
    cfg.pop("num_chunks")
    return {
        "train": cfg,
        "agent": {"type": type(agent).__name__, **to_jsonable(agent.config)},
        "env": {
            "type": type(env).__name__,
            "observation_shape": list(env.observation_shape),
            "observation_dtype": str(np.dtype(env.observation_dtype)),
            "action_size": int(env.action_size),
        },
        "seeds": None if seeds is None else [int(s) for s in seeds],
    }


class _StopRequest:
    """SIGINT/SIGTERM → finish the current chunk, save, stop (main thread only)."""

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signum is not None:  # second signal: the user insists
            raise KeyboardInterrupt
        self.signum = signum

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class Programs(NamedTuple):
    """The jitted functions of one (config, env, agent) combination (see `compile_run`).

    Attributes:
        trainer: the pure functions they were built from.
        init: ``init(keys, agent_state) -> TrainState`` (vmapped over seeds when ``multi``).
        chunk: ``chunk(state) -> (state, metrics)``; donates its input.
        evaluate: ``evaluate(agent_state, key) -> summary`` (`acting.summarise_episodes` of
            `acting.evaluate`, the same names).
        fold: ``fold(keys, data)``, `jax.random.fold_in` (vmapped when ``multi``).
        multi: programs of a multi-seed run (leading seed axis).
        num_seeds: seeds vmapped together.
        compiled: ahead-of-time compiled chunks, by state signature (filled by `run`).
        placement: the device mesh the state is sharded over (one device: unsharded).
    """

    trainer: Trainer
    init: Callable
    chunk: Callable
    evaluate: Callable
    fold: Callable
    multi: bool
    num_seeds: int
    compiled: dict
    placement: Placement


def compile_run(
    train_config: TrainConfig,
    env: Environment,
    env_params: EnvParams,
    agent: Agent,
    *,
    num_seeds: int | None = None,
    compact: CompactReplay | None = None,
    eval_env: Environment | None = None,
    eval_env_params: EnvParams | None = None,
    compiler_options: dict[str, Any] | None = None,
    devices: int | Sequence[jax.Device] | None = 1,
) -> Programs:
    """The jitted programs of a run; pass them to `run` (any number of times).

    Args:
        train_config: loop settings (``num_chunks`` may differ between the runs that share the
            programs; nothing else may).
        env, env_params: the auto-resetting training environment.
        agent: `make_sac(...)` or `make_ppo(...)`.
        num_seeds: seeds of a multi-seed run (programs with a leading seed axis); None for a
            single-seed run.
        compact: scene replay hooks (see `CompactReplay`).
        eval_env, eval_env_params: evaluation env (default: the training env).
        compiler_options: XLA options for every jitted function, e.g.
            ``{"xla_backend_optimization_level": 0}`` trades run speed for a ~2× faster CPU
            compile (smoke runs, tests).
        devices: how many devices to spread the state over (or the devices; None: as many of
            ``jax.devices()`` as the run's seeds and envs split over), see
            `asap_jax.training.sharding.make_placement`.

    Returns:
        `Programs`. Nothing is compiled yet: jit compiles on first use and `run` compiles the
        chunk ahead of time (so its compile time is reported apart).

    Raises:
        ValueError: a device count the run cannot be split over (the message says which work).
    """
    multi = num_seeds is not None
    num_seeds = 1 if num_seeds is None else int(num_seeds)
    eval_env = env if eval_env is None else eval_env
    eval_env_params = env_params if eval_env_params is None else eval_env_params
    trainer = make_train(train_config, env, env_params, agent, compact=compact, num_seeds=num_seeds)

    def eval_one(agent_state, eval_key):
        params = agent.policy_params(agent_state)
        per_episode = acting.evaluate(
            eval_env,
            eval_env_params,
            lambda obs, k: agent.act(params, obs, k, True),
            eval_key,
            train_config.eval_episodes,
            train_config.eval_max_steps,
        )
        return acting.summarise_episodes(per_episode)

    jit = functools.partial(jax.jit, compiler_options=compiler_options)
    seeded = jax.vmap if multi else (lambda f, **_: f)
    placement = make_placement(
        devices, num_seeds=num_seeds, num_envs=train_config.num_envs, multi=multi
    )
    init_fn = seeded(trainer.init, in_axes=(0, None))
    chunk_fn = seeded(trainer.chunk)
    if placement.num_devices == 1:
        init, chunk = jit(init_fn), jit(chunk_fn, donate_argnums=0)
    else:
        init = _placed_init(init_fn, placement, jit)

        def placed_chunk(state):
            state, metrics = chunk_fn(state)
            return jax.lax.with_sharding_constraint(state, placement.shardings(state)), metrics

        chunk = jit(placed_chunk, donate_argnums=0)
    return Programs(
        trainer=trainer,
        init=init,
        chunk=chunk,
        evaluate=jit(seeded(eval_one)),
        fold=jit(seeded(jax.random.fold_in, in_axes=(0, None))),
        multi=multi,
        num_seeds=num_seeds,
        compiled={},
        placement=placement,
    )


def _placed_init(init_fn: Callable, placement: Placement, jit: Callable) -> Callable:
    """``init_fn`` jitted with its state's shardings as ``out_shardings`` (built on first
    call, when the state's structure is known): every process makes its own shards."""
    cache: dict[Any, Callable] = {}

    mesh_devices = set(placement.mesh.devices.flat)

    def onto_mesh(x):
        # A state made by another stage may sit on other devices (e.g. critic pretraining's
        # one seed on 2 of 3 devices): jit refuses committed inputs on another device set, so
        # copy them over, replicated (``init_fn`` places them from there).
        if isinstance(x, jax.Array) and x.is_fully_addressable and x.devices() != mesh_devices:
            return jax.device_put(x, placement.replicated())
        return x

    def init(keys, agent_state):
        agent_state = jax.tree.map(onto_mesh, agent_state)
        shapes = jax.eval_shape(init_fn, keys, agent_state)
        signature = _signature(shapes)
        if signature not in cache:
            cache[signature] = jit(init_fn, out_shardings=placement.shardings(shapes))
        return cache[signature](keys, agent_state)

    return init


def _check_programs(
    programs: Programs, train_config: TrainConfig, multi: bool, num_seeds: int
) -> None:
    built = dataclasses.replace(programs.trainer.config, num_chunks=train_config.num_chunks)
    if built != train_config:
        diff = [
            f"{f.name}: {getattr(built, f.name)!r} (programs) vs "
            f"{getattr(train_config, f.name)!r} (run)"
            for f in dataclasses.fields(TrainConfig)
            if getattr(built, f.name) != getattr(train_config, f.name)
        ]
        raise ValueError(
            "run(programs=...) was given programs compiled for another TrainConfig; rebuild "
            "them with compile_run for this config. Differences: " + "; ".join(diff)
        )
    if (programs.multi, programs.num_seeds) != (multi, num_seeds):

        def seeds(is_multi: bool, n: int) -> str:
            return f"{n} seeds" if is_multi else "a single seed (key=)"

        raise ValueError(
            f"run(programs=...) was given programs for {seeds(programs.multi, programs.num_seeds)}"
            f", but this run has {seeds(multi, num_seeds)}; build them with compile_run("
            "..., num_seeds=len(seeds)) for a multi-seed run, num_seeds=None for key="
        )


def run(
    train_config: TrainConfig,
    env: Environment,
    env_params: EnvParams,
    agent: Agent,
    *,
    key: jax.Array | None = None,
    seeds: Sequence[int] | None = None,
    run_dir: str | Path | None = None,
    resume: bool = False,
    init_state: PyTree | None = None,
    eval_env: Environment | None = None,
    eval_env_params: EnvParams | None = None,
    compact: CompactReplay | None = None,
    progress: bool = True,
    tensorboard: bool = True,
    callback: Callable[[dict[str, Any]], None] | None = None,
    compiler_options: dict[str, Any] | None = None,
    programs: Programs | None = None,
    devices: int | Sequence[jax.Device] | None = 1,
) -> tuple[TrainState, History]:
    """Trains for `train_config.num_chunks` chunks with logging, evaluation and checkpoints.

    Args:
        train_config: loop settings.
        env, env_params: training environment.
        agent: `make_sac(...)` or `make_ppo(...)`.
        key: PRNG key of a single-seed run (state without a seed axis). Give `key` or `seeds`.
        seeds: integer seeds of a multi-seed run: one `vmap` over seeds; every state leaf and
            metric then has a leading seed axis.
        run_dir: where metrics.jsonl, tb/ and checkpoints/ go (None: nothing is written).
        resume: continue from the newest checkpoint in run_dir; the continued run reproduces an
            uninterrupted one exactly. Without it, a run_dir that has checkpoints is an error.
        init_state: agent state to start from (e.g. `sac.init_from(...)` for double
            initialisation); shared by all seeds.
        eval_env, eval_env_params: evaluation env (default: the training env).
        compact: scene replay hooks (see `CompactReplay`).
        progress: show a rich progress bar.
        tensorboard: write tensorboard event files (when run_dir is set).
        callback: called with each chunk's record after logging (e.g. for live plots).
        compiler_options: XLA options for every jitted function (see `compile_run`); ignored
            when ``programs`` is given.
        programs: `compile_run`'s programs for this combination (same config up to
            ``num_chunks``, env, agent, compact replay and evaluation env); built here when
            None. Passing the same programs to several runs compiles once.
        devices: devices to spread the state over (see `compile_run`); ignored when
            ``programs`` is given (theirs are used). A run resumes on any device count.

    Returns:
        (final TrainState, History).

    Raises:
        ValueError: ``programs`` built for another configuration or seed count.
        FileExistsError: ``run_dir`` holds checkpoints and ``resume`` is False.
        asap_jax.checkpoint.CheckpointError: the checkpoints cannot be resumed (config diff,
            corrupt files).
    """
    if (key is None) == (seeds is None):
        raise ValueError("run needs exactly one of key= (single seed) or seeds= (multi-seed)")
    multi = seeds is not None
    num_seeds = len(seeds) if multi else 1
    config_dict = run_config_dict(train_config, env, agent, seeds)
    ckpt_dir = None if run_dir is None else Path(run_dir) / "checkpoints"
    # Checked before anything is built or compiled, and nothing is written on failure.
    latest = _resumable_checkpoint(ckpt_dir, resume, config_dict)
    if programs is None:
        programs = compile_run(
            train_config,
            env,
            env_params,
            agent,
            num_seeds=num_seeds if multi else None,
            compact=compact,
            eval_env=eval_env,
            eval_env_params=eval_env_params,
            compiler_options=compiler_options,
            devices=devices,
        )
    _check_programs(programs, train_config, multi, num_seeds)
    keys = jnp.stack([jax.random.key(int(s)) for s in seeds]) if multi else key
    eval_base = programs.fold(keys, EVAL_KEY_SALT)
    state = programs.init(keys, init_state)
    history = History()
    start_chunk = 0
    if latest is not None:
        state, start_chunk, history.records = _restore(ckpt_dir, state, config_dict)
    compiled_chunk, history.compile_time_s = _compiled_chunk(programs, state)

    logger = None
    primary = jax.process_index() == 0  # under jax.distributed, process 0 writes the logs
    if run_dir is not None and primary:
        logger = MetricsLogger(run_dir, tensorboard=tensorboard, history=history.records)
    bar = ProgressBar(train_config.num_chunks, start_chunk, enabled=progress and primary)
    compiled_msg = (
        f"chunk compiled in {history.compile_time_s:.1f} s"
        if history.compile_time_s
        else "compiled chunk reused"
    )
    placed = programs.placement
    bar.print(
        f"{compiled_msg}; {programs.trainer.env_steps_per_chunk:,} "
        f"env steps and {programs.trainer.updates_per_chunk:,} updates per chunk"
        + (f"; on {placed.describe()}" if placed.num_devices > 1 else "")
        + (f"; resuming after chunk {start_chunk}" if start_chunk else "")
    )

    def save(step: int) -> None:
        if ckpt_dir is not None:
            ckpt.save_checkpoint(
                ckpt_dir,
                step,
                state,
                config_dict,
                extras={"history": history.records},
                keep=train_config.keep_checkpoints,
            )

    try:
        with _StopRequest() as stop:
            for c in range(start_chunk, train_config.num_chunks):
                state, record = _run_chunk(
                    programs, compiled_chunk, state, c, train_config.num_chunks, eval_base
                )
                history.records.append(record)
                if logger is not None:
                    logger.log(record)
                bar.update(record)
                if callback is not None:
                    callback(record)
                last = c + 1 == train_config.num_chunks
                periodic = train_config.checkpoint_every_chunks and (
                    (c + 1) % train_config.checkpoint_every_chunks == 0
                )
                if last or periodic or stop.signum is not None:
                    save(c + 1)
                if stop.signum is not None and not last:
                    history.interrupted = True
                    where = f"; checkpoint in {ckpt_dir}" if ckpt_dir is not None else ""
                    bar.print(
                        f"stopped by {signal.Signals(stop.signum).name} after chunk {c + 1}"
                        f"{where}; rerun with resume=True to continue"
                    )
                    break
    finally:
        bar.close()
        if logger is not None:
            logger.close()
    return state, history


def _resumable_checkpoint(
    ckpt_dir: Path | None, resume: bool, config_dict: dict[str, Any]
) -> Path | None:
    """The newest checkpoint to resume from (None: a fresh run), after checking the config.

    The newest checkpoint whose metadata reads decides the config check; unreadable ones are
    reported (and skipped) when the state is restored.
    """
    latest = None if ckpt_dir is None else ckpt.latest_checkpoint(ckpt_dir)
    if latest is None:
        return None
    if not resume:
        raise FileExistsError(
            f"{ckpt_dir.parent} already holds checkpoints ({latest.name}); pass resume=True to "
            "continue that run or choose a new run_dir"
        )
    for path in reversed(ckpt.list_checkpoints(ckpt_dir)):
        try:
            ckpt.check_config(path, config_dict)
        except ckpt.CheckpointConfigError:
            raise
        except ckpt.CheckpointError:
            continue
        break
    return latest


def _restore(
    ckpt_dir: Path, template: TrainState, config_dict: dict[str, Any]
) -> tuple[TrainState, int, list[dict[str, Any]]]:
    """(state, chunks done, history records) of the newest loadable checkpoint."""
    skipped: list[str] = []
    restored, meta, _, unreadable = ckpt.restore_latest(
        ckpt_dir, template, config_dict, warn=skipped.append
    )
    for bad, why in zip(unreadable, skipped, strict=True):
        # Out of the way of pruning and of a new save of the same step, never deleted.
        kept = ckpt.set_aside(bad)
        warnings.warn(f"{why}; moved it to {kept}", RuntimeWarning, stacklevel=3)
    state = jax.tree.map(jnp.asarray, restored)
    return state, int(meta["step"]), meta["extras"].get("history", [])


def _signature(tree: PyTree) -> tuple:
    """A hashable key of ``tree``'s structure, shapes and dtypes (arrays or shape structs)."""
    return str(jax.tree.structure(tree)), tuple(
        (x.shape, str(x.dtype)) for x in jax.tree.leaves(tree)
    )


def _compiled_chunk(programs: Programs, state: TrainState) -> tuple[Callable, float]:
    """The chunk compiled ahead of time for ``state``'s signature, and the seconds it took
    (0 when ``programs`` had compiled it for an earlier run)."""
    signature = _signature(state)
    compiled = programs.compiled.get(signature)
    if compiled is not None:
        return compiled, 0.0
    t0 = time.perf_counter()
    compiled = programs.chunk.lower(state).compile()
    programs.compiled[signature] = compiled
    return compiled, time.perf_counter() - t0


def _run_chunk(
    programs: Programs,
    compiled_chunk: Callable,
    state: TrainState,
    c: int,
    num_chunks: int,
    eval_base: jax.Array,
) -> tuple[TrainState, dict[str, Any]]:
    """Runs chunk ``c`` (0-based of ``num_chunks``), checks its metrics, evaluates when due (and
    after the last chunk); returns the new state and the chunk's record."""
    trainer, config = programs.trainer, programs.trainer.config
    t0 = time.perf_counter()
    state, metrics = compiled_chunk(state)
    metrics = gather_to_host(metrics)  # one transfer for the check and the log
    wall = time.perf_counter() - t0
    record: dict[str, Any] = {"chunk": c + 1}
    env_steps = np.asarray(metrics.pop("env_steps"))
    record["env_steps"] = int(env_steps.reshape(-1)[0])
    # Before anything is logged or saved: a broken state never becomes a checkpoint.
    check_chunk_metrics(metrics, trainer.metric_names, c + 1, record["env_steps"])
    record.update({k: to_host(v) for k, v in metrics.items()})
    record["time/chunk_s"] = wall
    record["time/env_steps_per_s"] = trainer.env_steps_per_chunk * programs.num_seeds / wall
    record["time/updates_per_s"] = trainer.updates_per_chunk * programs.num_seeds / wall
    every = config.eval_every_chunks
    if every and ((c + 1) % every == 0 or c + 1 == num_chunks):
        t0 = time.perf_counter()
        results = gather_to_host(programs.evaluate(state.agent, programs.fold(eval_base, c + 1)))
        record.update({f"eval/{k}": to_host(v) for k, v in results.items()})
        record["time/eval_s"] = time.perf_counter() - t0
    return state, record


def gather_to_host(tree: PyTree) -> PyTree:
    """NumPy copies of ``tree``'s arrays on this process, whatever processes hold their shards
    (`jax.experimental.multihost_utils.process_allgather` under `jax.distributed`)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)
