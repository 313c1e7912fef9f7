"""Placing a training run on several devices: a ("seed", "env") mesh and the state's shardings.

A run's state is a `TrainState` per seed, stacked along a leading seed axis when several seeds
train together. Seeds never exchange data, so they are the natural unit to spread: each device
owns whole seeds, with their networks, optimiser states and replay, and runs their updates on
its own data without any collective. When the seeds do not fill the devices (one seed, or 3
seeds on 2 devices), the remaining factor of the device count splits each seed's parallel
environments: environment states, observations and episode counters are sharded along the env
axis, everything else of the seed (agent, replay, key) is replicated over that mesh axis. The
environment step, the expensive part of a skill-space run, then runs in parallel; the
transitions are gathered into the replicated replay and every replica runs the same updates on
the same batch (the computation is the single-device one, repeated, so it stays exact and
deterministic; a data-parallel update with a gradient all-reduce would need the replay split
too and changes the sampling, and the updates are not what limits these runs).

The mesh is ``(seed, env)`` with ``seed = gcd(num_devices, num_seeds)`` and
``env = num_devices / seed``; ``env`` must divide ``num_envs``. Shardings are fixed by
``jax.jit`` ``out_shardings`` of the state (``Placement.constrain``), so the same code runs
unchanged under ``jax.distributed`` with a mesh over every process's devices.

The results do not depend on the placement: XLA's SPMD partitioner keeps the program's
semantics, and each seed's random stream is its own (tests compare sharded and single-device
runs of the same seeds).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from asap_jax.types import PyTree

SEED_AXIS = "seed"
ENV_AXIS = "env"
# TrainState fields whose leading axis (after the seed axis) is the parallel environments.
PER_ENV_FIELDS = ("env_state", "obs", "scene", "episode_return", "episode_length")


def resolve_devices(devices: int | None) -> list[jax.Device]:
    """The first ``devices`` of ``jax.devices()`` (all of them when None).

    Raises:
        ValueError: a count below 1 or above the devices there are (the message lists them).
    """
    available = jax.devices()
    if devices is None:
        return list(available)
    if isinstance(devices, bool) or not isinstance(devices, int | np.integer) or devices < 1:
        raise ValueError(f"devices must be a positive integer or None (all), got {devices!r}.")
    if devices > len(available):
        raise ValueError(
            f"devices={devices} but this process sees {len(available)} "
            f"({', '.join(str(d) for d in available)}); on a CPU, "
            "XLA_FLAGS=--xla_force_host_platform_device_count=N (set before JAX starts) "
            "makes N host devices."
        )
    return list(available[:devices])


def mesh_shape(num_devices: int, num_seeds: int, num_envs: int) -> tuple[int, int]:
    """``(seed, env)`` sizes of the mesh for a run of ``num_seeds`` × ``num_envs``.

    Raises:
        ValueError: the devices left after the seeds do not divide ``num_envs``.
    """
    seed = math.gcd(num_devices, num_seeds)
    env = num_devices // seed
    if num_envs % env:
        options = sorted(
            {n for n in range(1, num_devices + 1) if num_envs % (n // math.gcd(n, num_seeds)) == 0}
        )
        raise ValueError(
            f"{num_devices} devices over {num_seeds} seed(s) leave {env} device(s) per seed, "
            f"which must divide num_envs={num_envs}; use a device count in {options} or a "
            f"num_envs that is a multiple of {env}."
        )
    return seed, env


@dataclasses.dataclass(frozen=True)
class Placement:
    """Where a run's state lives: a mesh and whether the state has a leading seed axis.

    Attributes:
        mesh: the ``(seed, env)`` device mesh.
        multi: the state has a leading seed axis (a multi-seed run).
    """

    mesh: Mesh
    multi: bool

    @property
    def num_devices(self) -> int:
        return int(self.mesh.devices.size)

    def spec(self, path: tuple[Any, ...], leaf: Any) -> PartitionSpec:
        """The partition of one `TrainState` leaf (``path`` from `jax.tree_util`)."""
        ndim = np.ndim(leaf)
        head = (SEED_AXIS,) if self.multi else ()
        field = getattr(path[0], "name", None) if path else None
        if field in PER_ENV_FIELDS and ndim > len(head):
            head = (*head, ENV_AXIS)
        head = head[:ndim]
        return PartitionSpec(*head)

    def shardings(self, state: PyTree) -> PyTree:
        """`NamedSharding`s of every leaf of ``state`` (arrays or `jax.ShapeDtypeStruct`s)."""
        return jax.tree_util.tree_map_with_path(
            lambda p, x: NamedSharding(self.mesh, self.spec(p, x)), state
        )

    def replicated(self) -> NamedSharding:
        """Fully replicated (host inputs such as the seeds' keys)."""
        return NamedSharding(self.mesh, PartitionSpec())

    def describe(self) -> str:
        seed, env = (int(n) for n in self.mesh.devices.shape)
        kind = self.mesh.devices.flat[0].platform
        return f"{self.num_devices} {kind} device(s): {seed} seed shard(s) x {env} env shard(s)"


def make_placement(
    devices: int | Sequence[jax.Device] | None,
    *,
    num_seeds: int,
    num_envs: int,
    multi: bool,
) -> Placement:
    """The placement of a run of ``num_seeds`` seeds (``multi``: stacked) × ``num_envs`` envs.

    Args:
        devices: a device count (the first of ``jax.devices()``, every process's under
            ``jax.distributed``), the devices themselves, or None: the most devices of
            ``jax.devices()`` the run can be split over (a count whose env shards divide
            ``num_envs``; at least 1).
        num_seeds: seeds trained together (1 for a single-seed run).
        num_envs: parallel environments per seed.
        multi: the state has a leading seed axis.

    Raises:
        ValueError: an impossible device count (see `resolve_devices` and `mesh_shape`).
    """
    seeds = num_seeds if multi else 1
    if devices is None:
        available = jax.devices()
        usable = max(
            n for n in range(1, len(available) + 1) if num_envs % (n // math.gcd(n, seeds)) == 0
        )
        devices = available[:usable]
    elif isinstance(devices, int | np.integer) and not isinstance(devices, bool):
        devices = resolve_devices(int(devices))
    elif isinstance(devices, bool | str) or not isinstance(devices, Sequence):
        raise ValueError(
            f"devices must be a positive integer, a list of devices or None (all), got {devices!r}."
        )
    devices = list(devices)
    seed, env = mesh_shape(len(devices), seeds, num_envs)
    mesh = Mesh(np.asarray(devices, dtype=object).reshape(seed, env), (SEED_AXIS, ENV_AXIS))
    return Placement(mesh, multi)


def is_sharded_like(state: PyTree, placement: Placement) -> bool:
    """Whether every leaf of ``state`` is placed as ``placement`` says (for tests)."""
    wanted = placement.shardings(state)
    return all(
        x.sharding.is_equivalent_to(s, np.ndim(x))
        for x, s in zip(jax.tree.leaves(state), jax.tree.leaves(wanted), strict=True)
    )
