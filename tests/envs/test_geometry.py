"""Oriented-box overlap cases."""

import jax.numpy as jnp
import numpy as np
import pytest

from envs.geometry import box_corners, boxes_overlap


def box(x, y, heading, length=4.0, width=2.0):
    return jnp.array([x, y, heading, length, width], jnp.float32)


@pytest.mark.parametrize(
    ("b", "expected"),
    [
        (box(10.0, 0.0, 0.0), False),  # far apart
        (box(4.0, 0.0, 0.0), False),  # touching end to end
        (box(0.0, 2.0, 0.0), False),  # touching side by side
        (box(3.9, 0.0, 0.0), True),  # slightly overlapping
        (box(0.0, 0.0, 0.0), True),  # identical
        (box(3.0, 1.8, 0.0), True),  # corner overlap
    ],
)
def test_axis_aligned_cases(b, expected):
    assert bool(boxes_overlap(box(0.0, 0.0, 0.0), b)) is expected


def test_rotated_box_separated_only_by_its_own_axis():
    # A 45° box whose corner points at the first box: the axis-aligned bounding boxes overlap but
    # the boxes do not (separated along the rotated box's axis).
    a = box(0.0, 0.0, 0.0)
    half_diag = np.sqrt(2.0**2 + 1.0**2)
    b = box(2.0 + 0.5 * half_diag + 0.9, 1.0 + 0.9, np.pi / 4)
    assert not bool(boxes_overlap(a, b))
    assert bool(boxes_overlap(a, box(2.5, 1.2, np.pi / 4)))


def test_overlap_is_symmetric_and_broadcasts():
    a = box(0.0, 0.0, 0.3)
    others = jnp.stack([box(1.0, 0.5, -0.4), box(8.0, 0.0, 0.0), box(0.0, 2.6, 1.2)])
    ab = boxes_overlap(a[None], others)
    ba = boxes_overlap(others, a[None])
    assert ab.shape == (3,)
    np.testing.assert_array_equal(ab, ba)


def test_corners_are_counter_clockwise_from_front_left():
    c = box_corners(
        jnp.float32(1.0), jnp.float32(2.0), jnp.float32(0.0), jnp.float32(4.0), jnp.float32(2.0)
    )
    np.testing.assert_allclose(c, [[3, 3], [-1, 3], [-1, 1], [3, 1]], atol=1e-6)
