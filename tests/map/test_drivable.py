"""The drivable-area mask and OffRoadRate (``fsbench.map.drivable``): a hand-made square drivable
area with violations derived by hand, the windowed raster against a whole-canvas ``cv2.fillPoly``
on random polygons, the stored polygons, and the refusals."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from fsbench.errors import DataError
from fsbench.map.drivable import (
    DrivableMask,
    mode_path,
    off_road_rates,
    read_drivable_area,
    write_drivable_area,
)
from fsbench.map.expansion import Polygons

cv2 = pytest.importorskip("cv2")

DIMS = (30.0, 30.0)  # a 300 x 300 px canvas


def square(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def straight(x0: float, y0: float, x1: float, y1: float, n: int = 12) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], 1)


def repeated(*points: tuple[float, float], n: int = 12) -> np.ndarray:
    """A 12-step mode made of the given points (each repeated): fewer than 4 unique points."""
    idx = np.minimum(np.arange(n) * len(points) // n, len(points) - 1)
    return np.array(points, dtype=np.float64)[idx]


@pytest.fixture(scope="module")
def mask() -> DrivableMask:
    # 10..20 m square (pixels 100..200, its outline included: fillPoly fills the boundary pixels);
    # 0..5 m square at the canvas corner (pixel column and row 0)
    return DrivableMask.of([(square(10, 10, 20, 20), []), (square(0, 0, 5, 5), [])], "test", DIMS)


def rate(mask: DrivableMask, *modes: np.ndarray) -> float:
    return float(off_road_rates(np.stack(modes)[None], ["test"], {"test": mask})[0])


def test_straight_modes_inside_stay_on_the_road(mask: DrivableMask) -> None:
    assert rate(mask, straight(12, 15, 18, 15), straight(11, 11, 19, 19), straight(15, 12, 15, 18)) == 0.0


def test_a_mode_crossing_the_edge_is_a_violation(mask: DrivableMask) -> None:
    assert rate(mask, straight(15, 15, 25, 15)) == 1.0
    assert rate(mask, straight(12, 15, 18, 15), straight(15, 15, 15, 25), straight(12, 12, 18, 12),
                straight(15, 5, 15, 15)) == 0.5


def test_off_the_canvas_is_a_violation(mask: DrivableMask) -> None:
    assert rate(mask, straight(15, 15, 35, 15)) == 1.0  # x >= 30 m: column >= 300
    assert rate(mask, straight(15, 15, 15, 31)) == 1.0
    assert rate(mask, repeated((2.0, 2.0), (-0.2, 2.0))) == 1.0  # int(-2.0) = -2 < 0
    # the pixel index truncates towards zero: x = -0.05 m is column int(-0.5) = 0, on the corner square
    assert rate(mask, repeated((2.0, 2.0), (-0.05, 2.0), (2.0, -0.05))) == 0.0


def test_fewer_than_four_unique_points_are_used_as_they_are(mask: DrivableMask) -> None:
    assert rate(mask, repeated((15.0, 15.0))) == 0.0  # stationary
    # the boundary pixel 200 (x = 20.05 m) is filled, 201 (20.15 m) is not; no spline between them
    assert rate(mask, repeated((15.0, 15.0), (20.05, 15.0), (15.0, 19.0))) == 0.0
    assert rate(mask, repeated((15.0, 15.0), (20.15, 15.0), (15.0, 19.0))) == 1.0
    # three points on the road whose straight lines would leave it do not count the gap (points only)
    assert rate(mask, repeated((3.0, 3.0), (15.0, 15.0), (4.0, 4.0))) == 0.0
    x, y = mode_path(repeated((3.0, 3.0), (15.0, 15.0)))
    assert x.tolist() == [3.0, 15.0] and y.tolist() == [3.0, 15.0]


def test_four_unique_points_take_the_spline(mask: DrivableMask) -> None:
    x, y = mode_path(straight(12, 15, 18, 15, n=4))
    assert len(x) == len(y) == 200
    np.testing.assert_allclose(y, 15.0, atol=1e-9)
    # four points on the two squares: the spline between them crosses the gap
    assert rate(mask, repeated((3.0, 3.0), (4.0, 4.0), (15.0, 15.0), (16.0, 16.0))) == 1.0


def test_later_holes_clear_earlier_fill_and_missing_modes_do_not_count() -> None:
    # A: 10..20 m; B (after A): 12..18 m with a hole 14..16 m: the hole clears A's pixels too
    m = DrivableMask.of([(square(10, 10, 20, 20), []), (square(12, 12, 18, 18), [square(14, 14, 16, 16)])],
                        "test", DIMS)
    assert rate(m, repeated((15.0, 15.0))) == 1.0
    assert rate(m, repeated((11.0, 11.0))) == 0.0
    nan = np.full((12, 2), np.nan)
    assert rate(m, repeated((11.0, 11.0)), repeated((15.0, 15.0)), nan) == 0.5  # 2 modes
    assert np.isnan(rate(m, nan))
    # the hole's polygon first: A fills over it
    m2 = DrivableMask.of([(square(12, 12, 18, 18), [square(14, 14, 16, 16)]), (square(10, 10, 20, 20), [])],
                         "test", DIMS)
    assert rate(m2, repeated((15.0, 15.0))) == 0.0


def _random_polygon(rng: np.random.Generator, dims: tuple[float, float]) -> tuple[np.ndarray, list[np.ndarray]]:
    while True:
        c = rng.uniform(-3, np.array(dims) + 3)
        n = int(rng.integers(3, 12))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        r = rng.uniform(0.3, 8.0, n)
        ext = c + np.stack([np.cos(ang), np.sin(ang)], 1) * r[:, None]
        if Polygon(ext).is_valid:
            break
    holes = []
    if rng.random() < 0.3:
        a = np.linspace(0, 2 * np.pi, 6, endpoint=False)
        hole = c + np.stack([np.cos(a), np.sin(a)], 1) * 0.25 * r.min()
        if Polygon(ext, [hole]).is_valid:  # a star with wide gaps may not hold it
            holes.append(hole)
    return ext, holes


@pytest.mark.parametrize("seed", range(40))
def test_the_window_raster_equals_the_whole_canvas(seed: int) -> None:
    """Random star polygons (some with holes, overlapping, crossing the canvas edges): every
    window's pixels equal those of cv2.fillPoly of the same rings on the whole canvas."""
    rng = np.random.default_rng(seed)
    dims = (float(rng.uniform(8, 40)), float(rng.uniform(8, 40)))
    polys = [_random_polygon(rng, dims) for _ in range(int(rng.integers(1, 9)))]
    m = DrivableMask.of(polys, "test", dims)
    full = np.zeros(m.canvas, np.uint8)
    for ext, holes in m.rings:
        cv2.fillPoly(full, ext, 1)
        if holes:
            cv2.fillPoly(full, holes, 0)
    rows, cols = m.canvas
    for _ in range(5):
        r0, c0 = int(rng.integers(0, rows)), int(rng.integers(0, cols))
        r1, c1 = min(rows - 1, r0 + int(rng.integers(0, 40))), min(cols - 1, c0 + int(rng.integers(0, 40)))
        rr, cc = np.meshgrid(np.arange(r0, r1 + 1), np.arange(c0, c1 + 1), indexing="ij")
        assert np.array_equal(m.lookup(rr.ravel(), cc.ravel()), full[rr.ravel(), cc.ravel()].astype(bool))
    win, raster = m.raster(np.array([0, 0, rows - 1, cols - 1]))
    assert win.tolist() == [0, 0, rows - 1, cols - 1] and np.array_equal(raster, full)


