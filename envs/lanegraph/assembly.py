"""Map assembly: MetaDrive 0.2.4's BIG block-sequence loop with overlap rejection, on our own RNG.

A map is the first block followed by the scenario's block sequence ("OSOS" for the roundabout,
"XSXS" for the intersection, ASAP-RL's settings). Each new block attaches to a uniformly drawn
socket of the previous block and draws its parameters from MetaDrive's ranges. If it overlaps the
blocks already placed (``check_lane_on_road``: its probe lanes sampled every metre, 3.6 m + w/2
beyond their outer edge, fall inside an existing lane), it is re-sampled; after ``MAX_TRIAL``
tries BIG backtracks and re-samples the previous block. All in MetaDrive's internal frame.
"""

from __future__ import annotations

import numpy as np

from envs.lanegraph import builders
from envs.lanegraph.builders import Block, RoadKey, RoadSpec
from envs.lanegraph.geometry import pose_xp, project_xp

MAX_TRIAL = 2  # BIG.MAX_TRIAL: constructions of one block before backtracking
BLOCK_SEQUENCES = {"roundabout": "OSOS", "intersection": "XSXS"}

# MetaDrive's BlockParameterSpace ranges.
STRAIGHT_LENGTH_M = (40.0, 80.0)
ROUNDABOUT_RADIUS_EXIT_M = (5.0, 15.0)
ROUNDABOUT_RADIUS_INNER_M = (15.0, 45.0)


class AssemblyError(ValueError):
    """A map could not be assembled within the construction budget."""


def sample_block(
    kind: str,
    index: int,
    roads: dict[RoadKey, RoadSpec],
    socket: tuple[RoadKey, RoadKey],
    rng: np.random.Generator,
) -> Block:
    """Build one block of type ``kind`` at ``socket`` with parameters drawn from ``rng``."""
    if kind == "S":
        return builders.straight_block(roads, socket, index, rng.uniform(*STRAIGHT_LENGTH_M))
    if kind == "O":
        radius_exit = rng.uniform(*ROUNDABOUT_RADIUS_EXIT_M)
        radius_inner = rng.uniform(*ROUNDABOUT_RADIUS_INNER_M)
        return builders.roundabout_block(roads, socket, index, radius_exit, radius_inner)
    if kind == "X":
        change, direction = (int(v) for v in rng.integers(0, 2, size=2))
        return builders.intersection_block(roads, socket, index, change, direction)
    raise ValueError(f"unknown block type {kind!r}; known: 'S', 'O', 'X'.")


def lane_table(roads: list[RoadSpec]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Packed lanes of ``roads``: kind (L,), geom (L, 6), length (L,) and width (L,), in m."""
    rows = [lane.row() for road in roads for lane in road.lanes]
    kind = np.array([k for k, _ in rows], np.int64)
    geom = np.array([g for _, g in rows], np.float64).reshape(-1, 6)
    length = np.array([lane.length for road in roads for lane in road.lanes], np.float64)
    width = np.array([road.width for road in roads for _ in road.lanes], np.float64)
    return kind, geom, length, width


def overlaps(block: Block, placed: list[Block]) -> bool:
    """MetaDrive's ``check_lane_on_road`` over the block's probes against every placed lane.

    A probe ``(lane, lateral)`` is sampled at s = 1, 2, ... < int(length) m; a sample overlaps
    when it lies on an existing lane: |l| ≤ w/2 and 0 ≤ s ≤ length.
    """
    points = []
    for lane, lateral in block.probes:
        s = np.arange(1, int(lane.length), dtype=np.float64)
        kind, geom = lane.row()
        xy, _ = pose_xp(
            np, np.full(s.shape, kind), np.broadcast_to(geom, (*s.shape, 6)), s, lateral
        )
        points.append(xy)
    if not points:
        return False
    pts = np.concatenate(points)  # (P, 2)
    kind, geom, length, width = lane_table([r for b in placed for r in b.roads.values()])
    s, lat = project_xp(np, kind[None, :], geom[None, :, :], pts[:, None, :])  # (P, L)
    on = (np.abs(lat) <= width / 2.0) & (s >= 0.0) & (s <= length)
    return bool(on.any())


def assemble_map(
    sequence: str,
    num_lanes: int,
    lane_width: float,
    first_block_m: float,
    rng: np.random.Generator,
    max_constructions: int,
) -> tuple[list[Block], list[tuple[RoadKey, RoadKey] | None], int]:
    """BIG's loop for one map.

    Args:
        sequence: block types after the first block, e.g. "OSOS".
        num_lanes: lanes of the first block.
        lane_width: lane width in m.
        first_block_m: length of the first block in m.
        rng: the map's random generator.
        max_constructions: block constructions allowed before giving up.

    Returns:
        the blocks (first block first), the socket each block attached to (None for the first)
        and the number of constructions used.

    Raises:
        AssemblyError: no overlap-free map within ``max_constructions`` constructions.
    """
    first = builders.first_block(num_lanes, lane_width, first_block_m)
    placed, sockets, trials = [first], [None], [MAX_TRIAL]
    roads: dict[RoadKey, RoadSpec] = dict(first.roads)
    pending: list | None = None  # [socket, trials so far] of the block being placed
    constructions = 0
    while len(placed) <= len(sequence):
        if pending is None:
            prev = placed[-1]
            pending = [prev.sockets[int(rng.integers(len(prev.sockets)))], 0]
        socket, tried = pending
        if tried >= MAX_TRIAL:
            if len(placed) == 1:  # BIG would re-sample the first block: start block 1 afresh
                pending = None
                continue
            # Backtrack: drop the previous block and re-sample it at its own socket.
            gone = placed.pop()
            for key in gone.roads:
                del roads[key]
            pending = [sockets.pop(), trials.pop()]
            continue
        if constructions >= max_constructions:
            raise AssemblyError(
                f"no overlap-free '{sequence}' map after {constructions} block constructions "
                f"(max_block_constructions); raise it or use another seed."
            )
        constructions += 1
        pending[1] += 1
        block = sample_block(sequence[len(placed) - 1], len(placed), roads, socket, rng)
        if overlaps(block, placed):
            continue
        placed.append(block)
        sockets.append(socket)
        trials.append(pending[1])
        roads.update(block.roads)
        pending = None
    _drop_used_respawn_roads(placed, sockets)
    return placed, sockets, constructions


def _drop_used_respawn_roads(blocks: list[Block], sockets: list) -> None:
    """``Roundabout/InterSection.get_socket``: the arm the next block uses spawns no traffic."""
    for block, socket in zip(blocks[:-1], sockets[1:], strict=True):
        if socket[1] in block.respawn_roads:
            block.respawn_roads.remove(socket[1])
