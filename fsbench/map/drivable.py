"""The drivable area of a map and the prediction challenge's OffRoadRate (nuscenes-devkit 1.2.0
``eval/prediction/metrics.py`` ``OffRoadRate``; docs/protocols.md, the ``nuscenes-prediction``
profile).

build-gt keeps the polygons of the map expansion's ``drivable_area`` layer, in file order, in
``WORK/gt/map/<location>/drivable_area.parquet`` (``Workspace.gt_drivable_area``) (docs/formats.md, "HD map"). The devkit's mask
is ``NuScenesMap.get_map_mask(None, 0, ['drivable_area'], None)``: the whole map at 10 px/m on a
canvas whose size is fixed per location name (:data:`MAP_DIMS_M`), each polygon clipped to the
canvas (shapely), shifted, scaled by canvas pixels / metres, its vertices rounded (half to even)
and filled with ``cv2.fillPoly``: the exterior rings with 1, then the holes with 0, polygon after
polygon (a later polygon's hole clears what an earlier one filled).

:class:`DrivableMask` builds the same raster with the same shapely operations and the same
``cv2.fillPoly`` calls, on a window of the canvas instead of the whole of it: the window holds
every pixel looked up, and grows until it holds the whole (rounded) bounding box of every
polygon that reaches it, clipped to the canvas. A polygon inside the window is filled there
exactly as on the canvas (``fillPoly``'s integer arithmetic only sees the shift; where it clips
at the canvas's right or bottom edge, the window's edge is that edge), and a polygon whose box
misses the window changes none of its pixels. cv2 (``opencv-python-headless``) is imported on
first use only.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Final

import numpy as np
import pyarrow as pa

from fsbench.errors import ConfigError, DataError
from fsbench.io.parquet import read_table, write_table
from fsbench.map.expansion import Polygons
from fsbench.runs.workspace import DRIVABLE_AREA_FILE, Workspace
from fsbench.typing import BoolArray, FloatArray, IntArray

log = logging.getLogger(__name__)

PIXELS_PER_M: Final[int] = 10
"""The devkit's OffRoadRate resolution (``pixels_per_meter``) and get_map_mask's default scale."""
SPLINE_POINTS: Final[int] = 200
"""Points at which the devkit evaluates each mode's spline (``number_of_points``)."""
SPLINE_SMOOTHING: Final[float] = 0.1
MAP_DIMS_M: Final[dict[str, tuple[float, float]]] = {
    "singapore-onenorth": (1585.6, 2025.0),
    "singapore-hollandvillage": (2808.3, 2922.9),
    "singapore-queenstown": (3228.6, 3687.1),
    "boston-seaport": (2979.5, 2118.1),
}
"""Width (x) and height (y) in metres of each nuScenes map as ``MapExplorer.get_map_mask``
hard-codes them (not the file's ``canvas_edge``); any other location name is refused there."""


# ---------------------------------------------------------------------------- storage
def drivable_table(polys: Polygons) -> pa.Table:
    """One row per ring: ``polygon`` (its index in file order), ``ring`` (0 the exterior, k >= 1
    the holes in order), ``x``, ``y`` (the ring's vertices, metres, global)."""
    poly, ring, xs, ys = [], [], [], []
    for i, (ext, holes) in enumerate(zip(polys.exteriors, polys.holes)):
        for k, r in enumerate([ext, *holes]):
            poly.append(i)
            ring.append(k)
            xs.append(r[:, 0].tolist())
            ys.append(r[:, 1].tolist())
    return pa.table({"polygon": pa.array(poly, pa.int32()), "ring": pa.array(ring, pa.int32()),
                     "x": pa.array(xs, pa.list_(pa.float64())), "y": pa.array(ys, pa.list_(pa.float64()))})


def write_drivable_area(polys: Polygons, folder: Path) -> None:
    """Write WORK/gt/map/LOCATION/drivable_area.parquet into the lane-graph folder ``folder``."""
    write_table(drivable_table(polys), Path(folder) / DRIVABLE_AREA_FILE)


