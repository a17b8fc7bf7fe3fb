"""A synthetic road network: a jittered grid of signalised intersections joined by multi-lane
two-way roads, with lane centrelines and their connectivity.

Lanes are directed centrelines. ``road`` lanes run between two intersections; ``connector`` lanes
run through an intersection from an incoming road lane to an outgoing one and carry the turn
(straight / left / right). The network is written as a nuScenes map expansion file by
:mod:`fsbench.synth.hdmap` (docs/formats.md, "HD map").
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Final

import numpy as np

LANE_WIDTH_M: Final[float] = 3.5
SIDEWALK_OFFSET_M: Final[float] = 4.5
"""Distance from the road edge to the sidewalk centreline (includes a parking strip)."""
PARKING_OFFSET_M: Final[float] = 1.6
"""Distance from the road edge to the centreline of the parking strip."""


@dataclasses.dataclass
class Lane:
    """One directed lane centreline."""

    id: int
    kind: str  # "road" | "connector"
    points: np.ndarray  # (K, 2) global xy
    speed_limit_mps: float
    road: int | None = None  # index of the directed road (road lanes)
    lane_index: int = 0  # 0 = next to the centre line, n-1 = at the curb (road lanes)
    node: int | None = None  # intersection at the end (road lanes) / inside (connectors)
    turn: str | None = None  # "straight" | "left" | "right" (connectors)
    successors: list[int] = dataclasses.field(default_factory=list)
    predecessors: list[int] = dataclasses.field(default_factory=list)
    left_neighbor: int | None = None
    right_neighbor: int | None = None

    @functools.cached_property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


@dataclasses.dataclass
class DirectedRoad:
    """Travel direction a -> b of one road, with its lanes from centre to curb."""

    id: int
    a: int
    b: int
    n_lanes: int
    axis: int  # 0: mostly along x, 1: mostly along y (signal phase group)
    start: np.ndarray  # (2,) centre-line point where the road leaves intersection a
    end: np.ndarray  # (2,) centre-line point where it enters intersection b
    direction: np.ndarray  # (2,) unit vector a -> b
    right: np.ndarray  # (2,) unit vector towards the curb of this travel direction
    lanes: list[int] = dataclasses.field(default_factory=list)

    @property
    def half_width(self) -> float:
        return self.n_lanes * LANE_WIDTH_M

    def curb_offset(self, extra_m: float) -> np.ndarray:
        """Offset vector from the centre line to ``extra_m`` beyond this direction's curb."""
        return self.right * (self.half_width + extra_m)

    def curb_point(self, x_m: float, extra_m: float) -> np.ndarray:
        """The point ``x_m`` along this direction from ``start``, ``extra_m`` beyond its curb."""
        return self.start + self.direction * x_m + self.curb_offset(extra_m)


@dataclasses.dataclass
class RoadNetwork:
    location: str
    left_hand: bool
    nodes: np.ndarray  # (I, 2)
    node_radius: np.ndarray  # (I,)
    signal_cycle_s: np.ndarray  # (I,)
    signal_offset_s: np.ndarray  # (I,)
    roads: list[DirectedRoad]
    lanes: list[Lane]

    @property
    def center(self) -> np.ndarray:
        return self.nodes.mean(axis=0)

    def green_axis(self, node: np.ndarray, t: float) -> np.ndarray:
        """Axis (0/1) that has green at intersection(s) ``node`` at time ``t`` (s)."""
        phase = (t + self.signal_offset_s[node]) % self.signal_cycle_s[node]
        return (phase >= 0.5 * self.signal_cycle_s[node]).astype(np.int64)


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    """z component of the cross product of two 2-D vectors."""
    return float(a[0] * b[1] - a[1] * b[0])


