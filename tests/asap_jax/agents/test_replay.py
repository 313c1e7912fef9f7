"""Replay ring buffer: wraparound, sampling, dtypes, memory checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.agents.replay import bytes_per_transition, make_replay_buffer


def _example():
    return {"obs": jnp.zeros((4, 4, 2), jnp.uint8), "reward": jnp.zeros((), jnp.float32)}


def _items(start, n):
    values = jnp.arange(start, start + n)
    return {
        "obs": jnp.broadcast_to(values[:, None, None, None], (n, 4, 4, 2)).astype(jnp.uint8),
        "reward": values.astype(jnp.float32),
    }


def test_add_wraps_around_and_overwrites_the_oldest_items():
    buffer = make_replay_buffer(5, _example())
    state = buffer.init()
    state = buffer.add(state, _items(0, 3))
    assert int(buffer.size(state)) == 3 and int(state.insert_pos) == 3
    state = jax.jit(buffer.add)(state, _items(3, 4))  # items 3..6; 5 and 6 wrap to slots 0, 1
    assert int(buffer.size(state)) == 5 and int(state.insert_pos) == 2
    np.testing.assert_array_equal(state.data["reward"], [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(state.data["obs"][:, 0, 0, 0], [5, 6, 2, 3, 4])


def test_uint8_items_stay_uint8():
    buffer = make_replay_buffer(5, _example())
    state = buffer.add(buffer.init(), _items(0, 2))
    assert state.data["obs"].dtype == jnp.uint8
    batch = buffer.sample(state, jax.random.key(0), 3)
    assert batch["obs"].dtype == jnp.uint8 and batch["obs"].shape == (3, 4, 4, 2)


def test_sampling_is_uniform_over_the_filled_part_only():
    buffer = make_replay_buffer(100, _example())
    state = buffer.add(buffer.init(), _items(10, 4))  # slots 0..3 hold 10..13
    batch = jax.jit(buffer.sample, static_argnums=2)(state, jax.random.key(0), 4000)
    values, counts = np.unique(np.asarray(batch["reward"]), return_counts=True)
    np.testing.assert_array_equal(values, [10, 11, 12, 13])
    assert counts.min() > 900  # ≈1000 each
    # items stay consistent across leaves
    np.testing.assert_array_equal(batch["obs"][:, 0, 0, 0], batch["reward"].astype(np.uint8))


def test_bytes_per_transition_counts_every_leaf():
    assert bytes_per_transition(_example()) == 4 * 4 * 2 * 1 + 4
    bev = {"obs": jax.ShapeDtypeStruct((200, 200, 5), jnp.uint8)}
    assert bytes_per_transition(bev) == 200_000


def test_a_buffer_larger_than_memory_is_refused_with_what_to_lower():
    bev = {"obs": jax.ShapeDtypeStruct((200, 200, 5), jnp.uint8)}
    with pytest.raises(MemoryError, match=r"GiB.*available.*Lower the replay capacity"):
        make_replay_buffer(10**9, bev)


def test_adding_more_items_than_capacity_or_wrong_shapes_is_an_error():
    buffer = make_replay_buffer(2, _example())
    with pytest.raises(ValueError, match="capacity 2"):
        buffer.add(buffer.init(), _items(0, 3))
    bad = {"obs": jnp.zeros((1, 4, 4, 3), jnp.uint8), "reward": jnp.zeros((1,))}
    with pytest.raises(ValueError, match="shape"):
        buffer.add(buffer.init(), bad)
    with pytest.raises(ValueError, match="positive"):
        make_replay_buffer(0, _example())