def read_drivable_area(path: Path, location: str) -> list[tuple[FloatArray, list[FloatArray]]]:
    """The drivable-area polygons (exterior, holes) of WORK/gt/map/LOCATION/drivable_area.parquet
    (``path``), in file order; DataError naming the location and the file when it is missing."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no drivable area for location {location!r} (OffRoadRate needs it; WORK/gt was "
                        "built without that location's map expansion file or by an fsbench before the drivable "
                        "area was imported: rebuild it with `fsbench build-gt` from a dataroot with "
                        f"maps/expansion/{location}.json)")
    t = read_table(path, hint="rebuild it with `fsbench build-gt`", threads=False)
    poly, ring = t.column("polygon").to_numpy(), t.column("ring").to_numpy()
    xs, ys = t.column("x").to_pylist(), t.column("y").to_pylist()
    out: list[tuple[FloatArray, list[FloatArray]]] = []
    for p, k, x, y in zip(poly.tolist(), ring.tolist(), xs, ys):
        xy = np.stack([np.asarray(x, np.float64), np.asarray(y, np.float64)], 1).reshape(-1, 2)
        if k == 0:
            if p != len(out):
                raise DataError(f"{path}: polygon {p} out of order; rebuild it with `fsbench build-gt`")
            out.append((xy, []))
        else:
            out[-1][1].append(xy)
    return out


# ---------------------------------------------------------------------------- the raster
def _pixel_rings(polygons: list[tuple[FloatArray, list[FloatArray]]], location: str,
                 dims: tuple[float, float] | None = None
                 ) -> tuple[tuple[int, int], list[tuple[list[np.ndarray], list[np.ndarray]]]]:
    """The canvas (rows, cols) and, per polygon, the int32 rings get_map_mask fills (exteriors,
    holes of every part of the polygon clipped to the canvas), by the devkit's shapely steps;
    ``dims`` (width, height, metres) replaces the location's (tests)."""
    from shapely import affinity
    from shapely.errors import GEOSException
    from shapely.geometry import MultiPolygon, Polygon, box

    if dims is None and location not in MAP_DIMS_M:
        raise DataError(f"location {location!r}: the devkit's map mask knows the four nuScenes maps only "
                        f"({', '.join(MAP_DIMS_M)})")
    w, h = dims if dims is not None else MAP_DIMS_M[location]
    cx, cy, ph, pw = w / 2, h / 2, h, w  # patch_box None: the whole map [x, y, height, width]
    canvas = tuple(int(v) for v in np.round(np.array((ph, pw)) * PIXELS_PER_M).astype(np.int32))

    def patch_of(x: float, y: float, hh: float, ww: float) -> Polygon:
        p = box(x - ww / 2.0, y - hh / 2.0, x + ww / 2.0, y + hh / 2.0)
        return affinity.rotate(p, 0.0, origin=(x, y), use_radians=False)

    patch = patch_of(cx, cy, ph, pw)
    local = patch_of(0.0, 0.0, ph, pw)
    sy, sx = canvas[0] / ph, canvas[1] / pw
    tx, ty = -0.0 + pw / 2.0, -0.0 + ph / 2.0
    out: list[tuple[list[np.ndarray], list[np.ndarray]]] = []
    for i, (ext, holes) in enumerate(polygons):
        try:
            g = Polygon(ext, [hole for hole in holes if len(hole)]).intersection(patch)
        except (GEOSException, ValueError) as exc:
            raise DataError(f"location {location!r}: drivable-area polygon {i} is not a valid polygon ({exc}); the "
                            "devkit's get_map_mask fails on it too") from None
        if g.is_empty:
            continue
        g = affinity.rotate(g, -0.0, origin=(cx, cy), use_radians=False)
        g = affinity.affine_transform(g, [1.0, 0.0, 0.0, 1.0, -cx, -cy])
        g = MultiPolygon([g]) if g.geom_type == "Polygon" else g
        g = g.intersection(local)
        if g.is_empty:
            continue
        g = affinity.affine_transform(g, [1.0, 0.0, 0.0, 1.0, tx, ty])
        g = affinity.scale(g, xfact=sx, yfact=sy, origin=(0, 0))
        g = MultiPolygon([g]) if g.geom_type == "Polygon" else g
        parts = list(g.geoms)
        out.append(([np.array(p.exterior.coords).round().astype(np.int32) for p in parts],
                     [np.array(r.coords).round().astype(np.int32) for p in parts for r in p.interiors]))
    return canvas, out  # type: ignore[return-value]


