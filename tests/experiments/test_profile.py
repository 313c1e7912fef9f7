"""``experiments.profile``: decisions binned by road completion, the agent's and the expert's."""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax.demos import Demonstrations
from experiments.profile import demo_decisions, format_profiles, speed_profile


def test_decisions_fall_in_their_completion_bins_and_ended_episodes_count_nothing():
    # Two episodes of three decisions; the second ends after its first decision.
    decisions = {
        "speed": np.array([[0.5, 4.0], [6.0, 9.0], [2.0, 9.0]]),
        "completion": np.array([[0.0, 0.05], [0.55, 0.9], [1.0, 0.9]]),
        "alive": np.array([[True, True], [True, False], [True, False]]),
    }
    rows = speed_profile(decisions, bins=2, slow_mps=1.0)
    assert [r["completion_lo"] for r in rows] == [0.0, 0.5]
    # Bin 0: speeds 0.5 and 4.0; bin 1: 6.0 and 2.0 (completion 1 belongs to the last bin).
    assert [r["decisions_per_episode"] for r in rows] == [1.0, 1.0]
    assert rows[0]["mean_speed"] == pytest.approx(2.25) and rows[0]["slow_fraction"] == 0.5
    assert rows[1]["mean_speed"] == pytest.approx(4.0) and rows[1]["slow_fraction"] == 0.0
    empty = speed_profile(decisions, bins=4)[1]  # completion 0.25-0.5: nobody
    assert empty["decisions_per_episode"] == 0.0 and empty["mean_speed"] is None
    table = format_profiles(speed_profile(decisions, bins=4), None).splitlines()
    assert table[2].split("|")[1].split() == ["0.0", "-", "-"]  # the empty bin, 0.25-0.5
    # A diverged decision (NaN speed or completion) falls in no bin and leaves no NaN.
    decisions["speed"][1, 0], decisions["completion"][2, 0] = np.nan, np.inf
    rows = speed_profile(decisions, bins=2)
    assert [r["decisions_per_episode"] for r in rows] == [1.0, 0.0]
    assert rows[1]["mean_speed"] is None and rows[0]["mean_speed"] == pytest.approx(2.25)


class _Ego(NamedTuple):
    speed: jnp.ndarray


class _Scene(NamedTuple):
    ego: _Ego
    route_s: jnp.ndarray


class _Env:
    def metrics(self, scene):
        return {"road_completion": scene.route_s / 100.0}


def test_the_demonstrations_give_one_decision_per_stored_scene_before_their_end():
    # Horizon 10; episode 0 has 31 states (3 decisions), episode 1 has 11 (1 decision).
    speed = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]], np.float32)
    route_s = np.array([[0.0, 20.0, 40.0, 60.0], [0.0, 50.0, 90.0, 99.0]], np.float32)
    demos = Demonstrations(
        states=np.zeros((2, 31, 5), np.float32),
        controls=np.zeros((2, 30, 2), np.float32),
        lengths=np.array([31, 11], np.int32),
        success=np.array([True, False]),
        scenes=_Scene(_Ego(speed), route_s),
        horizon=10,
        metadata={},
    )
    decisions = demo_decisions(_Env(), demos)
    np.testing.assert_array_equal(
        decisions["alive"].T, [[True, True, True, False], [True, False, False, False]]
    )
    np.testing.assert_allclose(decisions["completion"][:, 0], [0.0, 0.2, 0.4, 0.6])
    rows = speed_profile(decisions, bins=2)
    assert [r["decisions_per_episode"] for r in rows] == [2.0, 0.0]
    assert rows[0]["mean_speed"] == pytest.approx((1 + 2 + 3 + 5) / 4)
