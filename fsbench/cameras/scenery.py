"""What the cameras see behind the objects: the ground of the world's map, the sky and a skyline.

The ground is a flat plane (z = 0) painted from the road network: carriageways and
intersections (the map's drivable area), curbs, parking strips, verges, walkways (the map's
walkway layer) and, in a fine raster around the scene, lane markings (centre lines, dashed lane
dividers between lanes of one direction, edge lines, stop lines before intersections). Two class
rasters: a fine one (:data:`FINE_RESOLUTION_M`) over the region the scene's cameras travel
through plus :data:`FINE_MARGIN_M`, without which far ground comes from a coarse one
(:data:`COARSE_RESOLUTION_M`, the whole map, no markings). The renderer looks a ground point up
by its class and colours it with the scene's palette.
"""

from __future__ import annotations

import dataclasses
from typing import Final

import numpy as np

from fsbench.synth.roads import LANE_WIDTH_M, SIDEWALK_OFFSET_M, RoadNetwork
from fsbench.typing import FloatArray

FINE_RESOLUTION_M: Final[float] = 0.1
COARSE_RESOLUTION_M: Final[float] = 0.5
FINE_MARGIN_M: Final[float] = 75.0
"""Fine ground around every camera position of the scene; beyond it markings are below a pixel."""

OFFROAD, ROAD, PARKING, VERGE, WALKWAY, CURB, WHITE, YELLOW = range(8)
GROUND_CLASSES: Final[tuple[str, ...]] = ("offroad", "road", "parking", "verge", "walkway", "curb",
                                          "white_marking", "yellow_marking")
GROUND_RGB: Final[np.ndarray] = np.array([
    [118, 116, 100],  # offroad: packed earth and paving
    [78, 80, 84],  # asphalt
    [92, 93, 96],  # parking strip
    [88, 112, 70],  # grass verge
    [158, 156, 150],  # walkway
    [182, 182, 176],  # curb stones
    [222, 222, 216],  # white paint
    [214, 178, 62],  # yellow paint
], dtype=np.float32)

PARKING_WIDTH_M: Final[float] = 3.2
CURB_WIDTH_M: Final[float] = 0.3
WALKWAY_WIDTH_M: Final[float] = 2.0
LINE_WIDTH_M: Final[float] = 0.15
DASH_M: Final[tuple[float, float]] = (3.0, 6.0)
"""Lane dividers: dash and gap lengths."""


