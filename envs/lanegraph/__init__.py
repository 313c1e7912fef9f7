"""Lane-graph road networks: MetaDrive 0.2.4's roundabout ("OSOS") and intersection ("XSXS") maps.

Maps are generated on the host in NumPy (``generate_maps``: MetaDrive's block builders and BIG
assembly with overlap rejection, on our own RNG) and packed into a ``MapBank`` of padded,
static-shape arrays (``build_bank``). Lane operations are closed-form JAX functions.

**Frame and units.** The project frame: right-handed x/y in m, headings in rad counter-clockwise
from +x, lateral offset ``d`` positive to the left of a lane's driving direction. MetaDrive's
internal frame is this one mirrored in y; the builders work in it (so its numbers can be checked
directly) and every lane is mirrored once when the map is flattened. Traffic drives on the right
and roundabouts turn counter-clockwise.

**Lanes and roads.** A road is a set of parallel lanes between two MetaDrive nodes. Lane ids run
per map; ``lane_idx`` is MetaDrive's index within the road, **0 = leftmost** (next to the yellow
centre line), n − 1 = rightmost (next to the curb). ``lane_left``/``lane_right`` are the
neighbours at index −1/+1. A lane is a straight segment or a circular arc (``geometry``).

**Use under jit/vmap.** Keep one ``MapBank`` (a pytree of device arrays) outside the per-env state
and give each env a ``map_id``; every read is ``bank.field[map_id, ...]``::

    bank = build_bank("roundabout", num_maps=5, seed=0)
    xy, heading = lane_pose(bank, map_id, lane, s, d)           # one vehicle
    poses = jax.vmap(lane_pose, in_axes=(None, 0, 0, 0, 0))(bank, map_ids, lanes, s, d)

Never ``tree_map(lambda x: x[map_id], bank)`` inside a vmapped function: that materialises a copy
of the map per env.
"""

from envs.lanegraph.bank import (
    BankConfig,
    MapBank,
    build_bank,
    generate_maps,
    pack_bank,
)
from envs.lanegraph.geometry import (
    LANE_ARC,
    LANE_PAD,
    LANE_STRAIGHT,
    LINE_BROKEN,
    LINE_CONTINUOUS,
    LINE_NONE,
    LINE_SIDE,
    lane_heading,
    lane_pose,
    lane_project,
)
from envs.lanegraph.network import RoadMap
from envs.lanegraph.raster import (
    RoadImages,
    render_road_images,
    road_channel,
    road_layers,
    road_layers_analytic,
)

__all__ = [
    "LANE_ARC",
    "LANE_PAD",
    "LANE_STRAIGHT",
    "LINE_BROKEN",
    "LINE_CONTINUOUS",
    "LINE_NONE",
    "LINE_SIDE",
    "BankConfig",
    "MapBank",
    "RoadImages",
    "RoadMap",
    "build_bank",
    "generate_maps",
    "lane_heading",
    "lane_pose",
    "lane_project",
    "pack_bank",
    "render_road_images",
    "road_channel",
    "road_layers",
    "road_layers_analytic",
]
