"""Write a synthetic world as the real nuScenes tables, plus HD maps, map rasters and the
simulated detector's submissions.

Layout under DATAROOT (docs/formats.md):

- ``<version>/*.json``: the 13 nuScenes tables;
- ``maps/<token>.png``: a coarse drivable-area raster per map (the devkit's ``map.filename``);
- ``maps/expansion/<location>.json``: the HD map as a nuScenes map expansion v1.3 file
  (:mod:`fsbench.synth.hdmap`);
- ``detections/<preset>_<split>.json``: nuScenes detection submissions per official split;
- with cameras (:class:`~fsbench.cameras.config.CameraConfig`): ``samples/CAM_*/*.jpg``, the six
  key-frame images of every sample, and with masks ``masks/CAM_*/*.png``
  (:mod:`fsbench.cameras.render`);
- ``synth_meta.json``: fsbench version, configuration, counts and checksums.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import io
import logging
import multiprocessing as mp
import os
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Final

import numpy as np
import orjson
from tqdm import tqdm

from fsbench.version import __version__
from fsbench.cameras.geometry import pose_matrix
from fsbench.cameras.render import RenderedScene, SceneViews, render_scene
from fsbench.cameras.scenery import scene_ground
from fsbench.geometry import yaw_to_quaternion
from fsbench.io.atomic import StagedDirectory, atomic_directory, atomic_write_bytes
from fsbench.nuscenes.categories import ATTRIBUTES, CATEGORIES, VISIBILITY_LEVELS
from fsbench.synth.config import (
    LOCATIONS,
    SynthConfig,
    load_preset,
    scene_name_pool,
    split_of_scenes,
)
from fsbench.synth.detector import Detections, detect_scene
from fsbench.synth.hdmap import expansion_json
from fsbench.synth.rig import (
    CAMERA_CHANNELS,
    SENSORS,
    camera_intrinsic,
    ego_pose_values,
    sensor_key_offsets,
    sensor_rotations,
)
from fsbench.synth.roads import LANE_WIDTH_M, RoadNetwork, build_network
from fsbench.synth.sensing import visibility_tokens
from fsbench.synth.tokens import make_tokens, stream_seed
from fsbench.synth.world import SceneData, generate_scene

log = logging.getLogger(__name__)

JSON_OPTIONS: Final[int] = orjson.OPT_INDENT_2
SCENES_PER_LOG: Final[int] = 12
LOCATION_WEIGHTS: Final[tuple[float, ...]] = (0.45, 0.25, 0.15, 0.15)
EPOCH_US: Final[int] = 1_533_000_000_000_000  # early August 2018, as in nuScenes

MAP_RESOLUTION_M: Final[float] = 1.0


def grey_png(image: np.ndarray) -> bytes:
    """PNG bytes of an 8-bit grey image (H, W), as the devkit's MapMask reads it."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def drivable_raster(network: RoadNetwork) -> np.ndarray:
    """Drivable area (road lanes and intersections) at :data:`MAP_RESOLUTION_M`, origin (0, 0),
    row 0 at y = 0 (the nuScenes semantic-prior convention, flipped by the devkit's MapMask)."""
    res = MAP_RESOLUTION_M
    extent = network.nodes.max(axis=0) + 200.0
    w, h = (extent / res).astype(int)
    mask = np.zeros((h, w), dtype=bool)

    def window(lo: np.ndarray, hi: np.ndarray) -> tuple[slice, slice, np.ndarray, np.ndarray]:
        c0, r0 = np.clip(np.floor(lo / res).astype(int), 0, [w, h])
        c1, r1 = np.clip(np.ceil(hi / res).astype(int) + 1, 0, [w, h])
        yy, xx = np.mgrid[r0:r1, c0:c1] * res + res / 2
        return slice(r0, r1), slice(c0, c1), xx, yy

    for road in network.roads:
        far = road.right * road.n_lanes * LANE_WIDTH_M
        corners = np.stack([road.start, road.end, road.start + far, road.end + far])
        rows, cols, xx, yy = window(corners.min(axis=0), corners.max(axis=0))
        rel_x, rel_y = xx - road.start[0], yy - road.start[1]
        along = rel_x * road.direction[0] + rel_y * road.direction[1]
        across = rel_x * road.right[0] + rel_y * road.right[1]
        length = float(np.linalg.norm(road.end - road.start))
        mask[rows, cols] |= (along >= 0) & (along <= length) & (across >= 0) & (
            across <= road.n_lanes * LANE_WIDTH_M)
    for c, r in zip(network.nodes, network.node_radius):
        rows, cols, xx, yy = window(c - r, c + r)
        mask[rows, cols] |= (xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= r**2
    return (mask * 255).astype(np.uint8)


@dataclasses.dataclass
class _Columns:
    """Column store for one table: lists of column arrays, turned into records at the end."""

    chunks: dict[str, list[Any]] = dataclasses.field(default_factory=dict)

    def add(self, **cols: Any) -> None:
        for k, v in cols.items():
            self.chunks.setdefault(k, []).append(v)

    def records(self) -> list[dict[str, Any]]:
        cols = {}
        for k, parts in self.chunks.items():
            if isinstance(parts[0], np.ndarray):
                cols[k] = np.concatenate(parts).tolist()
            else:
                cols[k] = [x for p in parts for x in p]
        keys = list(cols)
        return [dict(zip(keys, row)) for row in zip(*(cols[k] for k in keys))]


def _chain(tokens: list[str], group: np.ndarray) -> tuple[list[str], list[str]]:
    """prev/next tokens of records sorted by ``group`` (consecutive records of a group link)."""
    n = len(tokens)
    arr = np.array(tokens + [""], dtype=object)  # index n: no neighbour
    linked = np.zeros(n + 1, dtype=bool)  # linked[i]: records i - 1 and i are of one group
    linked[1:n] = group[1:] == group[:-1]
    prev_idx = np.where(linked[:-1], np.arange(n) - 1, n)
    next_idx = np.where(linked[1:], np.arange(n) + 1, n)
    return arr[prev_idx].tolist(), arr[next_idx].tolist()


def _rounded(a: np.ndarray, decimals: int = 6) -> list:
    return np.round(a, decimals).tolist()


class WorldWriter:
    """Accumulates the tables of a world scene by scene."""

    def __init__(self, config: SynthConfig) -> None:
        self.config = config
        seed = config.seed
        self.category_tokens = dict(zip(CATEGORIES, make_tokens(len(CATEGORIES), seed, "category")))
        self.attribute_tokens = dict(zip(ATTRIBUTES, make_tokens(len(ATTRIBUTES), seed, "attribute")))
        self.sensor_tokens = make_tokens(len(SENSORS), seed, "sensor")
        self.scene_indices = config.scene_indices()
        # scene k belongs to log k // SCENES_PER_LOG; logs that hold none of the scenes are left out
        n_logs = self.scene_indices[-1] // SCENES_PER_LOG + 1
        self.used_logs = sorted({k // SCENES_PER_LOG for k in self.scene_indices})
        self.log_tokens = make_tokens(n_logs, seed, "log")
        rng = np.random.default_rng(stream_seed(seed, "logs"))
        p = np.array(LOCATION_WEIGHTS)
        self.log_location = rng.choice(len(LOCATIONS), n_logs, p=p / p.sum())
        self.map_tokens = make_tokens(len(LOCATIONS), seed, "map")
        self.scene_names = scene_name_pool(config.version)
        self.tables = {name: _Columns() for name in (
            "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "instance",
            "sample_annotation")}

    def location_of_scene(self, index: int) -> int:
        return int(self.log_location[index // SCENES_PER_LOG])

    def add_scene(self, scene: SceneData) -> list[str]:
        """Add one scene's records; returns its sample tokens."""
        cfg = self.config
        k = scene.index
        seed = cfg.seed
        n_s = len(scene.sample_time_s)
        scene_token = make_tokens(1, seed, "scene", k)[0]
        sample_tokens = make_tokens(n_s, seed, "sample", k)
        ts = self.sample_timestamps(scene)
        prev, nxt = _chain(sample_tokens, np.zeros(n_s))
        self.tables["sample"].add(token=sample_tokens, timestamp=ts, prev=prev, next=nxt,
                                  scene_token=[scene_token] * n_s)
        self.tables["scene"].add(
            token=[scene_token], log_token=[self.log_tokens[k // SCENES_PER_LOG]],
            nbr_samples=[n_s], first_sample_token=[sample_tokens[0]],
            last_sample_token=[sample_tokens[-1]], name=[self.scene_names[k]],
            description=[scene.description])
        # calibrated sensors of this scene
        cs_tokens = make_tokens(len(SENSORS), seed, "calibrated_sensor", k)
        scale = cfg.cameras.scale if cfg.cameras is not None else 1.0
        self.tables["calibrated_sensor"].add(
            token=cs_tokens, sensor_token=self.sensor_tokens,
            translation=[list(s[3]) for s in SENSORS], rotation=sensor_rotations(),
            camera_intrinsic=[camera_intrinsic(s[0], scale) if s[1] == "camera" else [] for s in SENSORS])
        self._add_sample_data(scene, k, ts, sample_tokens, cs_tokens)
        self._add_annotations(scene, k, sample_tokens)
        return sample_tokens

    def sample_timestamps(self, scene: SceneData) -> np.ndarray:
        """Timestamps (S,) in µs of the scene's samples."""
        start_us = EPOCH_US + scene.index * 3_600_000_000 + int(
            np.random.default_rng(stream_seed(self.config.seed, "start", scene.index)).integers(0, 1_000_000_000))
        return start_us + np.round(scene.sample_time_s * 1e6).astype(np.int64)

    def _add_sample_data(self, scene: SceneData, k: int, ts: np.ndarray, sample_tokens: list[str],
                         cs_tokens: list[str]) -> None:
        seed = self.config.seed
        offsets = sensor_key_offsets(seed, k)
        logfile = self._logfile(k)
        t0 = scene.sample_time_s
        cameras = self.config.cameras
        for c, (channel, modality, rate, _, _) in enumerate(SENSORS):
            if not self.config.dense_sensors and channel != "LIDAR_TOP" and not (cameras and modality == "camera"):
                continue
            key_offset = float(offsets[c])
            key_t = t0 + key_offset
            if self.config.dense_sensors:
                # sweeps between consecutive key frames at the sensor's rate
                times, is_key, owner = [key_t[:1]], [np.array([True])], [np.array([0])]
                for i in range(1, len(t0)):
                    n_between = max(int(round((key_t[i] - key_t[i - 1]) * rate)) - 1, 0)
                    between = key_t[i - 1] + (key_t[i] - key_t[i - 1]) * np.arange(1, n_between + 1) / (n_between + 1)
                    times += [between, key_t[i : i + 1]]
                    is_key += [np.zeros(n_between, bool), np.array([True])]
                    owner += [np.full(n_between, i), np.array([i])]
                t = np.concatenate(times)
                key = np.concatenate(is_key)
                own = np.concatenate(owner)
            else:
                t, key, own = key_t, np.ones(len(t0), bool), np.arange(len(t0))
            n = len(t)
            sd_ts = ts[0] + np.round((t - t0[0]) * 1e6).astype(np.int64)
            sd_ts[key] = ts[own[key]] + int(round(key_offset * 1e6))
            tokens = make_tokens(n, seed, "sample_data", k, channel)
            ego_tokens = make_tokens(n, seed, "ego_pose", k, channel)
            translation, rotation = ego_pose_values(*scene.ego_pose_at(t))
            self.tables["ego_pose"].add(token=ego_tokens, timestamp=sd_ts, translation=translation.tolist(),
                                        rotation=rotation.tolist())
            prev, nxt = _chain(tokens, np.zeros(n))
            folder = np.where(key, "samples", "sweeps")
            ext = {"camera": "jpg", "lidar": "pcd.bin", "radar": "pcd"}[modality]
            filenames = [_filename(f, channel, logfile, stamp, ext) for f, stamp in zip(folder, sd_ts)]
            width, height = (0, 0) if modality != "camera" else (
                (cameras.width, cameras.height) if cameras else (1600, 900))
            self.tables["sample_data"].add(
                token=tokens, sample_token=[sample_tokens[i] for i in own], ego_pose_token=ego_tokens,
                calibrated_sensor_token=[cs_tokens[c]] * n, timestamp=sd_ts,
                fileformat=["jpg" if modality == "camera" else "pcd"] * n, is_key_frame=key.tolist(),
                height=[height] * n, width=[width] * n, filename=filenames, prev=prev, next=nxt)

    def camera_views(self, scene: SceneData) -> SceneViews:
        """What the key-frame cameras of ``scene`` see, from the values its records will hold
        (rounded as written): each image from the ego pose at its own timestamp, the boxes of
        the sample's annotations."""
        cameras = self.config.cameras
        cams = [c for c, s in enumerate(SENSORS) if s[1] == "camera"]
        offsets = sensor_key_offsets(self.config.seed, scene.index)[cams]
        times = scene.sample_time_s[:, None] + offsets[None]  # (S, C)
        translation, rotation = ego_pose_values(*scene.ego_pose_at(times.ravel()))
        stamps = self.sample_timestamps(scene)[:, None] + np.round(offsets * 1e6).astype(np.int64)[None]
        logfile = self._logfile(scene.index)
        rotations = sensor_rotations()
        return SceneViews(
            channels=CAMERA_CHANNELS, width=cameras.width, height=cameras.height,
            intrinsic=np.array([camera_intrinsic(SENSORS[c][0], cameras.scale) for c in cams]),
            camera2ego=pose_matrix(np.array([SENSORS[c][3] for c in cams]), np.array([rotations[c] for c in cams])),
            ego2global=pose_matrix(translation, rotation).reshape(len(times), len(cams), 4, 4),
            image_files=[[_filename("samples", SENSORS[c][0], logfile, stamp, "jpg") for c, stamp in zip(cams, row)]
                         for row in stamps.tolist()],
            box_sample=scene.sample, box_centre=np.round(scene.translation, 6), box_size=np.round(scene.size, 4),
            box_rotation=np.round(yaw_to_quaternion(scene.yaw), 9), box_category=scene.category,
            box_instance=scene.agent, box_rider=scene.attribute == "cycle.with_rider")

    def _add_annotations(self, scene: SceneData, k: int, sample_tokens: list[str]) -> None:
        seed = self.config.seed
        agents, first = np.unique(scene.agent, return_index=True)
        counts = np.diff(np.append(first, len(scene.agent)))
        inst_tokens = make_tokens(len(agents), seed, "instance", k)
        ann_tokens = make_tokens(len(scene.agent), seed, "sample_annotation", k)
        inst_of_row = np.searchsorted(agents, scene.agent)
        prev, nxt = _chain(ann_tokens, scene.agent)
        last = first + counts - 1
        self.tables["instance"].add(
            token=inst_tokens,
            category_token=[self.category_tokens[c] for c in scene.category[first]],
            nbr_annotations=counts, first_annotation_token=[ann_tokens[i] for i in first],
            last_annotation_token=[ann_tokens[i] for i in last])
        attr = [[self.attribute_tokens[a]] if a else [] for a in scene.attribute]
        self.tables["sample_annotation"].add(
            token=ann_tokens, sample_token=[sample_tokens[i] for i in scene.sample],
            instance_token=[inst_tokens[i] for i in inst_of_row],
            visibility_token=scene.visibility_token.tolist(), attribute_tokens=attr,
            translation=np.round(scene.translation, 6).tolist(), size=np.round(scene.size, 4).tolist(),
            rotation=_rounded(yaw_to_quaternion(scene.yaw), 9), prev=prev, next=nxt,
            num_lidar_pts=scene.num_lidar_pts, num_radar_pts=scene.num_radar_pts)

    def _logfile(self, k: int) -> str:
        loc = LOCATIONS[self.location_of_scene(k)][0]
        vehicle = "n008" if loc.startswith("boston") else "n015"
        return f"{vehicle}-2018-08-{1 + (k // SCENES_PER_LOG) % 28:02d}-12-00-00"

    def static_tables(self) -> dict[str, list[dict[str, Any]]]:
        logs = []
        for i in self.used_logs:
            tok = self.log_tokens[i]
            loc = LOCATIONS[int(self.log_location[i])][0]
            logs.append({"token": tok, "logfile": self._logfile(i * SCENES_PER_LOG),
                         "vehicle": self._logfile(i * SCENES_PER_LOG)[:4],
                         "date_captured": f"2018-08-{1 + i % 28:02d}", "location": loc})
        maps = []
        for m in range(len(LOCATIONS)):
            owned = [self.log_tokens[i] for i in self.used_logs if self.log_location[i] == m]
            if owned:
                maps.append({"token": self.map_tokens[m], "log_tokens": owned, "category": "semantic_prior",
                             "filename": f"maps/{self.map_tokens[m]}.png"})
        return {
            "category": [{"token": self.category_tokens[c], "name": c,
                          "description": f"nuScenes category {c} (synthetic)"} for c in CATEGORIES],
            "attribute": [{"token": self.attribute_tokens[a], "name": a,
                           "description": f"nuScenes attribute {a} (synthetic)"} for a in ATTRIBUTES],
            "visibility": [{"token": t, "level": lv, "description": f"visibility of whole object is between {lv[1:].replace('-', ' and ')}%"}
                           for t, lv in VISIBILITY_LEVELS.items()],
            "sensor": [{"token": tok, "channel": s[0], "modality": s[1]} for tok, s in zip(self.sensor_tokens, SENSORS)],
            "log": logs,
            "map": maps,
        }


def _filename(folder: str, channel: str, logfile: str, stamp: int, ext: str) -> str:
    return f"{folder}/{channel}/{logfile}__{channel}__{stamp}.{ext}"


def _results(sample_tokens: list[str], det: Detections) -> dict[str, list[dict[str, Any]]]:
    """The ``results`` entries (sample token -> boxes) of one scene's detections."""
    rot = _rounded(yaw_to_quaternion(det.yaw), 9)
    trans = _rounded(det.translation)
    size = _rounded(np.maximum(det.size, 0.05), 4)
    vel = _rounded(det.velocity, 4)
    names = det.detection_name.tolist()
    scores = np.round(det.score.astype(np.float64), 6).tolist()
    attrs = det.attribute_name.tolist()
    bounds = np.searchsorted(det.sample, np.arange(len(sample_tokens) + 1))
    return {
        tok: [
            {"sample_token": tok, "translation": trans[b], "size": size[b], "rotation": rot[b],
             "velocity": vel[b], "detection_name": names[b], "detection_score": scores[b],
             "attribute_name": attrs[b]}
            for b in range(bounds[i], bounds[i + 1])
        ]
        for i, tok in enumerate(sample_tokens)
    }


def _body(data: bytes) -> bytes:
    """The inside of a serialised JSON array or object (without its brackets)."""
    return data.strip()[1:-1].strip(b"\n")


class _JsonStream(contextlib.AbstractContextManager):
    """A JSON file written piece by piece: ``head``, the non-empty bodies joined by ``sep``,
    ``tail``; hashed (sha256) as it is written. A context manager that closes the file."""

    def __init__(self, path: Path, head: bytes, sep: bytes, tail: bytes) -> None:
        self._fh = open(path, "wb")
        self._sha = hashlib.sha256()
        self._sep, self._tail, self._empty = sep, tail, True
        self._write(head)

    def _write(self, data: bytes) -> None:
        self._fh.write(data)
        self._sha.update(data)

    def add(self, body: bytes) -> None:
        if body:
            if not self._empty:
                self._write(self._sep)
            self._write(body)
            self._empty = False

    def close(self) -> str:
        """Finish the file; returns its sha256."""
        if not self._fh.closed:
            self._write(self._tail)
            self._fh.close()
        return self._sha.hexdigest()

    def __exit__(self, *exc: object) -> None:
        self._fh.close()


@dataclasses.dataclass
class _SceneOutput:
    """What a worker returns for one scene: serialised table bodies and submission bodies."""

    tables: dict[str, bytes]
    results: dict[str, bytes]
    counts: dict[str, int]
    files: list[tuple[str, bytes]]  # camera images and masks (path relative to DATAROOT, bytes)


@functools.lru_cache(maxsize=8)
def network(seed: int, location_index: int) -> RoadNetwork:
    """The road network of map ``location_index`` for ``seed`` (cached per process)."""
    loc, left_hand = LOCATIONS[location_index]
    return build_network(np.random.default_rng(stream_seed(seed, "map", location_index)), loc, left_hand)


def map_file(location_index: int) -> str:
    """The map expansion file of a location, relative to DATAROOT."""
    return f"maps/expansion/{LOCATIONS[location_index][0]}.json"


def map_bytes(seed: int, location_index: int) -> bytes:
    """The map expansion v1.3 file of location ``location_index`` of the world ``seed``."""
    return orjson.dumps(expansion_json(network(seed, location_index), seed, location_index))


def _simulate(config: SynthConfig, k: int) -> _SceneOutput:
    """Simulate scene ``k``, run every detector preset on it and serialise its records (runs in a
    worker process; the result depends only on the config and ``k``)."""
    writer = WorldWriter(config)
    net = network(config.seed, writer.location_of_scene(k))
    scene = generate_scene(config, k, net)
    files = []
    if config.cameras is not None:
        rendered = render_cameras(writer, scene, net)
        # the visibility tokens (and the simulated detector's recall) from the images themselves
        fraction = rendered.visible_fraction
        scene = dataclasses.replace(scene, camera_visible=fraction, visibility_token=visibility_tokens(fraction))
        files = rendered.files
    tokens = writer.add_scene(scene)
    tables, counts = {}, {}
    for name, cols in writer.tables.items():
        records = cols.records()
        counts[name] = len(records)
        tables[name] = _body(orjson.dumps(records, option=JSON_OPTIONS))
    results = {
        name: _body(orjson.dumps(_results(tokens, detect_scene(scene, load_preset(name), config.seed))))
        for name in config.detector_presets
    }
    return _SceneOutput(tables=tables, results=results, counts=counts, files=files)


def render_cameras(writer: WorldWriter, scene: SceneData, net: RoadNetwork) -> RenderedScene:
    """The key-frame images (and masks) of ``scene`` and its boxes' pixel counts."""
    views = writer.camera_views(scene)
    camera_xy = (views.ego2global @ views.camera2ego[None])[..., :2, 3].reshape(-1, 2)
    rng = np.random.default_rng(stream_seed(writer.config.seed, "cameras", scene.index))
    return render_scene(views, scene_ground(net, camera_xy), rng, writer.config.cameras)


def default_workers() -> int:
    """Worker processes for scene simulation: one per CPU, at most 4."""
    return max(1, min(4, os.cpu_count() or 1))


def write_world(config: SynthConfig, out: Path, *, overwrite: bool = False, progress: bool = True,
                workers: int = 1) -> dict[str, Any]:
    """Generate and write the world of ``config`` under ``out``; returns the synth meta.

    Scenes are simulated in ``workers`` processes; the output does not depend on their number.
    """
    out = Path(out)
    version_dir = out / config.version
    image_dirs = ("samples", "masks") if config.cameras is not None and config.cameras.masks else ("samples",)
    for path in [version_dir] + ([out / d for d in image_dirs] if config.cameras is not None else []):
        if (path.exists() or path.is_symlink()) and not overwrite:
            raise FileExistsError(
                f"{path} already exists; pass --overwrite to replace it, or choose another --out")
    writer = WorldWriter(config)
    presets = {name: load_preset(name) for name in config.detector_presets}
    indices = writer.scene_indices
    split_of_scene = split_of_scenes(config.version, indices)
    splits_present = sorted(set(split_of_scene))
    workers = max(1, min(workers, len(indices)))
    counts: dict[str, int] = {}
    files: dict[str, str] = {}

    def put(rel: str, data: bytes) -> None:
        atomic_write_bytes(out / rel, data)
        files[rel] = hashlib.sha256(data).hexdigest()

    for m in sorted({writer.location_of_scene(k) for k in indices}):
        net = network(config.seed, m)
        put(f"maps/{writer.map_tokens[m]}.png", grey_png(drivable_raster(net)))
        put(map_file(m), map_bytes(config.seed, m))
    (out / "detections").mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".detections.", suffix=".tmp", dir=out / "detections"))
    try:
        with atomic_directory(version_dir, overwrite=overwrite) as tmp, contextlib.ExitStack() as stack:
            # scene tables and submissions are streamed to disk as the workers deliver scenes
            tables = {name: stack.enter_context(_JsonStream(tmp / f"{name}.json", b"[\n", b",\n", b"\n]"))
                      for name in writer.tables}
            subs = {}
            for name in config.detector_presets:
                head = b'{"meta":' + orjson.dumps(
                    {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                     "use_external": False, "fsbench_detector_preset": name}) + b',"results":{'
                for split in splits_present:
                    subs[name, split] = stack.enter_context(
                        _JsonStream(staging / f"{name}_{split}.json", head, b",", b"}}"))
            staged = {}  # samples/ and masks/, published just before the tables
            if config.cameras is not None:
                staged = {d: stack.enter_context(StagedDirectory(out / d, overwrite=True)) for d in image_dirs}
            image_hashes: list[tuple[str, str]] = []
            if workers > 1:
                pool = stack.enter_context(ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")))
                outputs = pool.map(functools.partial(_simulate, config), indices, chunksize=1)
            else:
                outputs = map(functools.partial(_simulate, config), indices)
            for i, output in enumerate(tqdm(outputs, total=len(indices), desc="synth scenes", unit="scene",
                                            disable=not progress)):
                for name, body in output.tables.items():
                    tables[name].add(body)
                    counts[name] = counts.get(name, 0) + output.counts[name]
                for name, body in output.results.items():
                    subs[name, split_of_scene[i]].add(body)
                for rel, data in output.files:
                    top, below = rel.split("/", 1)
                    target = staged[top].tmp / below
                    target.parent.mkdir(parents=True, exist_ok=True)
                    target.write_bytes(data)
                    image_hashes.append((rel, hashlib.sha256(data).hexdigest()))
            for name, records in writer.static_tables().items():
                data = orjson.dumps(records, option=JSON_OPTIONS)
                (tmp / f"{name}.json").write_bytes(data)
                files[f"{config.version}/{name}.json"] = hashlib.sha256(data).hexdigest()
                counts[name] = len(records)
            for name, stream in tables.items():
                files[f"{config.version}/{name}.json"] = stream.close()
            for (name, split), stream in subs.items():
                files[f"detections/{name}_{split}.json"] = stream.close()
                os.replace(staging / f"{name}_{split}.json", out / "detections" / f"{name}_{split}.json")
            for directory in staged.values():
                directory.publish()
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    for d in ("samples", "masks"):  # the images of a replaced world that had them
        if d not in staged and (out / d).is_symlink() and os.readlink(out / d).startswith(f".{d}.v"):
            shutil.rmtree(out / os.readlink(out / d), ignore_errors=True)
            (out / d).unlink()
    meta = {
        "fsbench_version": __version__,
        "config": config.to_json(),
        "presets": {n: p.to_json() for n, p in presets.items()},
        "scenes_per_split": {s: split_of_scene.count(s) for s in splits_present},
        "table_counts": dict(sorted(counts.items())),
        "files": dict(sorted(files.items())),
        "frames": {"tables": "global (nuScenes conventions)", "maps": "global (x east, y north, yaw counter-clockwise from +x)", "detections": "global"},
    }
    if config.cameras is not None:
        listing = "".join(f"{rel} {digest}\n" for rel, digest in sorted(image_hashes)).encode()
        meta["cameras"] = {"images": sum(rel.startswith("samples/") for rel, _ in image_hashes),
                           "masks": sum(rel.startswith("masks/") for rel, _ in image_hashes),
                           "sha256_of_listing": hashlib.sha256(listing).hexdigest()}
    atomic_write_bytes(out / "synth_meta.json", orjson.dumps(meta, option=JSON_OPTIONS | orjson.OPT_SORT_KEYS))
    log.info("wrote %d scenes to %s: %s", config.scenes, out, counts)
    return meta
