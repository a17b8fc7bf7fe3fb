"""One synthetic scene: the ego drive, the traffic around it and the annotations of each sample.

:func:`generate_scene` is a pure function of (config, scene index, road network): it draws from
its own random stream, so scene k is the same whatever the number of scenes.
"""

from __future__ import annotations

import dataclasses
from typing import Final

import numpy as np

from fsbench.synth.agents import (
    MOVING_SPEED_MPS,
    PEDESTRIAN_MIX,
    WALKING_SPEED_MPS,
    SceneTimes,
    along_paths,
    pedestrian_paths,
    pick,
    sample_sizes,
    simulate_traffic,
    spawn_traffic,
    stack_paths,
    static_objects,
)
from fsbench.synth.config import SynthConfig
from fsbench.synth.roads import RoadNetwork, route
from fsbench.synth.sensing import camera_visibility, point_counts, visible_fraction
from fsbench.synth.tokens import stream_seed

LIDAR_OFFSET_M: Final[tuple[float, float, float]] = (0.985793, 0.0, 1.84019)
"""LIDAR_TOP position in the ego frame (the value of the real nuScenes car)."""
SAMPLE_INTERVAL_S: Final[float] = 0.5
SIM_DT_S: Final[float] = 0.2
BURN_IN_S: Final[float] = 6.0
VEHICLE_OPACITY: Final[float] = 0.85
"""Share of lidar rays and camera pixels a vehicle stops (the rest pass through its windows)."""

PEDESTRIAN_ATTRIBUTE_CATEGORIES: Final[frozenset[str]] = frozenset(
    {
        "human.pedestrian.adult",
        "human.pedestrian.child",
        "human.pedestrian.construction_worker",
        "human.pedestrian.police_officer",
    }
)


@dataclasses.dataclass
class SceneData:
    """Everything the writer and the detector need of one scene.

    Sample arrays have length S; annotation arrays length N (one row per annotated box) and are
    sorted by (agent, sample), so consecutive rows of the same agent form its prev/next chain.
    """

    index: int
    location: str
    sample_time_s: np.ndarray  # (S,) relative to the first sample
    ego_xy: np.ndarray  # (S, 2) ego pose at the samples
    ego_yaw: np.ndarray  # (S,)
    ego_grid_t: np.ndarray  # (G,) simulation grid (for ego poses at sensor times)
    ego_grid_xy: np.ndarray  # (G, 2)
    ego_grid_yaw: np.ndarray  # (G,)
    agent: np.ndarray  # (N,) agent index (instance)
    sample: np.ndarray  # (N,) sample index in the scene
    category: np.ndarray  # (N,) category name
    translation: np.ndarray  # (N, 3)
    size: np.ndarray  # (N, 3) (w, l, h)
    yaw: np.ndarray  # (N,)
    attribute: np.ndarray  # (N,) attribute name or ''
    visibility_token: np.ndarray  # (N,) '1'..'4'
    camera_visible: np.ndarray  # (N,) camera visible fraction in [0, 1]
    num_lidar_pts: np.ndarray  # (N,)
    num_radar_pts: np.ndarray  # (N,)
    description: str

    def ego_pose_at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ego xy (T, 2) and yaw (T,) at times ``t_s`` (relative to the first sample)."""
        x = np.interp(t_s, self.ego_grid_t, self.ego_grid_xy[:, 0])
        y = np.interp(t_s, self.ego_grid_t, self.ego_grid_xy[:, 1])
        yaw = np.interp(t_s, self.ego_grid_t, np.unwrap(self.ego_grid_yaw))
        return np.stack([x, y], 1), np.angle(np.exp(1j * yaw))


def _interp_grid(grid: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` (A, G, ...) on ``grid`` (G,) at times ``t`` (Q,)."""
    f = np.clip((t - grid[0]) / (grid[1] - grid[0]), 0, len(grid) - 1.000001)
    i0 = np.floor(f).astype(np.int64)
    w = (f - i0).reshape((1, -1) + (1,) * (values.ndim - 2))
    return values[:, i0] * (1 - w) + values[:, i0 + 1] * w


