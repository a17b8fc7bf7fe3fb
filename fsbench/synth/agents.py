"""Population and motion of the synthetic world: lane-following traffic under an intelligent
driver model with traffic lights, pedestrians on sidewalks and crossings, parked vehicles and
static objects.

Everything is simulated on one time grid per scene (``dt`` = 0.2 s, starting ``burn_in_s``
before the first sample so that queues have formed) and vectorised over agents; only the set-up
of an agent (its route, its size) is done once per agent.
"""

from __future__ import annotations

import dataclasses
from typing import Final

import numpy as np

from fsbench.synth.roads import (
    LANE_WIDTH_M,
    PARKING_OFFSET_M,
    SIDEWALK_OFFSET_M,
    Path,
    RoadNetwork,
    route,
)

# (w, l, h) means in metres and relative log-normal spread, close to nuScenes' per-class means.
SIZE_PRIORS: Final[dict[str, tuple[tuple[float, float, float], float]]] = {
    "vehicle.car": ((1.95, 4.62, 1.73), 0.08),
    "vehicle.truck": ((2.52, 6.9, 2.85), 0.18),
    "vehicle.bus.rigid": ((2.95, 11.1, 3.47), 0.07),
    "vehicle.bus.bendy": ((2.95, 17.5, 3.3), 0.04),
    "vehicle.trailer": ((2.9, 12.3, 3.9), 0.15),
    "vehicle.construction": ((2.85, 6.4, 3.2), 0.18),
    "vehicle.motorcycle": ((0.77, 2.1, 1.47), 0.1),
    "vehicle.bicycle": ((0.61, 1.7, 1.3), 0.08),
    "vehicle.emergency.police": ((2.0, 5.0, 1.8), 0.05),
    "vehicle.emergency.ambulance": ((2.3, 6.3, 2.5), 0.05),
    "human.pedestrian.adult": ((0.67, 0.73, 1.77), 0.1),
    "human.pedestrian.child": ((0.5, 0.5, 1.25), 0.1),
    "human.pedestrian.construction_worker": ((0.7, 0.75, 1.78), 0.1),
    "human.pedestrian.police_officer": ((0.7, 0.75, 1.8), 0.08),
    "human.pedestrian.stroller": ((0.6, 0.95, 1.1), 0.1),
    "human.pedestrian.wheelchair": ((0.7, 1.1, 1.3), 0.08),
    "human.pedestrian.personal_mobility": ((0.6, 1.0, 1.65), 0.1),
    "movable_object.barrier": ((2.5, 0.5, 0.98), 0.08),
    "movable_object.trafficcone": ((0.41, 0.41, 1.07), 0.08),
    "movable_object.pushable_pullable": ((0.6, 0.65, 1.0), 0.15),
    "movable_object.debris": ((0.5, 0.8, 0.3), 0.3),
    "static_object.bicycle_rack": ((1.6, 5.0, 1.2), 0.1),
    "animal": ((0.4, 0.8, 0.6), 0.2),
}

TRAFFIC_MIX: Final[tuple[tuple[str, float], ...]] = (
    ("vehicle.car", 0.74),
    ("vehicle.truck", 0.12),
    ("vehicle.bus.rigid", 0.035),
    ("vehicle.bus.bendy", 0.005),
    ("vehicle.motorcycle", 0.03),
    ("vehicle.bicycle", 0.04),
    ("vehicle.construction", 0.015),
    ("vehicle.emergency.police", 0.01),
    ("vehicle.emergency.ambulance", 0.005),
)
PARKED_MIX: Final[tuple[tuple[str, float], ...]] = (
    ("vehicle.car", 0.82),
    ("vehicle.truck", 0.08),
    ("vehicle.trailer", 0.05),
    ("vehicle.construction", 0.02),
    ("vehicle.motorcycle", 0.02),
    ("vehicle.bus.rigid", 0.01),
)
PEDESTRIAN_MIX: Final[tuple[tuple[str, float], ...]] = (
    ("human.pedestrian.adult", 0.93),
    ("human.pedestrian.child", 0.02),
    ("human.pedestrian.police_officer", 0.005),
    ("human.pedestrian.stroller", 0.01),
    ("human.pedestrian.wheelchair", 0.005),
    ("human.pedestrian.personal_mobility", 0.01),
    ("human.pedestrian.construction_worker", 0.02),
)

