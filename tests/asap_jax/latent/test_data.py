"""Trajectory datasets: task-agnostic bicycle rollouts and demonstration windows."""

import dataclasses

import jax
import numpy as np
import pytest

from asap_jax.demos import Demonstrations
from asap_jax.latent import data as data_lib
from envs.highway.config import HighwayConfig

VEHICLE = HighwayConfig()
SMALL = data_lib.TaskAgnosticConfig(num_trajectories=256, horizon=10, control_hold_steps=5)


@pytest.fixture(scope="module")
def sampled():
    return data_lib.sample_task_agnostic(jax.random.PRNGKey(0), VEHICLE, SMALL)


def test_same_key_gives_the_same_data_and_another_key_other_data(sampled):
    again = data_lib.sample_task_agnostic(jax.random.PRNGKey(0), VEHICLE, SMALL)
    other = data_lib.sample_task_agnostic(jax.random.PRNGKey(1), VEHICLE, SMALL)
    np.testing.assert_array_equal(np.asarray(sampled.traj), np.asarray(again.traj))
    np.testing.assert_array_equal(np.asarray(sampled.start_speed), np.asarray(again.start_speed))
    assert not np.allclose(np.asarray(sampled.traj), np.asarray(other.traj))


def test_task_agnostic_trajectories_span_the_kinematic_range(sampled):
    traj, v0 = np.asarray(sampled.traj), np.asarray(sampled.start_speed)
    assert traj.shape == (256, 10, 4) and v0.shape == (256,)
    assert np.all(np.isfinite(traj))
    vmax = VEHICLE.ego_max_speed
    assert np.all((v0 >= 0.0) & (v0 <= vmax))
    assert np.all((traj[..., 3] >= 0.0) & (traj[..., 3] <= vmax + 1e-5))
    # Random start speeds and controls cover the range: slow and fast starts, both turn sides.
    assert v0.min() < 1.0 and v0.max() > vmax - 1.0
    assert (traj[:, -1, 2] > 0.3).any() and (traj[:, -1, 2] < -0.3).any()


def test_each_step_moves_by_its_speed_along_its_heading(sampled):
    traj, v0 = np.asarray(sampled.traj), np.asarray(sampled.start_speed)
    dt = VEHICLE.dt
    xy = np.concatenate([np.zeros((traj.shape[0], 1, 2)), traj[..., :2]], axis=1)
    step = np.diff(xy, axis=1)  # (N, T, 2): the bicycle advances v_{k+1} dt along ψ_{k+1}
    np.testing.assert_allclose(np.linalg.norm(step, axis=-1), traj[..., 3] * dt, atol=1e-5)
    moving = traj[..., 3] > 0.1
    direction = np.arctan2(step[..., 1], step[..., 0])
    np.testing.assert_allclose(direction[moving], traj[..., 2][moving], atol=1e-3)
    # Speeds change by at most a_max dt per step, from the start speed on.
    speeds = np.concatenate([v0[:, None], traj[..., 3]], axis=1)
    assert np.all(np.abs(np.diff(speeds, axis=1)) <= VEHICLE.accel_gain * dt + 1e-5)


def test_task_agnostic_config_names_the_bad_field():
    with pytest.raises(ValueError, match="control_hold_steps"):
        data_lib.TaskAgnosticConfig(horizon=10, control_hold_steps=11)
    with pytest.raises(ValueError, match="num_trajectories"):
        data_lib.TaskAgnosticConfig(num_trajectories=0)


def _straight_demos(lengths, horizon, heading=0.7, steps=41):
    """Episodes driving straight along ``heading`` from (3, -2) with speed 2 + 0.1 k m/s."""
    e = len(lengths)
    k = np.arange(steps, dtype=np.float32)
    speed = 2.0 + 0.1 * k
    dist = np.concatenate([[0.0], np.cumsum(speed[1:] * 0.1)])
    states = np.zeros((e, steps, 5), np.float32)
    states[..., 0] = 3.0 + dist * np.cos(heading)
    states[..., 1] = -2.0 + dist * np.sin(heading)
    states[..., 2] = heading
    states[..., 3] = speed
    return Demonstrations(
        states=states,
        controls=np.zeros((e, steps - 1, 2), np.float32),
        lengths=np.asarray(lengths, np.int32),
        success=np.ones(e, bool),
        scenes=None,
        horizon=horizon,
        metadata={},
    )


def test_demo_windows_start_at_skill_boundaries_in_the_ego_frame():
    demos = _straight_demos([41, 26], horizon=5)
    windows = data_lib.demo_windows(demos, horizon=10)
    # Episode 0: starts 0, 5, ..., 30 (start + 10 <= 40); episode 1: 0, 5, 10, 15.
    np.testing.assert_array_equal(windows.episode, [0] * 7 + [1] * 4)
    np.testing.assert_array_equal(windows.index, [*range(7), *range(4)])
    traj, v0 = windows.data.traj, windows.data.start_speed
    assert traj.shape == (11, 10, 4)
    start = windows.index * 5
    np.testing.assert_allclose(v0, 2.0 + 0.1 * start, atol=1e-6)
    # Straight ahead in the ego frame: y = 0, heading 0, x the distance driven since the start.
    np.testing.assert_allclose(traj[..., 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(traj[..., 2], 0.0, atol=1e-6)
    speeds = 2.0 + 0.1 * (start[:, None] + np.arange(1, 11)[None, :])
    np.testing.assert_allclose(traj[..., 0], np.cumsum(speeds * 0.1, axis=1), atol=1e-4)
    np.testing.assert_allclose(traj[..., 3], speeds, atol=1e-5)


def test_demo_windows_of_the_skill_horizon_are_the_demo_segments():
    demos = _straight_demos([41, 33], horizon=10)
    windows = data_lib.demo_windows(demos)
    np.testing.assert_array_equal(windows.episode, [0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(windows.index, [0, 1, 2, 3, 0, 1, 2])
    assert windows.data.traj.shape == (7, 10, 4)


def test_demo_windows_refuse_episodes_too_short_for_one_window():
    demos = _straight_demos([8, 10], horizon=5)
    with pytest.raises(ValueError, match="11 states"):
        data_lib.demo_windows(demos, horizon=10)
    with pytest.raises(ValueError, match="horizon"):
        data_lib.demo_windows(dataclasses.replace(demos, lengths=np.array([41, 41])), horizon=0)
