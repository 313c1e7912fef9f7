"""Where an agent's collisions happen: the scene at the end of every episode that ended in one.

``collision_records`` reads the final states of ``asap_jax.acting.evaluate(...,
final_states=True)`` and describes each collision by the ego's speed, how far into its last
skill it came, and the nearest traffic vehicle in the ego's frame (x forward, y left, m): where
it was, how fast it drove and how it was turned. ``summarise_collisions`` counts them by kind
and by where that vehicle was. It works on every scenario (the highway's and the lane-graph
scenes both keep world poses of the ego and the traffic).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def collision_records(
    final_state: Any, per_episode: dict[str, np.ndarray], horizon: int, seed: int = 0
) -> list[dict[str, Any]]:
    """One record per episode that ended in a crash or off the road.

    Args:
        final_state: the episodes' final states (leaves (E, ...), host or device arrays).
        per_episode: `evaluate`'s per-episode metrics ((E,) arrays with ``collision``).
        horizon: simulation steps per skill (to tell how far into its last skill the ego came).
        seed: the seed the episodes belong to (copied into the records).

    Returns:
        Records with ``seed``, ``episode``, ``kind`` ("crash" or "out_of_road"), ``step`` (the
        episode's simulation steps), ``step_in_skill`` (1..horizon), ``ego_speed`` (m/s) and,
        for the nearest valid vehicle, ``other_x``, ``other_y`` (ego frame, m), ``other_speed``
        (m/s), ``other_heading`` (rad, relative to the ego's) and ``other_side`` ("ahead",
        "behind" or "beside"); None where no vehicle was on the map, and for a value (or a
        vehicle) that is not finite: a scene with NaN poses gives a record, never a NaN.
    """
    ego, traffic = final_state.ego, final_state.traffic
    ex, ey, eh = (np.asarray(a, np.float64) for a in (ego.x, ego.y, ego.heading))
    tx, ty = np.asarray(traffic.x, np.float64), np.asarray(traffic.y, np.float64)
    valid = np.asarray(traffic.valid, bool)
    cos, sin = np.cos(eh)[:, None], np.sin(eh)[:, None]
    rel_x = cos * (tx - ex[:, None]) + sin * (ty - ey[:, None])
    rel_y = -sin * (tx - ex[:, None]) + cos * (ty - ey[:, None])
    # A vehicle whose pose (or the ego's) is not finite has no place in the ego's frame.
    seen = valid & np.isfinite(rel_x) & np.isfinite(rel_y)
    nearest = np.argmin(np.where(seen, np.hypot(rel_x, rel_y), np.inf), axis=1)
    crashed = np.asarray(final_state.crashed, bool)
    steps = np.asarray(final_state.step, np.int64)
    records = []
    for e in np.flatnonzero(np.asarray(per_episode["collision"]) > 0.5):
        j = int(nearest[e])
        record: dict[str, Any] = {
            "seed": int(seed),
            "episode": int(e),
            "kind": "crash" if crashed[e] else "out_of_road",
            "step": int(steps[e]),
            "step_in_skill": int((steps[e] - 1) % horizon + 1),
            "ego_speed": _finite_or_none(ego.speed[e]),
        }
        if seen[e].any():
            x, y = float(rel_x[e, j]), float(rel_y[e, j])
            turn = float(traffic.heading[e, j]) - float(eh[e])
            record.update(
                other_x=x,
                other_y=y,
                other_speed=_finite_or_none(traffic.speed[e, j]),
                other_heading=_finite_or_none((turn + np.pi) % (2 * np.pi) - np.pi),
                other_side="ahead" if x > abs(y) else "behind" if -x > abs(y) else "beside",
            )
        else:
            record.update(
                other_x=None, other_y=None, other_speed=None, other_heading=None, other_side=None
            )
        records.append(record)
    return records


def _finite_or_none(value: Any) -> float | None:
    """``value`` as a float, or None where it is NaN or infinite (JSON has no such numbers)."""
    value = float(value)
    return value if np.isfinite(value) else None


def summarise_collisions(
    records: list[dict[str, Any]], episodes: int, horizon: int
) -> dict[str, Any]:
    """Counts of ``collision_records`` over ``episodes`` evaluated episodes.

    Returns:
        ``episodes``, ``collisions``, ``crashes``, ``out_of_road``; for the crashes, how many had
        the nearest vehicle ahead, behind or beside (``crash_other_<side>``), the median ego and
        other speeds (m/s, None without crashes) and ``crash_step_in_skill``: crashes per step
        1..horizon of the last skill.
    """
    crashes = [r for r in records if r["kind"] == "crash"]
    seen = [r for r in crashes if r["other_speed"] is not None and r["ego_speed"] is not None]
    out: dict[str, Any] = {
        "episodes": int(episodes),
        "collisions": len(records),
        "crashes": len(crashes),
        "out_of_road": len(records) - len(crashes),
    }
    for side in ("ahead", "behind", "beside"):
        out[f"crash_other_{side}"] = sum(r["other_side"] == side for r in crashes)
    for who in ("ego", "other"):
        speeds = [r[f"{who}_speed"] for r in seen]
        out[f"crash_median_{who}_speed"] = float(np.median(speeds)) if speeds else None
    counts = np.bincount([r["step_in_skill"] for r in crashes], minlength=horizon + 1)
    out["crash_step_in_skill"] = [int(c) for c in counts[1 : horizon + 1]]
    return out