def test_stored_polygons_round_trip_and_a_missing_file_names_location_and_file(tmp_path) -> None:
    polys = Polygons(["a", "a", "b"], [square(0, 0, 1, 1), square(2, 2, 4, 4), square(5, 5, 6, 7)],
                     [[], [square(2.5, 2.5, 3, 3), square(3.2, 3.2, 3.5, 3.5)], []])
    write_drivable_area(polys, tmp_path)
    back = read_drivable_area(tmp_path / "drivable_area.parquet", "boston-seaport")
    assert len(back) == 3
    for (ext, holes), e, h in zip(back, polys.exteriors, polys.holes):
        assert np.array_equal(ext, e) and len(holes) == len(h)
        assert all(np.array_equal(a, b) for a, b in zip(holes, h))
    missing = tmp_path / "nowhere" / "drivable_area.parquet"
    with pytest.raises(DataError, match=r"nowhere/drivable_area\.parquet: no drivable area for location "
                                        r"'singapore-onenorth'"):
        read_drivable_area(missing, "singapore-onenorth")


def test_a_location_the_devkit_has_no_canvas_for_is_refused() -> None:
    with pytest.raises(DataError, match="location 'mars'.*four nuScenes maps"):
        DrivableMask.of([(square(0, 0, 1, 1), [])], "mars")
