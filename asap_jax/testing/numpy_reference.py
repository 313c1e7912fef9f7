"""NumPy transcriptions of the released ASAP-RL code, for parity tests and SciPy baselines.

Float64, one example per call, written line by line after the original ``planning_model.py``
(300 path samples, ``np.interp``, ``np.cumsum``), independent of :mod:`asap_jax.skills`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["generate", "l1_cost"]


def generate(lat_m: float, yaw_deg: float, v0: float, v1: float, horizon: int = 10) -> np.ndarray:
    """The eight steps of the original ``motion_skill_model`` for one skill.

    Args:
        lat_m: lateral end offset lat1 of the 30-m path in m.
        yaw_deg: end heading yaw1 of the path in degrees.
        v0: current speed in m/s.
        v1: target speed at the end of the 3-s speed cubic in m/s.
        horizon: number of executed 0.1-s steps.

    Returns:
        (horizon + 1, 4) points at t = 0, 0.1, …, 0.1·horizon s with columns
        [x (m), y (m), speed (m/s), yaw_deg (deg)].
    """
    # 1. dynamic_constraint with the horizon in steps.
    v1 = np.clip(v1, v0 - 2 * horizon, v0 + 2 * horizon)
    # 2. path cubic on H = 30 m.
    H = 30.0
    s1 = np.tan(np.deg2rad(yaw_deg))
    c3 = (s1 * H - 2 * lat_m) / H**3
    c2 = (s1 - 3 * c3 * H**2) / (2 * H)
    # 3. 300 samples every 0.1 m, yaw from forward differences, last repeated.
    x = np.arange(300) / 10.0
    y = c2 * x**2 + c3 * x**3
    yaw = np.degrees(np.arctan(np.diff(y) / np.diff(x)))
    yaw = np.append(yaw, yaw[-1])
    # 4. cumulative arc length.
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    # 5. 3-s speed cubic, distance at the executed steps.
    T = 3.0
    b3 = (2 * v0 - 2 * v1) / T**3
    b2 = -1.5 * b3 * T
    t = np.arange(horizon + 1) * 0.1
    dist = v0 * t + b2 * t**3 / 3 + b3 * t**4 / 4
    # 6. clip each increment to [0, 1 m] and re-accumulate.
    s = np.concatenate([[0.0], np.cumsum(np.clip(np.diff(dist), 0.0, 1.0))])
    # 7. interpolate along the arc length.
    px, py, pyaw = np.interp(s, arc, x), np.interp(s, arc, y), np.interp(s, arc, yaw)
    # 8. speed from the forward displacement, last repeated; columns [x, y, speed, yaw_deg].
    speed = np.hypot(np.diff(px), np.diff(py)) * 10.0
    speed = np.append(speed, speed[-1])
    return np.stack([px, py, speed, pyaw], axis=1)


def l1_cost(generated: np.ndarray, window: np.ndarray) -> float:
    """The original recovery's cost Σ‖Δp‖₂ + Σ|Δv| + Σ|Δyaw_deg| over the (K, 4) points.

    Args:
        generated: (K, 4) [x, y, speed, yaw_deg] from :func:`generate`.
        window: (K, 4) the demonstrated window in the same format.

    Returns:
        The cost (m + m/s + deg, summed as in the original).
    """
    d = generated - window
    return float(
        np.linalg.norm(d[:, :2], axis=1).sum() + np.abs(d[:, 2]).sum() + np.abs(d[:, 3]).sum()
    )