@dataclasses.dataclass(frozen=True)
class ClassRaster:
    """Ground classes (rows, cols) uint8 on a grid: cell (r, c) covers
    x in [x0 + c res, x0 + (c + 1) res), y in [y0 + r res, y0 + (r + 1) res)."""

    classes: np.ndarray
    origin_xy: tuple[float, float]
    resolution_m: float

    def cells(self, x: FloatArray, y: FloatArray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row (M,), column (M,) of points (M,) (clipped) and whether the point is on the grid."""
        rows, cols = self.classes.shape
        c = np.floor((x - self.origin_xy[0]) / self.resolution_m)
        r = np.floor((y - self.origin_xy[1]) / self.resolution_m)
        inside = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
        return np.clip(r, 0, rows - 1).astype(np.intp), np.clip(c, 0, cols - 1).astype(np.intp), inside

    def flat_cells(self, x: FloatArray, y: FloatArray, relative: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Index (M,) into ``classes.ravel()`` of points (M,) (0 off the grid) and whether the
        point is on the grid; ``relative``: the points are given relative to ``origin_xy``."""
        rows, cols = self.classes.shape
        scale = 1.0 / self.resolution_m
        c = x * scale if relative else (x - self.origin_xy[0]) * scale
        r = y * scale if relative else (y - self.origin_xy[1]) * scale
        inside = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
        return np.where(inside, r.astype(np.intp) * cols + c.astype(np.intp), 0), inside

    def lookup(self, x: FloatArray, y: FloatArray, outside: int = OFFROAD) -> np.ndarray:
        """Classes (M,) of ground points (M,); ``outside`` off the grid."""
        r, c, inside = self.cells(x, y)
        return np.where(inside, self.classes[r, c], outside)


@dataclasses.dataclass(frozen=True)
class Ground:
    """The ground of one scene: the fine raster around it and the coarse one of its map."""

    fine: ClassRaster
    coarse: ClassRaster


def _quad(p: FloatArray, q: FloatArray, normal: FloatArray, lo: float, hi: float) -> FloatArray:
    """Corners (4, 2) of the strip from ``lo`` to ``hi`` metres along ``normal`` of segment p -> q."""
    return np.stack([p + normal * lo, q + normal * lo, q + normal * hi, p + normal * hi])


class _Painter:
    """Paints world polygons into a class raster with Pillow."""

    def __init__(self, origin: FloatArray, shape: tuple[int, int], resolution_m: float) -> None:
        from PIL import Image, ImageDraw

        self.origin = np.asarray(origin, dtype=np.float64)
        self.res = resolution_m
        self.image = Image.new("L", (shape[1], shape[0]), OFFROAD)
        self.draw = ImageDraw.Draw(self.image)
        self.box = (self.origin, self.origin + np.array([shape[1], shape[0]]) * resolution_m)

    def polygon(self, xy: FloatArray, cls: int) -> None:
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        if (hi < self.box[0]).any() or (lo > self.box[1]).any():
            return
        pts = (xy - self.origin) / self.res
        self.draw.polygon([(float(u), float(v)) for u, v in pts], fill=cls)

    def raster(self) -> ClassRaster:
        return ClassRaster(np.asarray(self.image, dtype=np.uint8), (float(self.origin[0]), float(self.origin[1])),
                           self.res)


def paint_ground(network: RoadNetwork, origin: FloatArray, shape: tuple[int, int], resolution_m: float,
                 markings: bool) -> ClassRaster:
    """The class raster of ``network`` on the grid ``origin`` (2,), ``shape`` (rows, cols)."""
    painter = _Painter(origin, shape, resolution_m)
    roads = network.roads
    for road in roads:  # beyond each curb: curb stones, parking strip, verge, walkway
        edge = road.n_lanes * LANE_WIDTH_M
        walk_in = SIDEWALK_OFFSET_M - WALKWAY_WIDTH_M / 2
        for lo, hi, cls in ((edge, edge + PARKING_WIDTH_M, PARKING), (edge + PARKING_WIDTH_M, edge + walk_in, VERGE),
                            (edge + walk_in, edge + walk_in + WALKWAY_WIDTH_M, WALKWAY),
                            (edge, edge + CURB_WIDTH_M, CURB)):
            painter.polygon(_quad(road.start, road.end, road.right, lo, hi), cls)
    for road in roads:
        painter.polygon(_quad(road.start, road.end, road.right, 0.0, road.n_lanes * LANE_WIDTH_M), ROAD)
    angles = np.linspace(0.0, 2 * np.pi, 33)[:-1]
    circle = np.stack([np.cos(angles), np.sin(angles)], 1)
    for centre, radius in zip(network.nodes, network.node_radius):
        painter.polygon(centre + circle * radius, ROAD)
    if markings:
        _paint_markings(painter, network)
    return painter.raster()


def _paint_markings(painter: _Painter, network: RoadNetwork) -> None:
    half = LINE_WIDTH_M / 2
    centre_cls = WHITE if network.left_hand else YELLOW
    for road in network.roads:
        length = float(np.linalg.norm(road.end - road.start))
        # centre line: a double yellow line (boston), a single white one (singapore), each side
        # painted by its own direction
        if network.left_hand:
            painter.polygon(_quad(road.start, road.end, road.right, 0.0, half), centre_cls)
        else:
            painter.polygon(_quad(road.start, road.end, road.right, 0.1, 0.1 + LINE_WIDTH_M), centre_cls)
        edge = road.n_lanes * LANE_WIDTH_M
        painter.polygon(_quad(road.start, road.end, road.right, edge - 0.35, edge - 0.35 + LINE_WIDTH_M), WHITE)
        stop_a = road.end - road.direction * 1.5
        painter.polygon(_quad(stop_a, road.end - road.direction * 1.05, road.right, 0.2, edge - 0.2), WHITE)
        for k in range(1, road.n_lanes):  # dashed dividers between lanes of one direction
            dash, gap = DASH_M
            for s0 in np.arange(1.0, length - 2.0 - dash, dash + gap):
                p = road.start + road.direction * s0
                q = p + road.direction * dash
                off = k * LANE_WIDTH_M
                painter.polygon(_quad(p, q, road.right, off - half, off + half), WHITE)


_COARSE: dict[int, tuple[RoadNetwork, ClassRaster]] = {}


def coarse_ground(network: RoadNetwork) -> ClassRaster:
    """The coarse raster of the whole map, cached per process and network (one per location)."""
    cached = _COARSE.get(id(network))
    if cached is not None and cached[0] is network:
        return cached[1]
    lo = network.nodes.min(axis=0) - 200.0
    hi = network.nodes.max(axis=0) + 200.0
    shape = tuple(int(v) for v in np.ceil((hi - lo) / COARSE_RESOLUTION_M)[::-1])
    raster = paint_ground(network, lo, shape, COARSE_RESOLUTION_M, markings=False)
    if len(_COARSE) >= 8:
        _COARSE.clear()
    _COARSE[id(network)] = (network, raster)  # the network is kept, so its id is not reused
    return raster


def scene_ground(network: RoadNetwork, camera_xy: FloatArray) -> Ground:
    """The ground of a scene whose cameras stand at ``camera_xy`` (M, 2)."""
    lo = np.floor(camera_xy.min(axis=0) - FINE_MARGIN_M)
    hi = np.ceil(camera_xy.max(axis=0) + FINE_MARGIN_M)
    shape = tuple(int(v) for v in np.ceil((hi - lo) / FINE_RESOLUTION_M)[::-1])
    return Ground(fine=paint_ground(network, lo, shape, FINE_RESOLUTION_M, markings=True),
                  coarse=coarse_ground(network))


__all__ = ["GROUND_CLASSES", "GROUND_RGB", "ClassRaster", "Ground", "coarse_ground", "paint_ground", "scene_ground"]