def generate_scene(config: SynthConfig, index: int, network: RoadNetwork) -> SceneData:
    """Simulate scene ``index`` on ``network``."""
    rng = np.random.default_rng(stream_seed(config.seed, "scene", index))
    n_samples = config.samples_per_scene
    intervals = SAMPLE_INTERVAL_S + np.clip(rng.normal(0.0, 0.008, n_samples - 1), -0.03, 0.03)
    sample_t = np.concatenate([[0.0], np.cumsum(intervals)]).round(6)
    times = SceneTimes(dt=SIM_DT_S, burn_in_s=BURN_IN_S, end_s=float(sample_t[-1]) + SIM_DT_S)
    grid = times.grid
    span_s = float(grid[-1] - grid[0])
    traffic_density = rng.uniform(0.6, 1.4)
    ped_density = rng.uniform(0.2, 1.6)
    static_density = rng.uniform(0.5, 1.5)

    # the ego: a road lane near the middle of the map
    road_lanes = [lane for lane in network.lanes if lane.kind == "road"]
    mid = np.array([(lane.points[0] + lane.points[-1]) * 0.5 for lane in road_lanes])
    central = np.flatnonzero(np.linalg.norm(mid - network.center, axis=1) < 260.0)
    ego_lane = road_lanes[int(central[rng.integers(len(central))])].id
    ego_frac = float(rng.uniform(0.0, 0.6))
    min_len = 16.0 * span_s + 60.0
    ego_path = route(network, rng, ego_lane, ego_frac, min_len)
    travel = int(min(len(ego_path.xy) - 1, (14.0 * span_s) / ego_path.ds))
    region = ego_path.xy[: travel + 1 : 20]
    radius = 95.0

    # pedestrians first: they do not react to vehicles, vehicles brake for them
    n_walkers = int(rng.poisson(30 * ped_density))
    ped_xy, ped_heading, ped_speed = pedestrian_paths(network, rng, region, radius, n_walkers, times)
    traffic = spawn_traffic(network, rng, region, radius, 0.036 * traffic_density, ego_lane,
                            ego_frac, ego_path, min_len)
    s_grid, v_grid = simulate_traffic(network, traffic, times, ped_xy, rng)
    statics = static_objects(network, rng, region, radius, static_density)

    # ---------------------------------------------------------------- states at the samples
    xy_paths, heading_paths, *_ = stack_paths(traffic.paths)
    ds = traffic.paths[0].ds
    s_q = _interp_grid(grid, s_grid, sample_t)  # (V, S)
    v_q = _interp_grid(grid, v_grid, sample_t)
    length = traffic.size[:, 1]
    has_trailer = traffic.trailer_length > 0
    truck_len = np.where(has_trailer, length - traffic.trailer_length - 0.5, length)
    s_front = s_q + (0.5 * (length - truck_len))[:, None]
    veh_xy, veh_yaw = along_paths(xy_paths, heading_paths, s_front, ds)
    veh_size = traffic.size.copy()
    veh_size[:, 1] = truck_len
    moving_attr = np.where(v_q > MOVING_SPEED_MPS, "vehicle.moving", "vehicle.stopped").astype(object)
    cycles = np.isin(traffic.category, ["vehicle.bicycle", "vehicle.motorcycle"])
    moving_attr[cycles] = "cycle.with_rider"
    # (category, size, xy, yaw, speed, attribute) of each kind of agent, concatenated below
    parts = [(traffic.category, veh_size, veh_xy, veh_yaw, v_q, moving_attr)]
    if has_trailer.any():
        rows = np.flatnonzero(has_trailer)
        s_tr = s_q[rows] - (0.5 * (length[rows] - traffic.trailer_length[rows]))[:, None]
        tr_xy, tr_yaw = along_paths(xy_paths[rows], heading_paths[rows], s_tr, ds)
        tr_cat = np.array(["vehicle.trailer"] * len(rows), dtype=object)
        tr_size = sample_sizes(rng, tr_cat)
        tr_size[:, 1] = traffic.trailer_length[rows]
        parts.append((tr_cat, tr_size, tr_xy, tr_yaw, v_q[rows], moving_attr[rows]))
    if n_walkers:
        ped_cat = pick(rng, PEDESTRIAN_MIX, n_walkers)
        p_xy = _interp_grid(grid, ped_xy, sample_t)
        nearest = np.clip(np.round((sample_t - grid[0]) / SIM_DT_S).astype(np.int64), 0, len(grid) - 1)
        p_v = ped_speed[:, nearest]
        p_attr = np.where(p_v > WALKING_SPEED_MPS, "pedestrian.moving", "pedestrian.standing").astype(object)
        p_attr[~np.isin(ped_cat, list(PEDESTRIAN_ATTRIBUTE_CATEGORIES))] = ""
        parts.append((ped_cat, sample_sizes(rng, ped_cat), p_xy, ped_heading[:, nearest], p_v, p_attr))
    if statics.category:
        n_st = len(statics.category)
        # standing pedestrians shuffle a little and turn around now and then
        is_ped = np.array([c.startswith("human") for c in statics.category])
        jitter = np.cumsum(rng.normal(0.0, 0.04, (n_st, n_samples, 2)), axis=1) * is_ped[:, None, None]
        st_xy = np.stack(statics.xy)[:, None, :] + jitter
        st_yaw = np.array(statics.yaw)[:, None] + np.cumsum(
            rng.normal(0.0, 0.15, (n_st, n_samples)), axis=1) * is_ped[:, None]
        st_attr = np.repeat(np.array(statics.attribute, dtype=object)[:, None], n_samples, axis=1)
        parts.append((np.array(statics.category, dtype=object), np.stack(statics.size), st_xy, st_yaw,
                      np.zeros((n_st, n_samples)), st_attr))
    category, size, xy, yaw, speed, attribute = (np.concatenate(column) for column in zip(*parts))
    yaw = np.angle(np.exp(1j * yaw))

    ego_xy, ego_yaw = xy[0], yaw[0]  # (S, 2), (S,)
    ego_grid_xy, ego_grid_yaw = along_paths(xy_paths[:1], heading_paths[:1], s_grid[:1], ds)

    # ---------------------------------------------------------------- annotations per sample
    lidar_xy = ego_xy + np.stack([np.cos(ego_yaw), np.sin(ego_yaw)], 1) * LIDAR_OFFSET_M[0]
    per_sample = []  # (agent, sample, camera visible, visibility token, lidar points, radar points)
    is_vehicle = np.array([c.startswith("vehicle") for c in category])
    opacity = np.where(is_vehicle, VEHICLE_OPACITY, 1.0)
    for k in range(n_samples):
        d = np.linalg.norm(xy[:, k] - ego_xy[k], axis=1)
        sel = np.flatnonzero(d < config.annotation_range_m)
        sel = sel[sel != 0]  # the ego is never annotated
        vis, dist, half = visible_fraction(lidar_xy[k], xy[sel, k], size[sel], yaw[sel, k], opacity[sel])
        lid, rad = point_counts(rng, vis, dist, half, size[sel, 2], is_vehicle[sel], speed[sel, k])
        cam, tok = camera_visibility(rng, vis)
        per_sample.append((sel, np.full(len(sel), k), cam, tok, lid, rad))
    agent, sample, cam, tok, n_lidar, n_radar = (np.concatenate(column) for column in zip(*per_sample))
    order = np.lexsort((sample, agent))
    agent, sample = agent[order], sample[order]
    z = size[agent, 2] * 0.5
    translation = np.column_stack([xy[agent, sample], z])
    n_moving = int((speed[1:] > MOVING_SPEED_MPS).any(axis=1).sum())
    description = (
        f"Synthetic {network.location}, {'left' if network.left_hand else 'right'}-hand traffic, "
        f"{len(traffic.category) - 1} vehicles on lanes ({n_moving} moving agents), "
        f"{n_walkers} walking pedestrians, {len(statics.category)} static objects"
    )
    return SceneData(
        index=index, location=network.location, sample_time_s=sample_t,
        ego_xy=ego_xy, ego_yaw=ego_yaw, ego_grid_t=grid, ego_grid_xy=ego_grid_xy[0],
        ego_grid_yaw=ego_grid_yaw[0], agent=agent, sample=sample, category=category[agent],
        translation=translation, size=size[agent], yaw=yaw[agent, sample],
        attribute=attribute[agent, sample], visibility_token=tok[order], camera_visible=cam[order],
        num_lidar_pts=n_lidar[order], num_radar_pts=n_radar[order], description=description,
    )
