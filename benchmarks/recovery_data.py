"""Segments for the skill recovery benchmark, from three sources (see :mod:`benchmarks.recovery`).

All segments are T = ``HORIZON`` steps of ``DT`` s in the ego frame of their start state, columns
[x (m), y (m), heading (rad), speed (m/s)], with the start speed v0 (m/s) and acceleration
a0 (m/s²) beside them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from asap_jax import skills

__all__ = [
    "DT",
    "HORIZON",
    "generator_segments",
    "lane_change_segments",
    "to_reference_windows",
    "traffic_segments",
]

HORIZON = 10  # steps per segment
DT = 0.1  # s per step


def _lane_change_track(rng: np.random.Generator, num_steps: int) -> np.ndarray:
    """One synthetic lane-change track (num_steps, 4) [x, y, heading, speed] in the world frame."""
    t = np.arange(num_steps) * DT
    base = rng.uniform(1.0, 9.5)
    speed = base + rng.uniform(0.0, 2.0) * np.sin(rng.uniform(0.2, 1.2) * t + rng.uniform(0, 6))
    speed = np.clip(speed, 0.0, 10.0)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * DT)])
    offset = rng.choice([-1.0, 1.0]) * rng.uniform(2.5, 4.0)  # one lane, m
    centre = rng.uniform(0.2, 0.8) * s[-1]
    width = rng.uniform(2.0, 8.0)  # m of travel over which most of the change happens
    lateral = offset / (1.0 + np.exp(-(s - centre) / width))
    xy = np.stack([s, lateral], axis=1) + rng.normal(0.0, 0.02, (num_steps, 2))
    heading0 = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(heading0), -np.sin(heading0)], [np.sin(heading0), np.cos(heading0)]])
    xy = xy @ rot.T + rng.uniform(-200.0, 200.0, 2)
    vel = np.gradient(xy, DT, axis=0)
    heading = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    return np.concatenate([xy, heading[:, None], np.linalg.norm(vel, axis=1)[:, None]], axis=1)


def lane_change_segments(rng: np.random.Generator, num: int) -> dict[str, np.ndarray]:
    """``num`` ego-frame segments (num, T, 4) with v0, a0 from synthetic lane changes."""
    per_track = 10
    tracks = np.stack(
        [_lane_change_track(rng, per_track * HORIZON + 1) for _ in range(-(-num // per_track))]
    ).astype(np.float32)
    cut = jax.vmap(lambda w: skills.segment_demonstration(w, HORIZON, DT))
    segments, v0, a0, _ = cut(jnp.asarray(tracks))
    return {
        "segments": np.asarray(segments).reshape(-1, HORIZON, 4)[:num],
        "v0": np.asarray(v0).reshape(-1)[:num],
        "a0": np.asarray(a0).reshape(-1)[:num],
    }


def generator_segments(key: jax.Array, space: skills.SkillSpace, num: int) -> dict:
    """``num`` exact skills from uniformly random θ, v0 ∈ [0, 10] m/s, a0 ∈ [−2, 2] m/s²."""
    k_u, k_v, k_a = jax.random.split(key, 3)
    action = jax.random.uniform(k_u, (num, 4), minval=-1.0, maxval=1.0)
    theta = jax.vmap(lambda a: skills.to_physical(space, a))(action)
    v0 = jax.random.uniform(k_v, (num,), minval=0.0, maxval=10.0)
    a0 = jax.random.uniform(k_a, (num,), minval=-2.0, maxval=2.0)
    traj = jax.jit(jax.vmap(lambda t, v, a: skills.generate(space, t, v, a)))(theta, v0, a0)
    return {
        "segments": np.asarray(traj[..., :4]),
        "v0": np.asarray(v0),
        "a0": np.asarray(a0),
    }


def traffic_segments(key: jax.Array, num: int, num_episodes: int) -> tuple[dict | None, str]:
    """Segments of rule-driven traffic tracks from ``envs.make("highway")``, if available."""
    try:
        import envs

        env, params = envs.make("highway")
    except Exception as err:  # the environment is optional for this benchmark
        return None, f"envs.make('highway') unavailable: {type(err).__name__}: {err}"

    steps = 20 * HORIZON + 1

    def rollout(episode_key):
        reset_key, step_key = jax.random.split(episode_key)
        _, state = env.reset(reset_key, params)

        def body(state, k):
            _, state, *_ = env.step(k, state, jnp.zeros(2), params)
            t = state.traffic
            return state, (jnp.stack([t.x, t.y, t.heading, t.speed], axis=-1), t.valid)

        t0 = state.traffic
        first = (jnp.stack([t0.x, t0.y, t0.heading, t0.speed], axis=-1), t0.valid)
        _, (states, valid) = jax.lax.scan(body, state, jax.random.split(step_key, steps - 1))
        states = jnp.concatenate([first[0][None], states])
        valid = jnp.concatenate([first[1][None], valid])
        return states, valid  # (steps, N, 4), (steps, N)

    try:
        states, valid = jax.jit(jax.vmap(rollout))(jax.random.split(key, num_episodes))
    except Exception as err:
        return None, f"highway rollout failed: {type(err).__name__}: {err}"
    states = np.asarray(states).transpose(0, 2, 1, 3).reshape(-1, steps, 4)  # (E·N, steps, 4)
    valid = np.asarray(valid).transpose(0, 2, 1).reshape(-1, steps)
    cut = jax.vmap(lambda w: skills.segment_demonstration(w, HORIZON, DT))
    segments, v0, a0, _ = cut(jnp.asarray(states, jnp.float32))
    num_windows = (steps - 1) // HORIZON
    idx = np.arange(num_windows)[:, None] * HORIZON + np.arange(HORIZON + 1)[None, :]
    ok = valid[:, idx].all(axis=-1).reshape(-1)  # window valid from its start to its end
    segments = np.asarray(segments).reshape(-1, HORIZON, 4)[ok]
    v0, a0 = np.asarray(v0).reshape(-1)[ok], np.asarray(a0).reshape(-1)[ok]
    moving = np.abs(segments[:, -1, :2]).sum(-1) > 0.0
    segments, v0, a0 = segments[moving], v0[moving], a0[moving]
    if len(segments) == 0:
        return None, "highway rollout produced no valid traffic windows"
    rng = np.random.default_rng(0)
    pick = rng.choice(len(segments), size=min(num, len(segments)), replace=False)
    note = f"{len(segments)} valid traffic windows from {num_episodes} episodes, used {len(pick)}"
    return {"segments": segments[pick], "v0": v0[pick], "a0": a0[pick]}, note


def to_reference_windows(segments: np.ndarray, v0: np.ndarray) -> np.ndarray:
    """(M, T, 4) ego-frame [x, y, heading, speed] -> (M, T + 1, 4) [x, y, speed, yaw_deg]."""
    start = np.stack([np.zeros_like(v0), np.zeros_like(v0), v0, np.zeros_like(v0)], axis=-1)[
        :, None
    ]
    body = np.stack(
        [segments[..., 0], segments[..., 1], segments[..., 3], np.degrees(segments[..., 2])],
        axis=-1,
    )
    return np.concatenate([start, body], axis=1).astype(np.float32)
