"""Analytic lane primitives (straight segment, circular arc) and their closed-form lane operations.

A lane is a centreline with a constant width. Its row in a map bank is ``kind`` (int) and
``geom`` (6 floats):

* ``LANE_STRAIGHT``: ``geom = (x0, y0, ux, uy, heading, 0)``, start point (m), unit direction and
  its heading (rad). ``xy(s, d) = p0 + s·u + d·n`` with the left normal ``n = (−uy, ux)``.
* ``LANE_ARC``: ``geom = (cx, cy, r, phi0, delta, 0)``, centre (m), radius (m), start phase (rad)
  and turn sign. ``phi(s) = phi0 + delta·s / r`` and ``xy(s, d) = c + (r − d·delta)·(cos phi,
  sin phi)``, heading ``phi + delta·π/2``. In the project frame ``delta = +1`` turns left
  (counter-clockwise) and ``−1`` turns right.
* ``LANE_PAD``: a padding row (all zeros), evaluated as a straight lane at the origin.

These are MetaDrive 0.2.4's ``StraightLane``/``CircularLane`` formulas. They hold unchanged in
MetaDrive's internal (y-mirrored) frame with its lateral ``l`` and in the project frame with
``d = −l``: mirroring maps ``y → −y``, ``phi → −phi`` and ``delta → −delta`` (``Straight.mirrored``,
``Arc.mirrored``). The functions here are written once over an array module ``xp`` (NumPy on the
host, in float64, for map generation; ``jax.numpy`` for the env) so both sides agree exactly.

Projection onto an arc uses MetaDrive's wrap ``phi0 + wrap_to_pi(phi − phi0)``: the arc
coordinate stays continuous up to half a turn before the start, i.e. just past either end of every
arc in these maps (sweeps are at most 90°).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

LANE_PAD, LANE_STRAIGHT, LANE_ARC = -1, 0, 1
# Lane-line types, MetaDrive's ``LineType`` (side = curb with a sidewalk beyond it).
LINE_NONE, LINE_BROKEN, LINE_CONTINUOUS, LINE_SIDE = 0, 1, 2, 3
GEOM_SIZE = 6  # floats per lane row


def wrap_to_pi(xp: Any, angle: Any) -> Any:
    """MetaDrive's ``wrap_to_pi``: angle in rad mapped to [−π, π)."""
    return xp.mod(angle + math.pi, 2.0 * math.pi) - math.pi


def pose_xp(xp: Any, kind: Any, geom: Any, s: Any, d: Any) -> tuple[Any, Any]:
    """Point and heading at arc length ``s`` and lateral offset ``d`` of one or more lanes.

    Args:
        xp: ``numpy`` or ``jax.numpy``.
        kind: (...) lane kinds.
        geom: (..., 6) lane rows.
        s: (...) arc length along the lane in m (any value: the primitive is extrapolated).
        d: (...) lateral offset in m, positive to the left of the driving direction.

    Returns:
        xy (..., 2) in m and heading (...) in rad (not wrapped).
    """
    arc = kind == LANE_ARC
    g = [geom[..., i] for i in range(GEOM_SIZE)]
    # Straight lane.
    sx = g[0] + s * g[2] - d * g[3]
    sy = g[1] + s * g[3] + d * g[2]
    # Arc (a safe radius keeps the unused branch finite for straight and padding rows).
    r = xp.where(arc, g[2], 1.0)
    delta = g[4]
    phi = g[3] + delta * s / r
    rad = r - d * delta
    ax = g[0] + rad * xp.cos(phi)
    ay = g[1] + rad * xp.sin(phi)
    xy = xp.stack([xp.where(arc, ax, sx), xp.where(arc, ay, sy)], axis=-1)
    heading = xp.where(arc, phi + delta * (0.5 * math.pi), g[4])
    return xy, heading


def heading_xp(xp: Any, kind: Any, geom: Any, s: Any) -> Any:
    """Lane heading (rad, not wrapped) at arc length ``s`` (m); shapes as ``pose_xp``."""
    arc = kind == LANE_ARC
    r = xp.where(arc, geom[..., 2], 1.0)
    delta = geom[..., 4]
    return xp.where(arc, geom[..., 3] + delta * s / r + delta * (0.5 * math.pi), geom[..., 4])


def project_xp(xp: Any, kind: Any, geom: Any, xy: Any) -> tuple[Any, Any]:
    """Lane coordinates (s, d) in m of world points, MetaDrive's ``local_coordinates``.

    Args:
        xp: ``numpy`` or ``jax.numpy``.
        kind: (...) lane kinds.
        geom: (..., 6) lane rows.
        xy: (..., 2) world points in m.

    Returns:
        s (...) and d (...) in m; ``pose_xp(kind, geom, s, d)`` gives ``xy`` back.
    """
    arc = kind == LANE_ARC
    qx = xy[..., 0] - geom[..., 0]
    qy = xy[..., 1] - geom[..., 1]
    # Straight lane.
    ux, uy = geom[..., 2], geom[..., 3]
    ss = qx * ux + qy * uy
    sd = -qx * uy + qy * ux
    # Arc.
    r = xp.where(arc, geom[..., 2], 1.0)
    phi0, delta = geom[..., 3], geom[..., 4]
    dphi = wrap_to_pi(xp, xp.arctan2(qy, qx) - phi0)
    a_s = delta * dphi * r
    a_d = delta * (r - xp.hypot(qx, qy))
    return xp.where(arc, a_s, ss), xp.where(arc, a_d, sd)


# --------------------------------------------------------------------------------------------
# JAX lane operations on a map bank (every read is ``bank.field[map_id, lane]``).


