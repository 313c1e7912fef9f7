"""A fixed-capacity on-device ring buffer of arbitrary pytrees with uniform sampling.

Every leaf keeps its dtype (uint8 BEV images stay uint8) and gets a leading `capacity` axis.
Items are whole transitions (obs and next_obs both stored, like flashbax's item buffer): simple
and fast to index, at 2× the observation memory of a flat buffer. For large image observations
use the compact mode of the trainer (`asap_jax.training.CompactReplay`): the items are then scenes,
re-rendered at sample time.

Sampling is uniform with replacement over the filled part (the release samples without
replacement; with batch ≪ size the two are statistically indistinguishable).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from asap_jax.types import PyTree
from envs import validation


@struct.dataclass
class ReplayState:
    """Buffer contents and cursors.

    Attributes:
        data: the item pytree with a leading (capacity,) axis on every leaf.
        insert_pos: () int32, index the next item is written to.
        size: () int32, number of valid items (≤ capacity).
    """

    data: PyTree
    insert_pos: jax.Array
    size: jax.Array


class ReplayBuffer(NamedTuple):
    """Pure functions over `ReplayState` (see `make_replay_buffer`)."""

    capacity: int
    bytes_per_item: int
    init: Callable[[], ReplayState]
    add: Callable[[ReplayState, PyTree], ReplayState]
    sample: Callable[[ReplayState, jax.Array, int], PyTree]
    size: Callable[[ReplayState], jax.Array]


def bytes_per_transition(example_item: PyTree) -> int:
    """Bytes one stored item takes, from one unbatched example (arrays or shape structs)."""
    return int(
        sum(
            int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize
            for x in jax.tree.leaves(example_item)
        )
    )


def replay_memory_bytes(capacity: int, example_item: PyTree, num_buffers: int = 1) -> int:
    """Bytes of `num_buffers` buffers of `capacity` items shaped like `example_item` (what
    `make_replay_buffer` allocates and checks against the free memory)."""
    return int(capacity) * bytes_per_transition(example_item) * int(num_buffers)


def available_memory_bytes() -> tuple[int, str]:
    """Free memory where the buffer will live: (bytes, description of what was measured).

    Uses the default device's allocator statistics when the backend reports them (GPU/TPU),
    and otherwise the host's available RAM (CPU backend: device memory is host memory).
    """
    device = jax.devices()[0]
    stats = None
    try:
        stats = device.memory_stats()
    except Exception:  # backends without allocator statistics raise instead of returning None
        stats = None
    if stats and "bytes_limit" in stats:
        free = int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
        return free, f"{device.platform} device memory ({device.device_kind})"
    try:
        import psutil

        return int(psutil.virtual_memory().available), "host RAM (psutil available)"
    except ImportError:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "host RAM (/proc/meminfo MemAvailable)"
    raise RuntimeError("cannot determine available memory (no psutil, no /proc/meminfo)")


def check_memory(
    required_bytes: int, *, what: str, option: str, memory_fraction: float = 0.8
) -> None:
    """Raises MemoryError with an actionable message if `required_bytes` does not fit.

    Args:
        required_bytes: bytes the allocation needs.
        what: description of the allocation, for the message.
        option: the setting the user should lower, for the message.
        memory_fraction: share of the available memory the allocation may take.
    """
    available, where = available_memory_bytes()
    if required_bytes > memory_fraction * available:
        raise MemoryError(
            f"{what} needs {required_bytes / 2**30:.2f} GiB but only {available / 2**30:.2f} GiB "
            f"of {where} is available (limit {memory_fraction:.0%} of it). Lower {option}, use a "
            f"smaller observation, or store scenes instead of observations (compact replay)."
        )


def make_replay_buffer(
    capacity: int,
    example_transition: PyTree,
    *,
    num_buffers: int = 1,
    check_available_memory: bool = True,
    memory_fraction: float = 0.8,
    capacity_option: str = "the replay capacity (TrainConfig.replay_capacity)",
) -> ReplayBuffer:
    """Builds a ring buffer for items shaped like `example_transition`.

    Args:
        capacity: number of items kept; the oldest are overwritten first.
        example_transition: one unbatched item (arrays or `jax.ShapeDtypeStruct`s).
        num_buffers: how many copies will exist at once (e.g. one per vmapped seed), for the
            memory check.
        check_available_memory: compare the total size with the free device/host memory.
        memory_fraction: share of the free memory the buffers may take.
        capacity_option: name of the setting to lower, quoted in the memory error.

    Returns:
        `ReplayBuffer`: `init() -> ReplayState`, `add(state, items)` with items carrying a
        leading batch axis n ≤ capacity, `sample(state, key, batch_size)` returning a batch of
        items (leading axis batch_size), `size(state)`.
    """
    owner = "make_replay_buffer"
    capacity = validation.check_int(owner, "capacity", capacity, lo=1, what="a positive integer")
    validation.check_int(owner, "num_buffers", num_buffers, lo=1)
    validation.check_number(owner, "memory_fraction", memory_fraction, lo=0.0, hi=1.0, lo_open=True)
    item_bytes = bytes_per_transition(example_transition)
    if check_available_memory:
        check_memory(
            replay_memory_bytes(capacity, example_transition, num_buffers),
            what=(
                f"Replay of {num_buffers} × {capacity:,} transitions × {item_bytes:,} bytes/"
                "transition"
            ),
            option=capacity_option,
            memory_fraction=memory_fraction,
        )
    specs = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(tuple(x.shape), x.dtype), example_transition
    )

    def init() -> ReplayState:
        data = jax.tree.map(lambda s: jnp.zeros((capacity, *s.shape), s.dtype), specs)
        return ReplayState(
            data=data, insert_pos=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32)
        )

    def add(state: ReplayState, items: PyTree) -> ReplayState:
        leaves = jax.tree.leaves(items)
        n = leaves[0].shape[0]
        if n > capacity:
            raise ValueError(f"cannot add {n} items at once to a replay of capacity {capacity}")
        for (path, leaf), spec in zip(
            jax.tree_util.tree_leaves_with_path(items), jax.tree.leaves(specs), strict=True
        ):
            if tuple(leaf.shape) != (n, *spec.shape):
                raise ValueError(
                    f"replay item{jax.tree_util.keystr(path)} has shape {leaf.shape}, expected "
                    f"({n}, *{spec.shape})"
                )
        idx = (state.insert_pos + jnp.arange(n, dtype=jnp.int32)) % capacity
        data = jax.tree.map(lambda buf, x: buf.at[idx].set(x.astype(buf.dtype)), state.data, items)
        return ReplayState(
            data=data,
            insert_pos=(state.insert_pos + n) % capacity,
            size=jnp.minimum(state.size + n, capacity),
        )

    def sample(state: ReplayState, key: jax.Array, batch_size: int) -> PyTree:
        # maxval ≥ 1 keeps an empty buffer well-defined; callers gate on size themselves.
        idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
        return jax.tree.map(lambda buf: buf[idx], state.data)

    return ReplayBuffer(
        capacity=capacity,
        bytes_per_item=item_bytes,
        init=init,
        add=add,
        sample=sample,
        size=lambda state: state.size,
    )