MOVING_SPEED_MPS: Final[float] = 0.5
"""Vehicles faster than this are ``vehicle.moving``, slower ones ``vehicle.stopped``."""
WALKING_SPEED_MPS: Final[float] = 0.25


@dataclasses.dataclass(frozen=True)
class SceneTimes:
    """Simulation grid of one scene. Times are seconds relative to the first sample."""

    dt: float
    burn_in_s: float
    end_s: float

    @property
    def grid(self) -> np.ndarray:
        n = int(round((self.end_s + self.burn_in_s) / self.dt)) + 2
        return -self.burn_in_s + self.dt * np.arange(n)


def pick(rng: np.random.Generator, mix: tuple[tuple[str, float], ...], n: int) -> np.ndarray:
    names = np.array([m[0] for m in mix], dtype=object)
    p = np.array([m[1] for m in mix])
    return names[rng.choice(len(mix), size=n, p=p / p.sum())]


def sample_sizes(rng: np.random.Generator, categories: np.ndarray) -> np.ndarray:
    """(w, l, h) per category name (N, 3), log-normal around :data:`SIZE_PRIORS`."""
    mean = np.array([SIZE_PRIORS[c][0] for c in categories], dtype=np.float64).reshape(-1, 3)
    spread = np.array([SIZE_PRIORS[c][1] for c in categories], dtype=np.float64).reshape(-1, 1)
    common = rng.normal(0.0, 1.0, (len(categories), 1))
    own = rng.normal(0.0, 0.5, (len(categories), 3))
    return mean * np.exp(spread * (common + own))


# ---------------------------------------------------------------------------- lane traffic
@dataclasses.dataclass
class LaneTraffic:
    category: np.ndarray  # (V,)
    size: np.ndarray  # (V, 3) idm envelope (w, l, h); for truck+trailer the combined length
    paths: list[Path]
    v_desired: np.ndarray  # (V,)
    trailer_length: np.ndarray  # (V,) 0 where no trailer


def spawn_traffic(network: RoadNetwork, rng: np.random.Generator, region: np.ndarray,
                  radius_m: float, density_per_m: float, ego_lane: int, ego_frac: float,
                  ego_path: Path, min_length_m: float) -> LaneTraffic:
    """Ego (index 0, on ``ego_path``) plus vehicles and cyclists spawned on road lanes whose
    spawn point lies within ``radius_m`` of a ``region`` point."""
    cats: list[str] = ["vehicle.car"]
    spawn: list[tuple[int, float]] = [(ego_lane, ego_frac)]
    for lane in network.lanes:
        if lane.kind != "road":
            continue
        length = lane.length
        gaps = rng.exponential(1.0 / density_per_m, int(length * density_per_m * 3) + 3) + 9.0
        pos = np.cumsum(gaps) - rng.uniform(0, 9.0)
        pos = pos[(pos > 2.0) & (pos < length - 2.0)]
        if len(pos) == 0:
            continue
        frac = pos / length
        pts = lane.points[0] + (lane.points[-1] - lane.points[0]) * frac[:, None]
        d = np.min(np.linalg.norm(pts[:, None, :] - region[None], axis=2), axis=1)
        keep = d < radius_m
        if lane.id == ego_lane:
            keep &= np.abs(pos - ego_frac * length) > 18.0
        spawn += [(lane.id, float(f)) for f in frac[keep]]
    cats += list(pick(rng, TRAFFIC_MIX, len(spawn) - 1))
    category = np.array(cats, dtype=object)
    size = sample_sizes(rng, category)
    size[0] = (1.73, 4.08, 1.56)  # the ego: a Renault Zoe, as in nuScenes
    trailer = np.zeros(len(category))
    with_trailer = (category == "vehicle.truck") & (rng.random(len(category)) < 0.3)
    trailer[with_trailer] = sample_sizes(rng, np.array(["vehicle.trailer"] * int(with_trailer.sum()),
                                                       dtype=object))[:, 1]
    size[:, 1] += np.where(trailer > 0, trailer + 0.5, 0.0)
    speed_limit = np.array([network.lanes[lane].speed_limit_mps for lane, _ in spawn])
    factor = rng.uniform(0.75, 1.1, len(category))
    factor[np.isin(category, ["vehicle.truck", "vehicle.bus.rigid", "vehicle.bus.bendy",
                              "vehicle.construction"])] *= 0.85
    v_desired = speed_limit * factor
    bikes = category == "vehicle.bicycle"
    v_desired[bikes] = rng.uniform(3.0, 6.5, int(bikes.sum()))
    v_desired[0] = speed_limit[0] * rng.uniform(0.75, 0.95)
    paths = [ego_path]
    for k, (lane, frac) in enumerate(spawn[1:], start=1):
        lane_index = network.lanes[lane].lane_index
        n_lanes = network.roads[network.lanes[lane].road].n_lanes
        offset = 1.5 if bikes[k] and lane_index == n_lanes - 1 else 0.0
        paths.append(route(network, rng, lane, frac, min_length_m + trailer[k], lateral_offset_m=offset))
    return LaneTraffic(category=category, size=size, paths=paths, v_desired=v_desired,
                       trailer_length=trailer)