def _bezier(p0: np.ndarray, d0: np.ndarray, p3: np.ndarray, d3: np.ndarray, n: int = 14) -> np.ndarray:
    chord = float(np.linalg.norm(p3 - p0))
    k = 0.55 * chord if abs(_cross(d0, d3)) > 0.3 else 0.35 * chord
    p1, p2 = p0 + d0 * k, p3 - d3 * k
    t = np.linspace(0.0, 1.0, n)[:, None]
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def build_network(rng: np.random.Generator, location: str, left_hand: bool, *,
                  grid: int = 7, origin: tuple[float, float] = (300.0, 500.0)) -> RoadNetwork:
    """Generate a ``grid`` x ``grid`` network of intersections with 1-2 lanes per direction."""
    gaps_x = rng.uniform(85.0, 140.0, grid - 1)
    gaps_y = rng.uniform(85.0, 140.0, grid - 1)
    xs = origin[0] + np.concatenate([[0.0], np.cumsum(gaps_x)])
    ys = origin[1] + np.concatenate([[0.0], np.cumsum(gaps_y)])
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.normal(0.0, 4.0, (grid * grid, 2))
    # Arterials (2 lanes per direction) on some grid lines, 1 lane elsewhere.
    lanes_x = np.where(rng.random(grid) < 0.45, 2, 1)  # roads along x on row j
    lanes_y = np.where(rng.random(grid) < 0.45, 2, 1)  # roads along y on column i
    edges: list[tuple[int, int, int]] = []
    for i in range(grid):
        for j in range(grid):
            n = i * grid + j
            if i + 1 < grid:
                edges.append((n, (i + 1) * grid + j, int(lanes_x[j])))
            if j + 1 < grid:
                edges.append((n, i * grid + j + 1, int(lanes_y[i])))
    node_radius = np.full(len(nodes), 0.0)
    for a, b, nl in edges:
        for node in (a, b):
            node_radius[node] = max(node_radius[node], nl * LANE_WIDTH_M + 5.0)
    side = 1.0 if left_hand else -1.0  # curb side relative to the left normal
    roads: list[DirectedRoad] = []
    lanes: list[Lane] = []
    for a, b, nl in edges:
        for u, v in ((a, b), (b, a)):
            d = nodes[v] - nodes[u]
            d = d / np.linalg.norm(d)
            left_normal = np.array([-d[1], d[0]])
            right = left_normal * side  # towards the curb of this travel direction
            axis = 0 if abs(d[0]) >= abs(d[1]) else 1
            road = DirectedRoad(
                id=len(roads), a=u, b=v, n_lanes=nl, axis=axis,
                start=nodes[u] + d * node_radius[u], end=nodes[v] - d * node_radius[v],
                direction=d, right=right,
            )
            speed = 13.9 if nl == 2 else 11.1
            for k in range(nl):
                off = right * (k + 0.5) * LANE_WIDTH_M
                lane = Lane(id=len(lanes), kind="road", points=np.stack([road.start + off, road.end + off]),
                            speed_limit_mps=speed, road=road.id, lane_index=k, node=v)
                road.lanes.append(lane.id)
                lanes.append(lane)
            for k in range(nl - 1):  # neighbours: index 0 is at the centre line
                inner, outer = lanes[road.lanes[k]], lanes[road.lanes[k + 1]]
                if left_hand:
                    inner.left_neighbor, outer.right_neighbor = outer.id, inner.id
                else:
                    inner.right_neighbor, outer.left_neighbor = outer.id, inner.id
            roads.append(road)
    incoming: dict[int, list[DirectedRoad]] = {}
    outgoing: dict[int, list[DirectedRoad]] = {}
    for road in roads:
        incoming.setdefault(road.b, []).append(road)
        outgoing.setdefault(road.a, []).append(road)
    for node, ins in incoming.items():
        for rin in ins:
            outs = [r for r in outgoing[node] if r.b != rin.a]  # no U-turns
            dots = [float(np.dot(rin.direction, r.direction)) for r in outs]
            has_straight = any(d > 0.7 for d in dots)
            for rout, dot in zip(outs, dots):
                turn = "straight" if dot > 0.7 else "left" if _cross(rin.direction, rout.direction) > 0 else "right"
                curb_turn = (turn == "left") if left_hand else (turn == "right")
                pairs: list[tuple[int, int]]
                if turn == "straight" or not has_straight:
                    # every lane goes straight on; where the road only turns, every lane turns
                    pairs = [(k, min(k, rout.n_lanes - 1)) for k in range(rin.n_lanes)]
                elif curb_turn:
                    pairs = [(rin.n_lanes - 1, rout.n_lanes - 1)]
                else:
                    pairs = [(0, 0)]
                for kin, kout in pairs:
                    lin, lout = lanes[rin.lanes[kin]], lanes[rout.lanes[kout]]
                    pts = _bezier(lin.points[-1], rin.direction, lout.points[0], rout.direction)
                    con = Lane(id=len(lanes), kind="connector", points=pts,
                               speed_limit_mps=min(lin.speed_limit_mps, lout.speed_limit_mps),
                               node=node, turn=turn, successors=[lout.id], predecessors=[lin.id])
                    lin.successors.append(con.id)
                    lout.predecessors.append(con.id)
                    lanes.append(con)
    cycle = rng.uniform(40.0, 70.0, len(nodes)).round(1)
    offset = (rng.random(len(nodes)) * cycle).round(1)
    return RoadNetwork(location=location, left_hand=left_hand, nodes=nodes, node_radius=node_radius,
                       signal_cycle_s=cycle, signal_offset_s=offset, roads=roads, lanes=lanes)


