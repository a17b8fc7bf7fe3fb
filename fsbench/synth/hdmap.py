"""The synthetic road network as a nuScenes map expansion v1.3 file
(``DATAROOT/maps/expansion/<location>.json``; docs/formats.md "HD map", docs/synth.md).

- Road lanes (layer ``lane``, ``lane_type`` CAR) are straight: one arcline path, shape ``LSR``,
  radius 999.999, segment lengths [0, L, 0].
- Connectors (layer ``lane_connector``) are the Bezier curves the synthetic traffic drives (a
  polyline of 14 points): a chain of circular arcs, one arcline path per polyline piece, each
  starting at a polyline point with the heading the previous arc ends with (the first: the
  incoming road's direction) and passing exactly through the next point: turning angle
  alpha = 2 wrap(phi - theta) (phi the piece's direction, theta the start heading), radius
  c / (2 sin(|alpha| / 2)) (c the piece's length), shape ``LSL`` (alpha > 0) or ``RSR``, segment
  lengths [r |alpha|, 0, 0]; a piece with |alpha| < 1e-9 is a straight ``LSR`` path. The arcs
  stay within a few centimetres of the polyline the agents drive, so their motion is unchanged.
- Lane polygons (the lane's rectangle, a connector's centre line offset by half a lane width on
  either side), edge lines, connectivity (successors and predecessors), drivable area (every
  road's carriageway and every intersection's disc) and walkways (a 2 m strip beyond each curb
  at the sidewalk offset); every other layer is present and empty.
"""

from __future__ import annotations

import itertools
import math
from typing import Any, Final

import numpy as np

from fsbench.map.arcline import path_end_poses, wrap_angle
from fsbench.synth.roads import LANE_WIDTH_M, SIDEWALK_OFFSET_M, RoadNetwork
from fsbench.synth.tokens import make_tokens
from fsbench.typing import FloatArray

STRAIGHT_RADIUS: Final[float] = 999.999
WALKWAY_WIDTH_M: Final[float] = 2.0
DISC_SIDES: Final[int] = 24
EMPTY_LAYERS: Final[tuple[str, ...]] = ("road_segment", "road_block", "ped_crossing", "stop_line", "carpark_area",
                                        "road_divider", "lane_divider", "traffic_light")


def arc_chain(points: FloatArray, start_yaw: float) -> list[tuple[tuple[float, float, float], str, float,
                                                                   tuple[float, float, float]]]:
    """(start pose, shape, radius, segment lengths) of each arc through consecutive ``points``
    (K, 2) (module docstring), the first leaving ``points[0]`` with heading ``start_yaw``."""
    out = []
    theta = start_yaw
    for p, q in itertools.pairwise(points):
        c = float(np.hypot(*(q - p)))
        if c < 1e-9:
            continue
        phi = math.atan2(q[1] - p[1], q[0] - p[0])
        alpha = 2.0 * float(wrap_angle(np.float64(phi - theta)))
        if abs(alpha) < 1e-9:
            out.append(((float(p[0]), float(p[1]), theta), "LSR", STRAIGHT_RADIUS, (0.0, c, 0.0)))
        else:
            r = c / (2.0 * math.sin(abs(alpha) / 2.0))
            out.append(((float(p[0]), float(p[1]), theta), "LSL" if alpha > 0 else "RSR", r,
                        (r * abs(alpha), 0.0, 0.0)))
        theta = float(wrap_angle(np.float64(theta + alpha)))
    return out


def _path_records(chain: list) -> list[dict[str, Any]]:
    sign = {"L": 1.0, "S": 0.0, "R": -1.0}
    start = np.array([c[0] for c in chain], np.float64)
    kappa = np.array([[sign[ch] / c[2] for ch in c[1]] for c in chain], np.float64)
    seg = np.array([c[3] for c in chain], np.float64)
    end = path_end_poses(start, kappa, seg)[:, 3]
    return [{"start_pose": list(c[0]), "end_pose": [float(v) for v in e], "shape": c[1], "radius": c[2],
             "segment_length": list(c[3])} for c, e in zip(chain, end)]


class _Builder:
    """Accumulates nodes, lines and polygons with deterministic tokens."""

    def __init__(self, seed: int, location_index: int) -> None:
        self.seed, self.loc = seed, location_index
        self.nodes: list[tuple[float, float]] = []
        self.lines: list[list[int]] = []
        self.polygons: list[list[int]] = []

    def ring(self, xy: FloatArray) -> int:
        first = len(self.nodes)
        self.nodes.extend((float(x), float(y)) for x, y in xy)
        self.polygons.append(list(range(first, first + len(xy))))
        return len(self.polygons) - 1

    def line(self, node_ids: list[int]) -> int:
        self.lines.append(node_ids)
        return len(self.lines) - 1

    def tokens(self, stream: str, n: int) -> list[str]:
        return make_tokens(n, self.seed, "hdmap", self.loc, stream)


