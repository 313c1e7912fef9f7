"""Training across processes and hosts with `jax.distributed`.

Every process runs the same program (the same command line); after `initialize`,
``jax.devices()`` lists the devices of all processes, the mesh of
`asap_jax.training.sharding` spans them, each process holds the shards of the seeds (or
environments) its devices own, metrics are gathered to every process, process 0 writes the
logs and orbax writes each checkpoint from all processes together. The run directory must be
on a file system every process sees.

Two processes on one machine (CPU collectives through Gloo)::

    python -m experiments.highway --preset smoke --run-dir runs/two \\
        --coordinator-address localhost:12355 --num-processes 2 --process-id 0 &
    python -m experiments.highway --preset smoke --run-dir runs/two \\
        --coordinator-address localhost:12355 --num-processes 2 --process-id 1

On a cluster, start the same command on every host with its ``--process-id`` and the first
host's address; on SLURM or Cloud TPU ``--num-processes`` and ``--process-id`` can be left out
(`jax.distributed.initialize` reads them from the environment).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import jax

from envs import validation


def initialize(
    coordinator_address: str | None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> bool:
    """Join a multi-process run (nothing when ``coordinator_address`` is None).

    Must run before anything else touches a JAX device. On CPUs the cross-process collectives
    go through Gloo (``jax_cpu_collectives_implementation``).

    Args:
        coordinator_address: ``host:port`` of process 0 (None: a single-process run).
        num_processes: processes in the run (None: from the cluster environment).
        process_id: this process's index in ``[0, num_processes)`` (None: from the environment).

    Returns:
        Whether a multi-process run was joined.

    Raises:
        ValueError: a malformed address or an index outside the process count.
    """
    if coordinator_address is None:
        if num_processes is not None or process_id is not None:
            raise ValueError(
                "--num-processes and --process-id need --coordinator-address (host:port of "
                "process 0)."
            )
        return False
    host, sep, port = str(coordinator_address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(
            f"coordinator address must be host:port with a port in 1..65535, got "
            f"{coordinator_address!r}."
        )
    if num_processes is not None:
        validation.check_int("distributed", "num_processes", num_processes, lo=1)
    if process_id is not None:
        hi = None if num_processes is None else num_processes - 1
        validation.check_int("distributed", "process_id", process_id, lo=0, hi=hi)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
    )
    return True


PROCESS_FLAGS = ("--coordinator-address", "--num-processes", "--process-id")


def join_from_argv(argv: Sequence[str]) -> bool:
    """`initialize` from a command line's ``--coordinator-address``, ``--num-processes`` and
    ``--process-id`` (other flags are left to the command's parser). Call it first in
    ``main``: choosing defaults can already ask JAX for its backend.

    Raises:
        ValueError: malformed or incomplete values.
    """
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False, exit_on_error=False)
    for flag in PROCESS_FLAGS:
        parser.add_argument(flag, type=str if flag == "--coordinator-address" else int)
    try:
        known, _ = parser.parse_known_args(list(argv))
    except (argparse.ArgumentError, SystemExit) as err:
        raise ValueError(
            f"{err}; --num-processes and --process-id take integers, --coordinator-address "
            "host:port."
        ) from None
    return initialize(known.coordinator_address, known.num_processes, known.process_id)
