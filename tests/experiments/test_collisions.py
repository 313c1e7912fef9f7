"""``experiments.collisions``: each collision's scene in the ego's frame, counted by kind."""

from types import SimpleNamespace

import numpy as np
import pytest

from experiments.collisions import collision_records, summarise_collisions


def _scene():
    """Four episodes; the ego at the origin heading north (+y) at 6 m/s."""
    f = np.float32
    ego = SimpleNamespace(
        x=np.zeros(4, f), y=np.zeros(4, f), heading=np.full(4, np.pi / 2, f), speed=np.full(4, 6, f)
    )
    # Per episode two slots: a vehicle 5 m north (ahead), one 3 m west (to the ego's left).
    traffic = SimpleNamespace(
        x=np.tile(np.array([[0.0, -3.0]], f), (4, 1)),
        y=np.tile(np.array([[5.0, 0.0]], f), (4, 1)),
        heading=np.tile(np.array([[np.pi / 2, np.pi / 2 + 0.3]], f), (4, 1)),
        speed=np.tile(np.array([[4.0, 2.0]], f), (4, 1)),
        valid=np.array([[True, False], [False, True], [True, True], [False, False]]),
    )
    state = SimpleNamespace(
        ego=ego,
        traffic=traffic,
        crashed=np.array([True, True, False, True]),
        step=np.array([23, 30, 41, 7]),
    )
    per_episode = {"collision": np.array([1.0, 1.0, 0.0, 1.0], np.float32)}
    return state, per_episode


def test_every_collision_is_described_in_the_egos_frame():
    state, per_episode = _scene()
    ahead, beside, alone = collision_records(state, per_episode, horizon=10, seed=2)
    assert (ahead["seed"], ahead["episode"], ahead["kind"]) == (2, 0, "crash")
    assert ahead["step_in_skill"] == 3 and ahead["ego_speed"] == 6.0
    assert ahead["other_x"] == pytest.approx(5.0, abs=1e-5)
    assert ahead["other_y"] == pytest.approx(0.0, abs=1e-5)
    assert (ahead["other_side"], ahead["other_speed"]) == ("ahead", 4.0)
    assert beside["step_in_skill"] == 10  # the skill's last step
    assert beside["other_y"] == pytest.approx(3.0, abs=1e-5)  # west of a northbound ego: left
    assert beside["other_side"] == "beside"
    assert beside["other_heading"] == pytest.approx(0.3, abs=1e-5)
    # Episode 2 did not collide; episode 3 had no vehicle on the map.
    assert alone["episode"] == 3 and alone["other_side"] is None and alone["other_x"] is None


def test_non_finite_poses_give_records_without_nan():
    import json

    state, per_episode = _scene()
    state.traffic.x[0, 0] = np.nan  # episode 0: the vehicle ahead has no pose; none other seen
    state.traffic.y[2, 1] = np.inf  # episode 2 did not collide
    state.ego.x[1], state.ego.speed[3] = np.nan, np.nan  # episode 1: the ego itself
    records = collision_records(state, per_episode, horizon=10)
    assert [r["other_side"] for r in records] == [None, None, None]
    assert records[2]["ego_speed"] is None and records[0]["ego_speed"] == 6.0
    json.dumps(records, allow_nan=False)  # strict JSON: no NaN or inf anywhere
    counts = summarise_collisions(records, episodes=4, horizon=10)
    json.dumps(counts, allow_nan=False)
    assert counts["crashes"] == 3 and counts["crash_median_ego_speed"] is None


def test_the_summary_counts_kinds_sides_and_steps():
    state, per_episode = _scene()
    state.crashed[1] = False  # off the road instead
    records = collision_records(state, per_episode, horizon=10)
    counts = summarise_collisions(records, episodes=4, horizon=10)
    assert (counts["collisions"], counts["crashes"], counts["out_of_road"]) == (3, 2, 1)
    assert (counts["crash_other_ahead"], counts["crash_other_beside"]) == (1, 0)
    assert counts["crash_median_ego_speed"] == 6.0 and counts["crash_median_other_speed"] == 4.0
    assert counts["crash_step_in_skill"] == [0, 0, 1, 0, 0, 0, 1, 0, 0, 0]
    assert summarise_collisions([], episodes=4, horizon=10)["crash_median_ego_speed"] is None


def test_a_lane_graph_scene_is_read_as_the_highways():
    import jax

    import envs

    env, params = envs.make("intersection")
    states = jax.device_get(
        jax.vmap(env.reset_state, (0, None))(jax.random.split(jax.random.key(0), 2), params)
    )
    (record,) = collision_records(states, {"collision": np.array([1.0, 0.0])}, horizon=10)
    assert record["episode"] == 0 and record["kind"] == "out_of_road"
    assert record["other_side"] in ("ahead", "behind", "beside")
    assert np.isfinite([record["other_x"], record["other_y"], record["other_speed"]]).all()