def lane_pose(
    bank: Any, map_id: jax.typing.ArrayLike, lane: jax.typing.ArrayLike, s: jax.Array, d: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """World pose of the point (s, d) of lane ``lane`` of map ``map_id``.

    Args:
        bank: a ``MapBank``.
        map_id: () int, the map.
        lane: () int, lane id within the map.
        s: () arc length in m.
        d: () lateral offset in m (positive to the left).

    Returns:
        xy (2,) in m and heading () in rad wrapped to [−π, π). Broadcasts over leading dims.
    """
    kind = bank.lane_kind[map_id, lane]
    geom = bank.lane_geom[map_id, lane]
    xy, heading = pose_xp(jnp, kind, geom, s, d)
    return xy, wrap_to_pi(jnp, heading)


def lane_heading(
    bank: Any, map_id: jax.typing.ArrayLike, lane: jax.typing.ArrayLike, s: jax.Array
) -> jax.Array:
    """Heading (rad, wrapped to [−π, π)) of lane ``lane`` of map ``map_id`` at arc length s (m)."""
    kind = bank.lane_kind[map_id, lane]
    geom = bank.lane_geom[map_id, lane]
    return wrap_to_pi(jnp, heading_xp(jnp, kind, geom, s))


def lane_project(
    bank: Any, map_id: jax.typing.ArrayLike, lane: jax.typing.ArrayLike, xy: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Lane coordinates of the world point ``xy`` (2,) in m: (s, d) in m, each ()."""
    kind = bank.lane_kind[map_id, lane]
    geom = bank.lane_geom[map_id, lane]
    return project_xp(jnp, kind, geom, xy)


# --------------------------------------------------------------------------------------------
# Host-side primitives (float64), used by the block builders.


@dataclasses.dataclass(frozen=True)
class Straight:
    """A straight lane centreline from ``start`` to ``end`` (m), as MetaDrive's ``StraightLane``."""

    start: tuple[float, float]
    end: tuple[float, float]

    @property
    def length(self) -> float:
        """Length in m."""
        return math.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1])

    @property
    def direction(self) -> np.ndarray:
        """(2,) unit direction."""
        return (np.asarray(self.end) - np.asarray(self.start)) / self.length

    @property
    def lateral(self) -> np.ndarray:
        """(2,) MetaDrive's ``direction_lateral = (−dir_y, dir_x)``."""
        u = self.direction
        return np.array([-u[1], u[0]])

    def position(self, s: float, lateral: float) -> np.ndarray:
        """(2,) point at arc length ``s`` and lateral offset ``lateral`` (m)."""
        return np.asarray(self.start) + s * self.direction + lateral * self.lateral

    def heading_at(self, s: float) -> float:
        """Heading in rad."""
        u = self.direction
        return math.atan2(u[1], u[0])

    def shifted(self, lateral: float) -> Straight:
        """The parallel lane ``lateral`` m to the side (MetaDrive's lateral sign)."""
        return Straight(_pt(self.position(0.0, lateral)), _pt(self.position(self.length, lateral)))

    def extended(self, length: float) -> Straight:
        """MetaDrive's ``ExtendStraightLane``: the straight continuing this one by ``length`` m."""
        return Straight(self.end, _pt(self.position(self.length + length, 0.0)))

    def mirrored(self) -> Straight:
        """The same lane with y negated (MetaDrive internal frame <-> project frame)."""
        return Straight((self.start[0], -self.start[1]), (self.end[0], -self.end[1]))

    def row(self) -> tuple[int, np.ndarray]:
        """(kind, geom (6,)) of this lane."""
        u = self.direction
        return LANE_STRAIGHT, np.array([*self.start, u[0], u[1], self.heading_at(0.0), 0.0])


@dataclasses.dataclass(frozen=True)
class Arc:
    """A circular lane centreline, as MetaDrive's ``CircularLane``.

    Attributes:
        center: (x, y) in m.
        radius: m.
        phi0, phi1: start and end phase in rad.
        delta: +1 or −1; ``phi(s) = phi0 + delta·s / radius`` (MetaDrive's ``direction``, +1 for
            ``clockwise=True`` in its internal frame).
    """

    center: tuple[float, float]
    radius: float
    phi0: float
    phi1: float
    delta: int

    @property
    def length(self) -> float:
        """Length in m."""
        return self.radius * (self.phi1 - self.phi0) * self.delta

    def position(self, s: float, lateral: float) -> np.ndarray:
        """(2,) point at arc length ``s`` and lateral offset ``lateral`` (m)."""
        phi = self.delta * s / self.radius + self.phi0
        rad = self.radius - lateral * self.delta
        return np.asarray(self.center) + rad * np.array([math.cos(phi), math.sin(phi)])

    def heading_at(self, s: float) -> float:
        """Heading in rad (not wrapped)."""
        return self.delta * s / self.radius + self.phi0 + self.delta * math.pi / 2

    def with_radius(self, radius: float) -> Arc:
        """The concentric lane with radius ``radius`` (m), same phases."""
        return dataclasses.replace(self, radius=radius)

    def mirrored(self) -> Arc:
        """The same lane with y negated (MetaDrive internal frame <-> project frame)."""
        return Arc(
            (self.center[0], -self.center[1]), self.radius, -self.phi0, -self.phi1, -self.delta
        )

    def row(self) -> tuple[int, np.ndarray]:
        """(kind, geom (6,)) of this lane."""
        return LANE_ARC, np.array([*self.center, self.radius, self.phi0, float(self.delta), 0.0])


Lane = Straight | Arc


def _pt(p: np.ndarray) -> tuple[float, float]:
    return float(p[0]), float(p[1])
