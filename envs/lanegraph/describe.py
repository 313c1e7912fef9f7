"""Print a map bank's maps, one line each.

``python -m envs.lanegraph.describe --scenario roundabout [--num-maps 5] [--seed 0]``
"""

from __future__ import annotations

import argparse

import numpy as np

from envs.lanegraph.bank import BankConfig, generate_maps, pack_bank
from envs.lanegraph.network import RoadMap, lane_ends


def describe_map(i: int, m: RoadMap) -> str:
    """One line: lanes, roads, route, lane count and width, extent and the blocks' parameters.

    ``O@1(...)`` is a roundabout attached to socket 1 of the previous block (for an O or X:
    0 = right exit, 1 = straight, 2 = left).
    """
    start, end, _, _ = lane_ends(m)
    pts = np.concatenate([start, end])
    extent = pts.max(0) - pts.min(0)
    blocks = []
    for block, socket in zip(m.blocks[1:], _sockets(m), strict=True):
        params = ", ".join(
            f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}" for k, v in block.params.items()
        )
        blocks.append(f"{block.kind}@{socket}({params})")
    return (
        f"map {i}: {m.lane_num} lanes x {m.lane_width_m:.2f} m | {m.num_lanes} lanes, "
        f"{m.num_roads} roads | route {len(m.ego_route)} roads, {m.route_length:.1f} m | extent "
        f"{extent[0]:.0f} x {extent[1]:.0f} m | {m.constructions} constructions | "
        + " ".join(blocks)
    )


def _sockets(m: RoadMap) -> list[int]:
    """Socket index each block after the first attached to."""
    out = []
    for prev, block in zip(m.blocks[:-1], m.blocks[1:], strict=True):
        first_road = next(iter(block.roads.values()))
        starts = [sock[0][1] for sock in prev.sockets]
        out.append(starts.index(first_road.start))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenario", default="roundabout", choices=["roundabout", "intersection"])
    parser.add_argument("--num-maps", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    config = BankConfig(scenario=args.scenario, num_maps=args.num_maps, seed=args.seed)
    maps = generate_maps(config)
    for i, m in enumerate(maps):
        print(describe_map(i, m))
    bank = pack_bank(maps, config)
    print(
        f"bank: lane_geom {tuple(bank.lane_geom.shape)}, road_lanes {tuple(bank.road_lanes.shape)}"
        f", ego_route {tuple(bank.ego_route.shape)}, {bank.nbytes / 1024:.1f} KiB"
    )


if __name__ == "__main__":
    main()