@dataclasses.dataclass
class DrivableMask:
    """The devkit's drivable-area mask of one location (module docstring), rasterised on demand
    over the window the looked-up pixels need."""

    location: str
    canvas: tuple[int, int]  # (rows, cols): round(height * 10), round(width * 10)
    rings: list[tuple[list[np.ndarray], list[np.ndarray]]]
    boxes: IntArray  # (N, 4) row0, col0, row1, col1 (inclusive) of each polygon's rings, clipped to the canvas
    window_pixels: int = 0  # the size of the last raster (for the log)

    @classmethod
    def of(cls, polygons: list[tuple[FloatArray, list[FloatArray]]], location: str,
           dims: tuple[float, float] | None = None) -> DrivableMask:
        """The mask of ``polygons`` (exterior, holes) on ``location``'s canvas (or ``dims``)."""
        canvas, rings = _pixel_rings(polygons, location, dims)
        boxes = np.zeros((len(rings), 4), np.int64)
        for i, (ext, _holes) in enumerate(rings):
            pts = np.concatenate(ext)  # the holes lie inside the exteriors
            boxes[i] = pts[:, 1].min(), pts[:, 0].min(), pts[:, 1].max(), pts[:, 0].max()
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, canvas[0] - 1)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, canvas[1] - 1)
        return cls(location, canvas, rings, boxes)

    def window(self, box: IntArray) -> tuple[IntArray, BoolArray]:
        """The smallest window (row0, col0, row1, col1, inclusive) holding ``box`` and the whole
        box of every polygon that reaches the window, and which polygons do."""
        win = np.asarray(box, np.int64).copy()
        while True:
            b = self.boxes
            hit = (b[:, 0] <= win[2]) & (b[:, 2] >= win[0]) & (b[:, 1] <= win[3]) & (b[:, 3] >= win[1])
            grown = win.copy()
            if hit.any():
                grown[:2] = np.minimum(win[:2], b[hit, :2].min(axis=0))
                grown[2:] = np.maximum(win[2:], b[hit, 2:].max(axis=0))
            if np.array_equal(grown, win):
                return win, hit
            win = grown

    def raster(self, box: IntArray) -> tuple[IntArray, np.ndarray]:
        """The devkit's mask (uint8, 1 drivable) over :meth:`window` of ``box``, and the window."""
        try:
            import cv2
        except ImportError as exc:
            raise ConfigError(f"OffRoadRate rasterises the drivable area with cv2.fillPoly, as the devkit does: "
                              f"install opencv-python-headless (a dependency of fsbench: `pip install -e .`) ({exc})"
                              ) from exc

        win, hit = self.window(box)
        r0, c0, r1, c1 = (int(v) for v in win)
        mask = np.zeros((r1 - r0 + 1, c1 - c0 + 1), np.uint8)
        self.window_pixels = mask.size
        for i in np.flatnonzero(hit):
            ext, holes = self.rings[i]
            cv2.fillPoly(mask, ext, 1, offset=(-c0, -r0))
            if holes:
                cv2.fillPoly(mask, holes, 0, offset=(-c0, -r0))
        return win, mask

    def lookup(self, rows: IntArray, cols: IntArray) -> BoolArray:
        """Whether each pixel (inside the canvas) is drivable."""
        if not len(rows):
            return np.zeros(0, bool)
        win, mask = self.raster(np.array([rows.min(), cols.min(), rows.max(), cols.max()]))
        return mask[rows - win[0], cols - win[1]].astype(bool)