TURN_WEIGHTS: Final[dict[str, float]] = {"straight": 0.6, "left": 0.2, "right": 0.2}


@dataclasses.dataclass
class Path:
    """A route resampled every ``ds`` metres: positions, headings, speed caps and stop lines."""

    xy: np.ndarray  # (L, 2)
    heading: np.ndarray  # (L,)
    speed_cap: np.ndarray  # (L,) curvature speed cap (m/s)
    stop_s: np.ndarray  # (S,) arc length of stop lines (entry of signalised intersections)
    stop_node: np.ndarray  # (S,)
    stop_axis: np.ndarray  # (S,)
    ds: float


def resample(points: np.ndarray, ds: float) -> np.ndarray:
    """Resample a polyline (K, 2) every ``ds`` metres; returns (L, 2) points."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    points = points[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    s = np.arange(0.0, cum[-1], ds)
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], 1)


def route(network: RoadNetwork, rng: np.random.Generator, start_lane: int, start_frac: float,
          min_length_m: float, *, ds: float = 0.5, lateral_offset_m: float = 0.0,
          max_lat_acc: float = 2.5) -> Path:
    """A random route from ``start_frac`` along ``start_lane``, turning at intersections by
    :data:`TURN_WEIGHTS`, at least ``min_length_m`` long."""
    lanes = network.lanes
    lane = lanes[start_lane]
    pts = lane.points
    first = pts[0] + (pts[-1] - pts[0]) * start_frac
    pieces = [np.stack([first, pts[-1]])]
    length = float(np.linalg.norm(pts[-1] - first))
    stops = [(length, lane.node, network.roads[lane.road].axis)]  # (arc length, intersection, axis)
    while length < min_length_m:
        options = lane.successors
        turns = np.array([TURN_WEIGHTS[lanes[c].turn] for c in options])
        con = lanes[options[int(rng.choice(len(options), p=turns / turns.sum()))]]
        nxt = lanes[con.successors[0]]
        pieces += [con.points[1:], nxt.points]
        length += con.length + nxt.length
        stops.append((length, nxt.node, network.roads[nxt.road].axis))
        lane = nxt
    poly = np.concatenate(pieces)
    xy = resample(poly, ds)
    tangent = np.gradient(xy, axis=0)
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    if lateral_offset_m:
        normal = np.stack([np.sin(heading), -np.cos(heading)], 1)  # to the right of travel
        sign = -1.0 if network.left_hand else 1.0
        xy = xy + normal * lateral_offset_m * sign
    dh = np.abs(np.angle(np.exp(1j * np.gradient(heading))))
    curvature = dh / ds
    # smooth the curvature over ~3 m so that the cap does not flicker along a Bezier
    kernel = np.ones(7) / 7.0
    curvature = np.convolve(curvature, kernel, mode="same")
    cap = np.sqrt(max_lat_acc / np.maximum(curvature, 1e-4))
    st = np.array(stops, dtype=np.float64).reshape(-1, 3)
    return Path(xy=xy, heading=heading, speed_cap=np.minimum(cap, 30.0), stop_s=st[:, 0],
                stop_node=st[:, 1].astype(np.int64), stop_axis=st[:, 2].astype(np.int64), ds=ds)