def stack_paths(paths: list[Path]) -> tuple[np.ndarray, ...]:
    n = max(len(p.xy) for p in paths)
    a = len(paths)
    xy = np.empty((a, n, 2))
    heading = np.empty((a, n))
    cap = np.empty((a, n))
    smax = max(len(p.stop_s) for p in paths)
    stop_s = np.full((a, smax), np.inf)
    stop_node = np.zeros((a, smax), dtype=np.int64)
    stop_axis = np.zeros((a, smax), dtype=np.int64)
    for i, p in enumerate(paths):
        k = len(p.xy)
        xy[i, :k], xy[i, k:] = p.xy, p.xy[-1]
        heading[i, :k], heading[i, k:] = p.heading, p.heading[-1]
        cap[i, :k], cap[i, k:] = p.speed_cap, 0.0
        m = len(p.stop_s)
        stop_s[i, :m], stop_node[i, :m], stop_axis[i, :m] = p.stop_s, p.stop_node, p.stop_axis
    return xy, heading, cap, stop_s, stop_node, stop_axis


def along_paths(xy: np.ndarray, heading: np.ndarray, s: np.ndarray, ds: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (A, ..., 2) and headings at arc lengths ``s`` (A, ...) on stacked paths."""
    n = xy.shape[1]
    f = np.clip(s / ds, 0.0, n - 1.000001)
    i0 = np.floor(f).astype(np.int64)
    w = (f - i0)[..., None]
    rows = np.arange(xy.shape[0]).reshape((-1,) + (1,) * (s.ndim - 1))
    p = xy[rows, i0] * (1 - w) + xy[rows, i0 + 1] * w
    h0, h1 = heading[rows, i0], heading[rows, i0 + 1]
    h = h0 + np.angle(np.exp(1j * (h1 - h0))) * w[..., 0]
    return p, h


REFRESH_STEPS: Final[int] = 5
CANDIDATES: Final[int] = 6
CANDIDATE_RANGE_M: Final[float] = 70.0


def _offsets(other: np.ndarray, pos: np.ndarray, cos_h: np.ndarray, sin_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitudinal and absolute lateral offsets (V, K) of points ``other`` (V or 1, K, 2) from
    vehicles at ``pos`` (V, 2) with heading cosines/sines (V,)."""
    dx = other[..., 0] - pos[:, None, 0]
    dy = other[..., 1] - pos[:, None, 1]
    return dx * cos_h[:, None] + dy * sin_h[:, None], np.abs(-dx * sin_h[:, None] + dy * cos_h[:, None])


def _candidates(pos: np.ndarray, cos_h: np.ndarray, sin_h: np.ndarray, other: np.ndarray,
                other_heading: np.ndarray | None, *, exclude_self: bool) -> np.ndarray:
    """Indices (V, K) of the K nearest objects ahead of each vehicle within a corridor (-1 pads).

    ``pos`` (V, 2) with heading cosines/sines (V,); ``other`` (O, 2) positions; when
    ``other_heading`` (O,) is given, only objects heading the same way (within 60 degrees) count.
    """
    lon, lat = _offsets(other[None], pos, cos_h, sin_h)
    ok = (lon > -3.0) & (lon < CANDIDATE_RANGE_M) & (lat < 4.5)
    if other_heading is not None:
        ok &= (cos_h[:, None] * np.cos(other_heading)[None] + sin_h[:, None] * np.sin(other_heading)[None]) > 0.4
    if exclude_self:
        np.fill_diagonal(ok, False)
    key = np.where(ok, lon, np.inf)
    k = min(CANDIDATES, other.shape[0])
    idx = np.argsort(key, axis=1, kind="stable")[:, :k]
    return np.where(np.isfinite(np.take_along_axis(key, idx, axis=1)), idx, -1)


def simulate_traffic(network: RoadNetwork, traffic: LaneTraffic, times: SceneTimes,
                     obstacles_xy: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Intelligent-driver-model traffic with traffic lights and pedestrian obstacles.

    ``obstacles_xy`` (P, G, 2) are pedestrian positions on the grid (NaN when absent). Returns arc
    length ``s`` and speed ``v``, both (V, G) on the grid.
    """
    grid = times.grid
    dt = times.dt
    xy, heading, cap, stop_s, stop_node, stop_axis = stack_paths(traffic.paths)
    ds = traffic.paths[0].ds
    # speed cap looked ahead ~25 m so that vehicles slow down before a curve, not in it
    look = int(25.0 / ds)
    cap_ahead = cap.copy()
    for k in range(1, look + 1, 2):
        cap_ahead[:, :-k] = np.minimum(cap_ahead[:, :-k], cap[:, k:] + 0.35 * k * ds)
    v_count = len(traffic.category)
    length = traffic.size[:, 1]
    width = traffic.size[:, 0]
    a_max = np.where(np.isin(traffic.category, ["vehicle.truck", "vehicle.bus.rigid",
                                                "vehicle.bus.bendy"]), 1.0, 1.6)
    b_comf = 2.0
    gap0 = rng.uniform(1.5, 3.0, v_count)
    headway = rng.uniform(1.0, 1.8, v_count)
    s = np.zeros(v_count)
    # start slower than desired so that the burn-in builds realistic queues
    v = traffic.v_desired * rng.uniform(0.3, 0.9, v_count)
    out_s = np.empty((v_count, len(grid)))
    out_v = np.empty((v_count, len(grid)))
    half_len = 0.5 * length
    n_pts = xy.shape[1]
    rows = np.arange(v_count)
    n_ped = obstacles_xy.shape[0]
    for g, t in enumerate(grid):
        pos, hdg = along_paths(xy, heading, s, ds)
        cos_h, sin_h = np.cos(hdg), np.sin(hdg)
        if g % REFRESH_STEPS == 0:
            # every REFRESH_STEPS steps: the few vehicles and pedestrians that could be in the
            # way during the next second, so that each step only looks at (V, K) pairs
            veh_cand = _candidates(pos, cos_h, sin_h, pos, hdg, exclude_self=True)
            ped_cand = (_candidates(pos, cos_h, sin_h, np.nan_to_num(obstacles_xy[:, g], nan=1e9), None,
                                    exclude_self=False) if n_ped else None)
        j = veh_cand
        lon, lat = _offsets(pos[j], pos, cos_h, sin_h)
        cos_dh = np.cos(hdg[j] - hdg[:, None])
        cand = (lon > 0) & (lat < 0.5 * (width[:, None] + width[j]) + 0.4) & (cos_dh > 0.5) & (j >= 0)
        gap = np.where(cand, lon - 0.5 * (length[:, None] + length[j]), np.inf)
        best = np.argmin(gap, axis=1)
        lead_gap = gap[rows, best]
        lead_j = j[rows, best]
        lead_v = np.where(np.isfinite(lead_gap), v[lead_j] * cos_dh[rows, best], 0.0)
        # red lights: a virtual stopped vehicle at the stop line, if we can still stop for it
        front = s + half_len
        to_stop = stop_s - front[:, None]
        red = network.green_axis(stop_node, t) != stop_axis
        stoppable = to_stop > (v**2 / (2 * 4.0))[:, None]
        stop_gap = np.where((to_stop > -0.5) & red & stoppable, to_stop, np.inf).min(axis=1)
        # pedestrians on the road ahead
        if ped_cand is not None:
            plon, plat = _offsets(obstacles_xy[:, g][ped_cand], pos, cos_h, sin_h)
            hit = (plon > 0) & (plat < 0.5 * width[:, None] + 0.8) & (plon < 40.0) & (ped_cand >= 0)
            ped_gap = np.where(hit, plon - half_len[:, None] - 0.5, np.inf).min(axis=1)
        else:
            ped_gap = np.full(v_count, np.inf)
        use_stop = np.minimum(stop_gap, ped_gap) < lead_gap
        gap_eff = np.where(use_stop, np.minimum(stop_gap, ped_gap), lead_gap)
        dv = v - np.where(use_stop, 0.0, lead_v)
        idx = np.clip((s / ds).astype(np.int64), 0, n_pts - 1)
        v0 = np.maximum(np.minimum(traffic.v_desired, cap_ahead[rows, idx]), 0.5)
        s_star = gap0 + np.maximum(0.0, v * headway + v * dv / (2 * np.sqrt(a_max * b_comf)))
        interaction = np.where(np.isfinite(gap_eff), (s_star / np.maximum(gap_eff, 0.1)) ** 2, 0.0)
        acc = a_max * (1 - (v / v0) ** 4 - interaction)
        acc = np.clip(acc, -8.0, a_max)
        out_s[:, g] = s
        out_v[:, g] = v
        v_new = np.maximum(v + acc * dt, 0.0)
        s = s + 0.5 * (v + v_new) * dt
        v = v_new
    return out_s, out_v


# ---------------------------------------------------------------------------- pedestrians
def _sidewalk_point(network: RoadNetwork, rng: np.random.Generator, region: np.ndarray, radius_m: float, n: int):
    """``n`` random points on sidewalk centrelines near ``region``.

    Returns points (n, 2), the along-road unit direction (n, 2), the towards-curb unit normal
    (n, 2) and the directed road index (n,).
    """
    centers = np.array([(r.start + r.end) * 0.5 for r in network.roads])
    d = np.min(np.linalg.norm(centers[:, None] - region[None], axis=2), axis=1)
    near = np.flatnonzero(d < radius_m + 60.0)
    roads = near[rng.integers(0, len(near), n)]
    pts = np.empty((n, 2))
    dirs = np.empty((n, 2))
    curb = np.empty((n, 2))
    for k, r in enumerate(roads):
        road = network.roads[r]
        f = rng.uniform(0.05, 0.95)
        pts[k] = road.start + (road.end - road.start) * f + road.curb_offset(SIDEWALK_OFFSET_M)
        dirs[k] = road.direction
        curb[k] = road.right
    return pts, dirs, curb, roads


def pedestrian_paths(network: RoadNetwork, rng: np.random.Generator, region: np.ndarray,
                     radius_m: float, n: int, times: SceneTimes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Walking pedestrians: along a sidewalk, sometimes across the road, with pauses.

    Returns positions (n, G, 2), headings (n, G) and speeds (n, G) on the grid.
    """
    grid = times.grid
    g = len(grid)
    if n == 0:
        return np.zeros((0, g, 2)), np.zeros((0, g)), np.zeros((0, g))
    start, along, curb, roads = _sidewalk_point(network, rng, region, radius_m, n)
    sign = np.where(rng.random(n) < 0.5, 1.0, -1.0)[:, None]
    along = along * sign
    leg1 = rng.uniform(3.0, 40.0, n)
    cross = rng.random(n) < 0.45
    width = np.array([2 * (network.roads[r].half_width + SIDEWALK_OFFSET_M) for r in roads])
    p1 = start + along * leg1[:, None]
    p2 = np.where(cross[:, None], p1 - curb * width[:, None], p1 + along * 2.0)
    sign2 = np.where(rng.random(n) < 0.5, 1.0, -1.0)[:, None]
    p3 = p2 + along * sign2 * rng.uniform(10.0, 50.0, n)[:, None]
    wp = np.stack([start, p1, p2, p3], axis=1) + rng.normal(0.0, 0.3, (n, 4, 2))
    seg = np.linalg.norm(np.diff(wp, axis=1), axis=2)
    cum = np.concatenate([np.zeros((n, 1)), np.cumsum(seg, axis=1)], axis=1)
    speed = np.clip(rng.normal(1.35, 0.25, n), 0.6, 2.2)
    v = np.repeat(speed[:, None], g, axis=1)
    # one pause per pedestrian (waiting to cross, window shopping), at a random time
    pause_at = rng.uniform(grid[0], grid[-1], n)
    pause_len = np.where(rng.random(n) < 0.5, rng.uniform(1.5, 8.0, n), 0.0)
    in_pause = (grid[None] >= pause_at[:, None]) & (grid[None] < (pause_at + pause_len)[:, None])
    v[in_pause] = 0.0
    # small speed wobble so that walking is not perfectly constant
    v *= 1.0 + 0.08 * np.sin(2 * np.pi * grid[None] / rng.uniform(1.5, 4.0, (n, 1)) + rng.uniform(0, 6.3, (n, 1)))
    s = np.concatenate([np.zeros((n, 1)), np.cumsum(v[:, :-1] * times.dt, axis=1)], axis=1)
    s = np.minimum(s, cum[:, -1:] - 1e-6)
    seg_i = np.stack([np.searchsorted(cum[k], s[k], side="right") - 1 for k in range(n)])
    seg_i = np.clip(seg_i, 0, 2)
    rows = np.arange(n)[:, None]
    frac = (s - cum[rows, seg_i]) / np.maximum(seg[rows, seg_i], 1e-9)
    a, b = wp[rows, seg_i], wp[rows, seg_i + 1]
    pos = a + (b - a) * frac[..., None]
    heading = np.arctan2(b[..., 1] - a[..., 1], b[..., 0] - a[..., 0])
    at_end = s >= cum[:, -1:] - 1e-3
    v = np.where(at_end, 0.0, v)
    return pos, heading, v


# ---------------------------------------------------------------------------- static objects
@dataclasses.dataclass
class StaticObjects:
    category: list[str] = dataclasses.field(default_factory=list)
    xy: list[np.ndarray] = dataclasses.field(default_factory=list)
    yaw: list[float] = dataclasses.field(default_factory=list)
    size: list[np.ndarray] = dataclasses.field(default_factory=list)
    attribute: list[str] = dataclasses.field(default_factory=list)

    def add(self, category: str, xy: np.ndarray, yaw: float, size: np.ndarray, attribute: str = "") -> None:
        self.category.append(category)
        self.xy.append(np.asarray(xy, dtype=np.float64))
        self.yaw.append(float(yaw))
        self.size.append(np.asarray(size, dtype=np.float64))
        self.attribute.append(attribute)


def static_objects(network: RoadNetwork, rng: np.random.Generator, region: np.ndarray,
                   radius_m: float, density: float) -> StaticObjects:
    """Parked vehicles, construction zones (barriers, cones, workers, machines), median
    barriers, bicycle racks with bicycles, bins, debris, standing pedestrians and animals."""
    objs = StaticObjects()

    def size_of(cat: str) -> np.ndarray:
        return sample_sizes(rng, np.array([cat], dtype=object))[0]

    # parked vehicles in the parking strip, in stretches
    centers = np.array([(r.start + r.end) * 0.5 for r in network.roads])
    near = np.flatnonzero(np.min(np.linalg.norm(centers[:, None] - region[None], axis=2), axis=1)
                          < radius_m + 60.0)
    for r in near:
        road = network.roads[r]
        length = float(np.linalg.norm(road.end - road.start))
        heading = float(np.arctan2(road.direction[1], road.direction[0]))
        if rng.random() < 0.45 * density:
            a, b = sorted(rng.uniform(0.0, length, 2))
            x = a
            while x < b:
                cat = str(pick(rng, PARKED_MIX, 1)[0])
                size = size_of(cat)
                x += size[1] * 0.5
                if x > b:
                    break
                pos = road.curb_point(x, PARKING_OFFSET_M - 0.2)
                yaw = heading + np.pi if rng.random() < 0.06 else heading
                attr = "cycle.without_rider" if cat == "vehicle.motorcycle" else "vehicle.parked"
                objs.add(cat, pos + rng.normal(0, 0.15, 2), yaw + rng.normal(0, 0.03), size, attr)
                x += size[1] * 0.5 + rng.uniform(0.8, 4.0)
        # construction zone along the curb lane
        if rng.random() < 0.08 * density:
            a = rng.uniform(0.0, max(length - 40.0, 1.0))
            zone = rng.uniform(15.0, 40.0)
            x = a
            while x < a + zone:
                p = road.curb_point(x, PARKING_OFFSET_M - 0.3)
                objs.add("movable_object.barrier", p + rng.normal(0, 0.05, 2),
                         heading + np.pi / 2 + rng.normal(0, 0.05), size_of("movable_object.barrier"))
                x += rng.uniform(2.55, 2.9)
            for x in np.arange(a - 6.0, a + zone + 6.0, rng.uniform(2.5, 4.0)):
                objs.add("movable_object.trafficcone", road.curb_point(x, 0.2) + rng.normal(0, 0.1, 2),
                         rng.uniform(-np.pi, np.pi), size_of("movable_object.trafficcone"))
            for _ in range(int(rng.integers(0, 3))):
                p = road.curb_point(rng.uniform(a, a + zone), PARKING_OFFSET_M + 2.0)
                objs.add("vehicle.construction", p, heading + rng.normal(0, 0.3), size_of("vehicle.construction"),
                         "vehicle.parked")
            for _ in range(int(rng.integers(1, 4))):
                cat = "human.pedestrian.construction_worker"
                p = road.curb_point(rng.uniform(a, a + zone), PARKING_OFFSET_M + 1.0)
                objs.add(cat, p, rng.uniform(-np.pi, np.pi), size_of(cat), "pedestrian.standing")
        # median barriers on some arterials (written once, on one of the two directions)
        if road.n_lanes == 2 and road.a < road.b and rng.random() < 0.12 * density:
            a, b = sorted(rng.uniform(0.0, length, 2))
            for x in np.arange(a, b, 2.6):
                p = road.start + road.direction * x
                objs.add("movable_object.barrier", p + rng.normal(0, 0.03, 2), heading + np.pi / 2,
                         size_of("movable_object.barrier"))
        # bicycle rack on the sidewalk
        if rng.random() < 0.05 * density:
            x = rng.uniform(5.0, max(length - 5.0, 6.0))
            rack_len = rng.uniform(3.0, 9.0)
            rack = np.array([1.6, rack_len, 1.2])
            center = road.curb_point(x, SIDEWALK_OFFSET_M + 1.8)
            objs.add("static_object.bicycle_rack", center, heading, rack)
            for k in np.arange(-rack_len / 2 + 0.4, rack_len / 2 - 0.3, 0.75):
                if rng.random() < 0.55:
                    cat = "vehicle.bicycle" if rng.random() < 0.9 else "vehicle.motorcycle"
                    size = size_of(cat)
                    size[2] = min(size[2], 1.15)
                    objs.add(cat, center + road.direction * k + rng.normal(0, 0.08, 2),
                             heading + np.pi / 2 + rng.normal(0, 0.08), size, "cycle.without_rider")
        # bins, loose bicycles, debris
        for _ in range(rng.poisson(0.4 * density)):
            p = road.curb_point(rng.uniform(0, length), SIDEWALK_OFFSET_M + 1.5)
            objs.add("movable_object.pushable_pullable", p, rng.uniform(-np.pi, np.pi),
                     size_of("movable_object.pushable_pullable"))
        if rng.random() < 0.05 * density:
            p = road.curb_point(rng.uniform(0, length), SIDEWALK_OFFSET_M + 1.0)
            objs.add("vehicle.bicycle", p, heading + np.pi / 2, size_of("vehicle.bicycle"), "cycle.without_rider")
        if rng.random() < 0.04:
            p = road.curb_point(rng.uniform(0, length), -LANE_WIDTH_M * 0.3)
            objs.add("movable_object.debris", p, rng.uniform(-np.pi, np.pi), size_of("movable_object.debris"))
    # loose cones near intersections
    d_nodes = np.min(np.linalg.norm(network.nodes[:, None] - region[None], axis=2), axis=1)
    for node in np.flatnonzero(d_nodes < radius_m):
        for _ in range(rng.poisson(0.25 * density)):
            p = network.nodes[node] + rng.normal(0, network.node_radius[node] * 0.7, 2)
            objs.add("movable_object.trafficcone", p, rng.uniform(-np.pi, np.pi),
                     size_of("movable_object.trafficcone"))
    # standing / sitting pedestrians in small groups
    n_groups = rng.poisson(10 * density)
    if n_groups:
        pts, _, _, _ = _sidewalk_point(network, rng, region, radius_m, n_groups)
        for p in pts:
            for _ in range(int(rng.integers(1, 4))):
                cat = str(pick(rng, PEDESTRIAN_MIX[:2], 1)[0])
                attr = "pedestrian.sitting_lying_down" if rng.random() < 0.08 else "pedestrian.standing"
                objs.add(cat, p + rng.normal(0, 0.7, 2), rng.uniform(-np.pi, np.pi), size_of(cat), attr)
    if rng.random() < 0.05:
        pts, _, _, _ = _sidewalk_point(network, rng, region, radius_m, 1)
        objs.add("animal", pts[0], rng.uniform(-np.pi, np.pi), size_of("animal"))
    return objs