# ---------------------------------------------------------------------------- the metric
def mode_path(mode: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The devkit's ``interpolate_path``: the unique points of ``mode`` (T, 2) in order of first
    appearance (exact equality); up to 3 of them as they are, else a cubic smoothing spline
    through them (``splprep(k=3, s=0.1)``) at :data:`SPLINE_POINTS` parameters."""
    from scipy import interpolate

    seen: set[tuple[float, float]] = set()
    pts = []
    for row in mode.tolist():
        key = (row[0], row[1])
        if key not in seen:
            seen.add(key)
            pts.append(key)
    u = np.atleast_2d(np.array(pts, np.float64))
    if u.shape[0] <= 3:
        return u[:, 0], u[:, 1]
    tck, _ = interpolate.splprep([u[:, 0], u[:, 1]], k=3, s=SPLINE_SMOOTHING)
    x, y = interpolate.splev(np.linspace(0, 1, SPLINE_POINTS), tck)
    return np.asarray(x), np.asarray(y)


def off_road_rates(trajs: FloatArray, locations: list[str], masks: dict[str, DrivableMask]) -> FloatArray:
    """Per agent, the fraction of its modes (trajs (N, M, T, 2), global; a mode with a
    non-finite coordinate is no mode: fewer modes) that leave the drivable area of its location:
    a pixel (int(y * 10), int(x * 10), truncated) of its path outside the canvas or not drivable.
    NaN for an agent without modes."""
    n = len(trajs)
    out = np.full(n, np.nan)
    paths: dict[str, list[tuple[int, IntArray, IntArray]]] = {}
    violations = np.zeros(n, np.int64)
    n_modes = np.zeros(n, np.int64)
    for a in range(n):
        mask = masks[locations[a]]
        rows_max, cols_max = mask.canvas
        for mode in trajs[a]:
            if not np.isfinite(mode).all():
                continue
            n_modes[a] += 1
            x, y = mode_path(mode)
            r = (y * PIXELS_PER_M).astype("int")
            c = (x * PIXELS_PER_M).astype("int")
            if (r >= rows_max).any() or (r < 0).any() or (c >= cols_max).any() or (c < 0).any():
                violations[a] += 1
            else:
                paths.setdefault(locations[a], []).append((a, r, c))
    for loc, items in paths.items():
        rows = np.concatenate([r for _, r, _ in items])
        cols = np.concatenate([c for _, _, c in items])
        ok = masks[loc].lookup(rows, cols)
        ends = np.cumsum([len(r) for _, r, _ in items])
        all_ok = np.logical_and.reduceat(ok, np.r_[0, ends[:-1]])
        np.add.at(violations, np.array([a for a, _, _ in items], np.int64), (~all_ok).astype(np.int64))
    has = n_modes > 0
    out[has] = violations[has] / n_modes[has]
    return out


class OffRoad:
    """``forecast.off_road`` for one WORK: the per-agent OffRoadRate of forecasts (n, M, T, 2) at
    ground-truth samples (n,), each sample's location from WORK/gt/meta.json (``map``
    ``scene_location``), its drivable area read and its mask built once per location."""

    def __init__(self, ws: Workspace, sample_scene: IntArray, scene_tokens: list[str]) -> None:
        self.ws = ws
        self.sample_scene = sample_scene
        self.scene_tokens = scene_tokens
        info = ws.gt_meta.get("map") or {}
        self.scene_location: dict[str, str] = dict(info.get("scene_location", {}))
        self.masks: dict[str, DrivableMask] = {}

    def location(self, scene: str) -> str:
        loc = self.scene_location.get(scene)
        if loc is None:
            raise DataError(f"scene {scene}: WORK/gt has no HD map for its location ({self.ws.gt_maps} lacks it: the "
                            "dataroot had no maps/expansion folder when `fsbench build-gt` ran); OffRoadRate needs "
                            "the drivable area of every agent's map: rebuild WORK/gt from a dataroot with "
                            "maps/expansion/<location>.json")
        return loc

    def __call__(self, trajs: FloatArray, samples: IntArray) -> FloatArray:
        scene_locs = {int(s): self.location(self.scene_tokens[int(s)]) for s in np.unique(self.sample_scene[samples])}
        locations = [scene_locs[int(s)] for s in self.sample_scene[samples].tolist()]
        for loc in sorted(set(locations)):
            if loc not in self.masks:
                self.masks[loc] = DrivableMask.of(read_drivable_area(self.ws.gt_drivable_area(loc), loc), loc)
        out = off_road_rates(trajs, locations, self.masks)
        for loc in sorted(set(locations)):
            log.info("OffRoadRate %s: %d polygons, raster window %d px (%.1f MB)", loc, len(self.masks[loc].rings),
                     self.masks[loc].window_pixels, self.masks[loc].window_pixels / 1e6)
        return out