def expansion_json(network: RoadNetwork, seed: int, location_index: int) -> dict[str, Any]:
    """The map expansion v1.3 document of ``network`` (module docstring)."""
    b = _Builder(seed, location_index)
    half = LANE_WIDTH_M / 2
    lane_tokens = b.tokens("lane", len(network.lanes))
    lanes, connectors, arclines = [], [], {}
    for lane, token in zip(network.lanes, lane_tokens):
        pts = lane.points
        if lane.kind == "road":
            d = (pts[-1] - pts[0]) / np.linalg.norm(pts[-1] - pts[0])
            left = np.array([-d[1], d[0]]) * half
            corners = np.stack([pts[0] + left, pts[0] - left, pts[-1] - left, pts[-1] + left])
            poly = b.ring(corners)
            ring = b.polygons[poly]
            lanes.append({"token": token, "polygon": poly, "lane_type": "CAR",
                          "from_edge": b.line([ring[0], ring[1]]), "to_edge": b.line([ring[3], ring[2]])})
            yaw = math.atan2(d[1], d[0])
            length = float(np.linalg.norm(pts[-1] - pts[0]))
            arclines[token] = _path_records([((float(pts[0][0]), float(pts[0][1]), yaw), "LSR", STRAIGHT_RADIUS,
                                              (0.0, length, 0.0))])
        else:
            tangent = np.gradient(pts, axis=0)
            normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
            normal /= np.linalg.norm(normal, axis=1, keepdims=True)
            poly = b.ring(np.concatenate([pts + normal * half, (pts - normal * half)[::-1]]))
            connectors.append({"token": token, "polygon": poly})
            start = network.lanes[lane.predecessors[0]].points
            d0 = start[-1] - start[0]
            arclines[token] = _path_records(arc_chain(pts, math.atan2(d0[1], d0[0])))
    drivable = []
    walkways = []
    for road in network.roads:
        far = road.right * road.n_lanes * LANE_WIDTH_M
        drivable.append(b.ring(np.stack([road.start, road.end, road.end + far, road.start + far])))
        inner = road.curb_offset(SIDEWALK_OFFSET_M - WALKWAY_WIDTH_M / 2)
        outer = road.curb_offset(SIDEWALK_OFFSET_M + WALKWAY_WIDTH_M / 2)
        walkways.append(b.ring(np.stack([road.start + inner, road.end + inner, road.end + outer, road.start + outer])))
    angles = np.arange(DISC_SIDES) * (2 * math.pi / DISC_SIDES)
    circle = np.stack([np.cos(angles), np.sin(angles)], 1)
    for c, r in zip(network.nodes, network.node_radius):
        drivable.append(b.ring(c + circle * r))
    node_tokens = b.tokens("node", len(b.nodes))
    line_tokens = b.tokens("line", len(b.lines))
    poly_tokens = b.tokens("polygon", len(b.polygons))
    walk_tokens = b.tokens("walkway", len(walkways))
    extent = network.nodes.max(axis=0) + 200.0
    doc: dict[str, Any] = {
        "version": "1.3",
        "canvas_edge": [float(extent[0]), float(extent[1])],
        "polygon": [{"token": t, "exterior_node_tokens": [node_tokens[i] for i in ring], "holes": []}
                    for t, ring in zip(poly_tokens, b.polygons)],
        "line": [{"token": t, "node_tokens": [node_tokens[i] for i in ids]} for t, ids in zip(line_tokens, b.lines)],
        "node": [{"token": t, "x": x, "y": y} for t, (x, y) in zip(node_tokens, b.nodes)],
        "drivable_area": [{"token": b.tokens("drivable_area", 1)[0],
                           "polygon_tokens": [poly_tokens[i] for i in drivable]}],
        "lane": [{"token": r["token"], "polygon_token": poly_tokens[r["polygon"]], "lane_type": r["lane_type"],
                  "from_edge_line_token": line_tokens[r["from_edge"]], "to_edge_line_token": line_tokens[r["to_edge"]],
                  "left_lane_divider_segments": [], "right_lane_divider_segments": []} for r in lanes],
        "walkway": [{"token": t, "polygon_token": poly_tokens[i]} for t, i in zip(walk_tokens, walkways)],
        "lane_connector": [{"token": r["token"], "polygon_token": poly_tokens[r["polygon"]]} for r in connectors],
        "arcline_path_3": arclines,
        "connectivity": {lane_tokens[lane.id]: {"incoming": [lane_tokens[i] for i in lane.predecessors],
                                                "outgoing": [lane_tokens[i] for i in lane.successors]}
                         for lane in network.lanes},
    }
    for layer in EMPTY_LAYERS:
        doc[layer] = []
    return doc
