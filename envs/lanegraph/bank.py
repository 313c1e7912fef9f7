"""The map bank: a fixed set of generated maps as padded, static-shape device arrays.

``build_bank("roundabout")`` generates ``num_maps`` maps on the host (``generate_maps``: BIG
assembly with overlap rejection, lane graph, routes, validation) and packs them (``pack_bank``)
into a ``MapBank`` whose arrays are stacked over maps and padded to the bank maxima (or to fixed
``pad_*`` sizes, so that banks of both scenarios share shapes). An environment state carries only
``map_id``; every read is ``bank.field[map_id, ...]``.

Fields planned on top of this (built from the same host ``RoadMap``s, padded the same way):
conflict zones per lane pair, traffic spawn slots and per-block quotas, boundary primitives for
out-of-road tests and a pre-rendered BEV road image per map.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import validation
from envs.lanegraph import assembly
from envs.lanegraph.network import MAX_LINKS, RoadMap, build_road_map

Scenario = Literal["roundabout", "intersection"]
SCENARIOS = tuple(assembly.BLOCK_SEQUENCES)
BLOCK_CODES = {"I": 0, "S": 1, "O": 2, "X": 3}
MAX_LANES_PER_ROAD = 6  # X side roads have at most max(lane_counts) lanes for counts ≤ 6
LANE_COUNT_RANGE = (2, 6)  # MetaDrive's 2–3 lanes and ASAP-RL's 4–6
LANE_WIDTH_RANGE_M = (3.0, 4.5)  # MetaDrive's MIN/MAX_LANE_WIDTH
FIRST_ENTRANCE_M = 10.0


@dataclasses.dataclass(frozen=True)
class BankConfig:
    """Settings of a map bank (static: they decide shapes).

    Attributes:
        scenario: "roundabout" (blocks "OSOS") or "intersection" ("XSXS").
        num_maps: maps in the bank (the original uses 5).
        seed: seed of the bank; map i uses ``np.random.default_rng([seed, i])``.
        lane_counts: first-block lane count drawn uniformly per map (ASAP-RL: 4, 5 or 6).
        lane_width_range_m: lane width drawn uniformly per map, (low, high) in m.
        first_block_m: length of the first block in m (ASAP-RL's ``exit_length`` 70).
        ego_spawn_lane: ego lane on road ``>``→``>>``, MetaDrive's index from the left.
        ego_spawn_s_m: ego spawn arc length in m.
        min_lane_length_m: shortest lane allowed in m (longer than one step's travel, so a
            vehicle crosses at most one lane end per step).
        max_block_constructions: block constructions per map before the build gives up.
        pad_lanes, pad_roads, pad_route_roads: fixed padded sizes (None: the bank maxima).
    """

    scenario: Scenario = "roundabout"
    num_maps: int = 5
    seed: int = 0
    lane_counts: tuple[int, ...] = (4, 5, 6)
    lane_width_range_m: tuple[float, float] = (3.0, 4.5)
    first_block_m: float = 70.0
    ego_spawn_lane: int = 2
    ego_spawn_s_m: float = 5.0
    min_lane_length_m: float = 1.0
    max_block_constructions: int = 100
    pad_lanes: int | None = None
    pad_roads: int | None = None
    pad_route_roads: int | None = None

    def __post_init__(self):
        owner = "BankConfig"
        validation.check_choice(owner, "scenario", self.scenario, SCENARIOS)
        validation.check_int(owner, "num_maps", self.num_maps, lo=1)
        validation.check_int(owner, "seed", self.seed, lo=0, hi=2**31 - 1)
        counts = validation.check_int_tuple(owner, "lane_counts", self.lane_counts)
        lo, hi = LANE_COUNT_RANGE
        if not all(lo <= c <= hi for c in counts):
            raise ValueError(
                f"{owner}.lane_counts must hold lane counts in [{lo}, {hi}] (MetaDrive's 2-3 and "
                f"ASAP-RL's 4-6), got {counts}."
            )
        object.__setattr__(self, "lane_counts", counts)
        pair = validation.check_pair(
            owner,
            "lane_width_range_m",
            self.lane_width_range_m,
            lo=LANE_WIDTH_RANGE_M[0],
            hi=LANE_WIDTH_RANGE_M[1],
            unit="m, MetaDrive's lane widths",
        )
        object.__setattr__(self, "lane_width_range_m", pair)
        validation.check_number(
            owner,
            "first_block_m",
            self.first_block_m,
            lo=FIRST_ENTRANCE_M,
            lo_open=True,
            unit="m, longer than the 10-m entrance",
        )
        validation.check_int(
            owner,
            "ego_spawn_lane",
            self.ego_spawn_lane,
            lo=0,
            hi=min(counts) - 1,
            what=f"an integer (MetaDrive's index from the left; the fewest lanes is {min(counts)})",
        )
        validation.check_number(
            owner,
            "ego_spawn_s_m",
            self.ego_spawn_s_m,
            lo=0.0,
            hi=FIRST_ENTRANCE_M,
            hi_open=True,
            unit="m, on the 10-m entrance road",
        )
        validation.check_number(
            owner, "min_lane_length_m", self.min_lane_length_m, lo=0.0, lo_open=True, unit="m"
        )
        validation.check_int(owner, "max_block_constructions", self.max_block_constructions, lo=4)
        for name in ("pad_lanes", "pad_roads", "pad_route_roads"):
            validation.check_int(owner, name, getattr(self, name), lo=1, allow_none=True)


@struct.dataclass
class MapBank:
    """``M`` maps as padded arrays (project frame; m, rad). ``L`` lanes, ``R`` roads and ``Q``
    ego-route roads per map; ids are per map, −1 pads. Lane index 0 is a road's leftmost lane.

    Attributes:
        lane_kind: (M, L) int8, 0 straight, 1 arc, −1 padding.
        lane_geom: (M, L, 6) float32, straight (x0, y0, ux, uy, heading, 0) or arc
            (cx, cy, r, phi0, delta, 0) (``geometry``).
        lane_len: (M, L) float32 lane length in m.
        lane_width: (M, L) float32 lane width in m.
        lane_road, lane_idx, lane_block: (M, L) int32 road id, index in the road (0 = leftmost),
            block index (0 = first block).
        lane_left, lane_right: (M, L) int32 neighbour lane in the same road (idx −1 / +1) or −1.
        lane_succ, lane_pred: (M, L, 3) int32 geometric successors / predecessors (end point =
            start point), −1 padded.
        lane_lines: (M, L, 2) int8 (left, right) line type: 0 none, 1 broken, 2 continuous,
            3 side (curb and sidewalk).
        lane_line_body: (M, L, 2) bool, MetaDrive builds a line body there (lane 0 of a positive
            road: both sides; other lanes: right side; never for type none).
        road_lanes: (M, R, 6) int32 lane ids by index; road_n: (M, R) int32 lane count.
        road_block: (M, R) int32; road_negative: (M, R) bool, MetaDrive's ``is_negative_road``
            (its end node is a "-" node: oncoming carriageways, and X movement roads ending on one).
        road_length: (M, R) float32, length in m of lane int(n/2) (MetaDrive's route length).
        route_next: (M, 2, L) int32 next lane on the route to destination class c (0 = the ego's
            final road, 1 = out at the start), −1 at the destination's end or when unreachable.
        route_lc: (M, 2, L) int8 lane-index step needed before the lane end (+1 right, −1 left).
        dest_road: (M, 2) int32 destination road per class.
        ego_route: (M, Q) int32 route road ids from the spawn road; ego_route_num: (M,) int32.
        ego_route_cum: (M, Q + 1) float32 cumulative route length in m (padded with the total).
        ego_spawn_lane: (M,) int32 lane id; ego_spawn_s: (M,) float32 m.
        final_lane: (M,) int32 rightmost lane of the final road (MetaDrive's arrival lane).
        route_length: (M,) float32, MetaDrive's ``navi_distance`` in m.
        num_lanes, num_roads: (M,) int32 valid lanes / roads.
        map_lane_num: (M,) int32 first-block lane count; map_lane_width: (M,) float32 m.
        block_kind: (M, blocks) int8, 0 I, 1 S, 2 O, 3 X.
    """

    lane_kind: jax.Array
    lane_geom: jax.Array
    lane_len: jax.Array
    lane_width: jax.Array
    lane_road: jax.Array
    lane_idx: jax.Array
    lane_block: jax.Array
    lane_left: jax.Array
    lane_right: jax.Array
    lane_succ: jax.Array
    lane_pred: jax.Array
    lane_lines: jax.Array
    lane_line_body: jax.Array
    road_lanes: jax.Array
    road_n: jax.Array
    road_block: jax.Array
    road_negative: jax.Array
    road_length: jax.Array
    route_next: jax.Array
    route_lc: jax.Array
    dest_road: jax.Array
    ego_route: jax.Array
    ego_route_num: jax.Array
    ego_route_cum: jax.Array
    ego_spawn_lane: jax.Array
    ego_spawn_s: jax.Array
    final_lane: jax.Array
    route_length: jax.Array
    num_lanes: jax.Array
    num_roads: jax.Array
    map_lane_num: jax.Array
    map_lane_width: jax.Array
    block_kind: jax.Array

    @property
    def num_maps(self) -> int:
        return int(self.lane_kind.shape[0])

    @property
    def nbytes(self) -> int:
        """Total size of the arrays in bytes."""
        return sum(int(x.nbytes) for x in jax.tree_util.tree_leaves(self))


def generate_maps(config: BankConfig) -> list[RoadMap]:
    """The bank's maps on the host (project frame, float64), deterministic in ``config.seed``.

    Raises:
        ValueError: a map cannot be assembled within ``max_block_constructions`` or fails its
            validation.
    """
    sequence = assembly.BLOCK_SEQUENCES[config.scenario]
    maps = []
    for i in range(config.num_maps):
        rng = np.random.default_rng([config.seed, i])
        lane_num = int(rng.choice(config.lane_counts))
        width = float(rng.uniform(*config.lane_width_range_m))
        try:
            blocks, _, used = assembly.assemble_map(
                sequence, lane_num, width, config.first_block_m, rng, config.max_block_constructions
            )
        except assembly.AssemblyError as err:
            raise ValueError(
                f"build_bank: map {i} of the {config.scenario} bank (seed {config.seed}): {err}"
            ) from err
        maps.append(
            build_road_map(
                blocks,
                config.scenario,
                config.ego_spawn_lane,
                config.ego_spawn_s_m,
                config.min_lane_length_m,
                used,
            )
        )
    return maps


def _padded(rows: list[np.ndarray], size: int, fill: float, dtype: type) -> np.ndarray:
    """Stack per-map arrays, padding their first axis to ``size``."""
    out = np.full((len(rows), size, *rows[0].shape[1:]), fill, dtype)
    for i, row in enumerate(rows):
        out[i, : row.shape[0]] = row
    return out


def _size(name: str, needed: int, pad: int | None) -> int:
    if pad is None:
        return needed
    if pad < needed:
        raise ValueError(f"BankConfig.{name} = {pad} is too small: this bank needs {needed}.")
    return pad


def pack_bank(maps: list[RoadMap], config: BankConfig) -> MapBank:
    """Stack host maps into a ``MapBank`` padded to the maxima (or the config's ``pad_*``)."""
    L = _size("pad_lanes", max(m.num_lanes for m in maps), config.pad_lanes)
    R = _size("pad_roads", max(m.num_roads for m in maps), config.pad_roads)
    Q = _size("pad_route_roads", max(len(m.ego_route) for m in maps), config.pad_route_roads)
    i32, f32 = np.int32, np.float32

    def lanes(name, fill=-1, dtype=i32):
        return _padded([getattr(m, name) for m in maps], L, fill, dtype)

    def roads(name, fill=-1, dtype=i32):
        return _padded([getattr(m, name) for m in maps], R, fill, dtype)

    def per_class(name, fill, dtype):
        return np.swapaxes(_padded([getattr(m, name).T for m in maps], L, fill, dtype), 1, 2)

    cum = np.stack([np.pad(m.ego_route_cum, (0, Q - len(m.ego_route)), mode="edge") for m in maps])
    arrays = dict(
        lane_kind=lanes("lane_kind", -1, np.int8),
        lane_geom=lanes("lane_geom", 0.0, f32),
        lane_len=lanes("lane_len", 0.0, f32),
        lane_width=lanes("lane_width", 0.0, f32),
        lane_road=lanes("lane_road"),
        lane_idx=lanes("lane_idx"),
        lane_block=lanes("lane_block"),
        lane_left=lanes("lane_left"),
        lane_right=lanes("lane_right"),
        lane_succ=lanes("lane_succ"),
        lane_pred=lanes("lane_pred"),
        lane_lines=lanes("lane_lines", 0, np.int8),
        lane_line_body=lanes("lane_line_body", False, bool),
        road_lanes=roads("road_lanes"),
        road_n=roads("road_n", 0),
        road_block=roads("road_block"),
        road_negative=roads("road_negative", False, bool),
        road_length=roads("road_length", 0.0, f32),
        route_next=per_class("route_next", -1, i32),
        route_lc=per_class("route_lc", 0, np.int8),
        dest_road=np.stack([m.dest_road for m in maps]).astype(i32),
        ego_route=_padded([m.ego_route for m in maps], Q, -1, i32),
        ego_route_num=np.array([len(m.ego_route) for m in maps], i32),
        ego_route_cum=cum.astype(f32),
        ego_spawn_lane=np.array([m.ego_spawn_lane for m in maps], i32),
        ego_spawn_s=np.array([m.ego_spawn_s for m in maps], f32),
        final_lane=np.array([m.final_lane for m in maps], i32),
        route_length=np.array([m.route_length for m in maps], f32),
        num_lanes=np.array([m.num_lanes for m in maps], i32),
        num_roads=np.array([m.num_roads for m in maps], i32),
        map_lane_num=np.array([m.lane_num for m in maps], i32),
        map_lane_width=np.array([m.lane_width_m for m in maps], f32),
        block_kind=np.array([[BLOCK_CODES[b.kind] for b in m.blocks] for m in maps], np.int8),
    )
    assert arrays["lane_succ"].shape[-1] == MAX_LINKS
    assert arrays["road_lanes"].shape[-1] == MAX_LANES_PER_ROAD
    return MapBank(**{k: jnp.asarray(v) for k, v in arrays.items()})


def build_bank(scenario: Scenario = "roundabout", **settings) -> MapBank:
    """Generate and pack a map bank.

    Args:
        scenario: "roundabout" or "intersection".
        **settings: any other ``BankConfig`` field (``num_maps``, ``seed``, ``lane_counts``,
            ``lane_width_range_m``, ...).

    Returns:
        The ``MapBank`` (device arrays).

    Raises:
        ValueError: a bad setting (naming it and what is allowed) or a bank that cannot be built.
    """
    unknown = sorted(set(settings) - {f.name for f in dataclasses.fields(BankConfig)})
    if unknown:
        fields = ", ".join(f.name for f in dataclasses.fields(BankConfig))
        raise ValueError(f"build_bank: unknown setting(s) {unknown}; known: {fields}.")
    config = BankConfig(scenario=scenario, **settings)
    return pack_bank(generate_maps(config), config)
