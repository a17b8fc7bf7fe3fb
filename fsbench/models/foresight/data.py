"""Training / inference data of ForeSight (docs/foresight.md parts A.1, E, H).

``SceneStreams`` reads one split: WORK/gt (samples.parquet: the LIDAR_TOP ego poses; boxes.parquet:
the ground truth and its futures) and the upstream detections of the same split (a submission JSON
or a predictions Parquet, read by ``fsbench.runs.read_predictions``). Everything is converted once,
vectorised over the whole split, into padded per-sample arrays in each sample's own ego frame:

- perception (S, P, 10) box code (``targets.encode_boxes``), (S, P, C) class scores, (S, P) valid:
  the top-P detections by score (stable on ties: input order), NaN velocities set to 0;
- ground truth (S, G, 10) box code (NaN velocities kept: ``box_l1_loss`` drops them), (S, G) class
  index (-1 = padding), (S, G, T_f, 2) future displacement from the box's current centre with its
  (S, G, T_f) valid mask; only boxes with a detection class; G = the split's largest count;
- the ego pose (S, 4, 4) ego -> global and the timestamp in seconds (float64).

``clip_schedule`` + ``SceneStreams.batches`` give StreamPETR's seq_mode: each scene cut into
``seq_split`` clips, each batch slot walking one clip, one frame per step, ``new_scene`` True at
every clip start (the memory resets there). ``SceneStreams.scene_batches`` walks one scene (B = 1)
for inference, ``new_scene`` at its first sample.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
from torch import Tensor

from fsbench.errors import ConfigError, DataError
from fsbench.geometry import quaternion_to_matrix
from fsbench.io.parquet import read_table
from fsbench.map.build import MapStore
from fsbench.models.foresight.config import BOX_CODE_SIZE, MapConfig
from fsbench.models.foresight.image_encoder import CameraFrame
from fsbench.models.foresight.map_encoder import (
    MapInput,
    lane_node_arrays,
    stack_map_arrays,
)
from fsbench.models.foresight.scene_encoder import PerceptionFrame
from fsbench.models.foresight.targets import encode_boxes
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs import Workspace, read_predictions
from fsbench.runs.predictions import split_positions
from fsbench.runs.workspace import workspace

CLASSES: int = len(DETECTION_CLASSES)
"""C: class scores and GT class indices follow ``DETECTION_CLASSES``."""

_GT_COLUMNS = ["sample_token", "detection_class", "translation_x", "translation_y", "translation_z", "size_w",
               "size_l", "size_h", "rotation_w", "rotation_x", "rotation_y", "rotation_z", "velocity_x",
               "velocity_y", "future_xy", "future_valid", "num_lidar_pts", "num_radar_pts"]


# ---------------------------------------------------------------------------- pure array functions
def pose_matrices(translation: np.ndarray, rotation_wxyz: np.ndarray) -> np.ndarray:
    """T (S, 4, 4) ego -> global from translations (S, 3) and unit quaternions (S, 4) w x y z:
    T = [[R(q), t], [0, 1]]."""
    out = np.zeros((len(translation), 4, 4))
    out[:, :3, :3] = quaternion_to_matrix(rotation_wxyz)
    out[:, :3, 3] = translation
    out[:, 3, 3] = 1.0
    return out


def boxes_to_ego(centre: np.ndarray, rotation_wxyz: np.ndarray, velocity: np.ndarray, pose: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global boxes into their sample's ego frame with the pose's inverse.

    centre (N, 3), rotation (N, 4) w x y z, velocity (N, 2) global; pose (N, 4, 4) ego -> global of
    each box's sample (R, t). Returns centre' = R^T (c - t) (N, 3); yaw' = atan2 of the box's x axis
    R^T R_box e_x (N,) (the devkit's ``Box.rotate(q.inverse)`` + ``quaternion_yaw``); velocity' =
    (R^T (vx, vy, 0))_xy (N, 2) (a NaN velocity stays NaN).
    """
    rt = np.swapaxes(pose[:, :3, :3], 1, 2)
    c = np.einsum("nij,nj->ni", rt, centre - pose[:, :3, 3])
    heading = np.einsum("nij,nj->ni", rt, quaternion_to_matrix(rotation_wxyz)[:, :, 0])
    v3 = np.concatenate([velocity, np.zeros((len(velocity), 1))], 1)
    v = np.einsum("nij,nj->ni", rt, v3)[:, :2]
    return c, np.arctan2(heading[:, 1], heading[:, 0]), v


def boxes_to_global(centre: np.ndarray, yaw: np.ndarray, velocity: np.ndarray, pose: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The inverse of ``boxes_to_ego`` for one sample: ego-frame boxes into the global frame.

    centre (N, 3), yaw (N,), velocity (N, 2) in the ego frame; pose (4, 4) ego -> global (R, t).
    Returns centre = R c' + t (N, 3); yaw = atan2 of R (cos yaw', sin yaw', 0) (N,); velocity =
    A^-1 v' (N, 2) with A = (R^T)[:2, :2] the map ``boxes_to_ego`` applies to (vx, vy) (A^-1 = R[:2, :2]
    for a level ego)."""
    r, t = pose[:3, :3], pose[:3, 3]
    heading = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], 1) @ r.T
    inv = np.linalg.inv(r.T[:2, :2])
    return centre @ r.T + t, np.arctan2(heading[:, 1], heading[:, 0]), velocity @ inv.T


def points_to_global(points: np.ndarray, centre_ego: np.ndarray, centre_global: np.ndarray, pose: np.ndarray
                     ) -> np.ndarray:
    """The inverse of ``futures_to_ego`` for one sample: absolute ego-frame future points (N, ..., 2) of
    boxes with ego centres (N, 3+) and global centres (N, 3+) into global xy (N, ..., 2):
    f = c_global + A^-1 (p - c_ego) with A = (R^T)[:2, :2] of the pose (4, 4)."""
    inv = np.linalg.inv(pose[:3, :3].T[:2, :2])
    lead = (len(points),) + (1,) * (points.ndim - 2) + (2,)
    return centre_global[:, :2].reshape(lead) + (points - centre_ego[:, :2].reshape(lead)) @ inv.T


def futures_to_ego(future_xy: np.ndarray, centre: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Future displacements (N, T, 2) in the ego frame of the current sample: (R^T (f - c, 0))_xy of
    global future centres f (N, T, 2) (NaN where invalid) and current centres c (N, 3+), pose (N, 4, 4);
    the future is taken at the box's current height (the future has no z)."""
    d = future_xy - centre[:, None, :2]
    rt = np.swapaxes(pose[:, :2, :2], 1, 2)  # R^T restricted to x, y inputs and outputs (z input is 0)
    return np.einsum("nij,ntj->nti", rt, d)


def pack_ranked(sample: np.ndarray, key: np.ndarray, samples: int, width: int | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Slots of rows grouped by sample: rows sorted by (sample, key ascending), stable on ties; the
    rank r of a row within its sample is its slot, rows with r >= width dropped (width None: the
    largest count). sample (N,) int in [0, samples), key (N,). Returns (rows kept (M,), their sample
    (M,), their slot (M,), the width)."""
    order = np.lexsort((key, sample))
    s = sample[order]
    rank = np.arange(len(s)) - np.searchsorted(s, s, side="left")
    width = int(np.bincount(sample, minlength=samples).max(initial=0)) if width is None else width
    keep = rank < width
    return order[keep], s[keep], rank[keep], width


def perception_arrays(sample: np.ndarray, translation: np.ndarray, size: np.ndarray, rotation_wxyz: np.ndarray,
                      velocity: np.ndarray, score: np.ndarray, detection_class: np.ndarray, pose: np.ndarray,
                      max_boxes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The perception encoding of global detections, shared by training (``SceneStreams``) and inference
    (the ``fsbench predict`` forecaster), so the two cannot drift.

    sample (N,) int row in [0, S) of each box; translation (N, 3), size (N, 3) w l h, rotation (N, 4)
    w x y z, velocity (N, 2) (NaN -> 0), score (N,), detection_class (N,) int; pose (S, 4, 4) ego -> global
    of each sample. Per sample the top-P boxes by score (``pack_ranked`` on -score: stable on ties, input
    order), converted by ``boxes_to_ego`` into the sample's ego frame. Returns the ``encode_boxes`` code
    (S, P, 10), class scores (S, P, C) = one-hot(class) x score, valid (S, P); padding zeros / False.
    """
    kept, smp, slot, p = pack_ranked(sample, -score, len(pose), max_boxes)
    centre, yaw, vel = boxes_to_ego(translation[kept], rotation_wxyz[kept], np.nan_to_num(velocity[kept], nan=0.0),
                                    pose[smp])
    code = encode_boxes(*(torch.from_numpy(np.ascontiguousarray(a)) for a in
                          (centre, size[kept], yaw, vel))).numpy()
    scores = np.zeros((len(kept), CLASSES))
    scores[np.arange(len(kept)), detection_class[kept]] = score[kept]
    shape = (len(pose), p)
    return (_scatter(code, smp, slot, shape, 0.0), _scatter(scores, smp, slot, shape, 0.0),
            _scatter(np.ones(len(kept), bool), smp, slot, shape, False))


def _scatter(values: np.ndarray, sample: np.ndarray, slot: np.ndarray, shape: tuple[int, int], fill: float
             ) -> np.ndarray:
    out = np.full(shape + values.shape[1:], fill, dtype=values.dtype)
    out[sample, slot] = values
    return out


def _fixed(table: pa.Table, name: str, width: int) -> np.ndarray:
    col = table.column(name).combine_chunks()
    return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), width)


# ---------------------------------------------------------------------------- containers
@dataclasses.dataclass(frozen=True)
class StreamBatch:
    """B frames of one step (one sample per batch slot), float tensors in the streams' dtype.

    perception: ``PerceptionFrame`` (B, P, 10), (B, P, C), (B, P) in each sample's ego frame;
    ego_pose (B, 4, 4) float64 ego -> global; stamp_s (B,) float64 seconds; new_scene (B,) bool (reset
    the memory); active (B,) bool (False: the slot has no frame at this step, its rows are padding);
    sample (B,) long row of the streams (-1 inactive); gt_boxes (B, G, 10), gt_class (B, G) long
    (-1 padding), gt_valid (B, G), gt_future (B, G, T_f, 2) displacement from the GT centre (ego
    frame; 0 where invalid), gt_future_valid (B, G, T_f), G the largest count of the step; None
    without targets; lanes the lane nodes of each sample (``map_encoder.MapInput``) when the streams read
    the map (``map_config``), else None; cameras the (augmented) camera images of each sample
    (``camera_data.CameraStreams``), else None.
    """

    perception: PerceptionFrame
    ego_pose: Tensor
    stamp_s: Tensor
    new_scene: Tensor
    active: Tensor
    sample: Tensor
    gt_boxes: Tensor | None = None
    gt_class: Tensor | None = None
    gt_valid: Tensor | None = None
    gt_future: Tensor | None = None
    gt_future_valid: Tensor | None = None
    lanes: MapInput | None = None
    cameras: CameraFrame | None = None


@dataclasses.dataclass(frozen=True)
class ClipSchedule:
    """One epoch of streaming batches: sample (steps, B) int64 rows of the streams (-1: idle slot),
    new_scene (steps, B) bool (True at each clip's first frame)."""

    sample: np.ndarray
    new_scene: np.ndarray


def scene_clips(scene: np.ndarray, seq_split: int) -> list[np.ndarray]:
    """Each scene's rows (``scene`` (S,) sorted, rows in time order) cut into ``seq_split`` contiguous
    clips of sizes differing by at most 1 (``np.array_split``; a scene shorter than seq_split gives
    fewer, non-empty clips); clips listed scene by scene."""
    if seq_split < 1:
        raise ConfigError(f"seq_split {seq_split}: use at least 1 clip per scene")
    bounds = np.flatnonzero(np.diff(scene)) + 1
    return [c for rows in np.split(np.arange(len(scene)), bounds) for c in np.array_split(rows, seq_split)
            if len(c)]


def clip_schedule(clips: list[np.ndarray], batch: int, seed: int, epoch: int) -> ClipSchedule:
    """The epoch's schedule: clips shuffled by ``np.random.default_rng((seed, epoch))``; each of the
    ``batch`` slots walks one clip a frame per step, and a slot whose clip has ended takes the next
    clip of the shuffled list (free slots in ascending order); the epoch ends when every clip is
    done, so every sample appears exactly once. Same (seed, epoch): the same schedule."""
    if batch < 1:
        raise ConfigError(f"batch {batch}: use at least 1")
    order = np.random.default_rng((seed, epoch)).permutation(len(clips))
    free_at = np.zeros(batch, np.int64)  # the step at which each slot is free again
    starts = np.empty(len(order), np.int64)
    slots = np.empty(len(order), np.int64)
    for j, c in enumerate(order):  # one iteration per clip (orchestration), not per box
        slot = int(np.argmin(free_at))  # the first slot free earliest
        starts[j], slots[j] = free_at[slot], slot
        free_at[slot] += len(clips[c])
    steps = int(free_at.max(initial=0))
    sample = np.full((steps, batch), -1, np.int64)
    new_scene = np.zeros((steps, batch), bool)
    for j, c in enumerate(order):
        sample[starts[j]:starts[j] + len(clips[c]), slots[j]] = clips[c]
        new_scene[starts[j], slots[j]] = True
    return ClipSchedule(sample, new_scene)


# ---------------------------------------------------------------------------- the streams
class SceneStreams:
    """The frames of one split (see the module docstring), rows ordered scene by scene (scenes in
    samples.parquet's order of first appearance), in time order (``index_in_scene``) within a scene.

    Class scores: a one-hot of the detection class times the detection score (an upstream detector
    gives one class per box). ``max_boxes`` P: the top-P detections of a sample by score are kept,
    the rest dropped; fewer are padded (valid False, zeros). Targets: the boxes of a detection class
    with at least one lidar or radar point (mmdet3d's ``valid_flag``, StreamPETR's ``use_valid_flag``:
    the devkit does not evaluate a box without points, so a model taught to find one is taught to make
    false positives). ``targets`` False: no boxes.parquet read (inference). DataError (naming the file) when the detections hold samples of another split.
    """

    def __init__(self, work: Path | Workspace, detections: Path, *, max_boxes: int = 200, targets: bool = True,
                 dtype: torch.dtype = torch.float32, map_config: MapConfig | None = None) -> None:
        if max_boxes < 1:
            raise ConfigError(f"max_boxes {max_boxes}: keep at least 1 detection per sample")
        ws = workspace(work)
        ws.require_gt()
        self.map_config = map_config if map_config is not None and map_config.enabled else None
        self.maps: MapStore | None = None
        if self.map_config is not None:
            self.maps = MapStore(ws.gt_maps, ws.gt_meta)
            if not self.maps.locations:
                raise DataError(f"{ws.gt_maps}: map.enabled needs the lane graphs of `fsbench build-gt` (a dataroot "
                                f"with maps/expansion, without --no-maps), or set map.enabled false")
        self.dtype, self.max_boxes = dtype, max_boxes
        hint = f"run `fsbench build-gt --work {ws.root}` first"
        t = read_table(ws.gt_samples, hint=hint)
        scene_col = np.asarray(t.column("scene_token").to_pylist(), dtype=object)
        _, first, scene_of = np.unique(scene_col, return_index=True, return_inverse=True)
        scene_rank = np.argsort(np.argsort(first))[scene_of]  # scenes in order of first appearance
        order = np.lexsort((t.column("index_in_scene").to_numpy(), scene_rank))
        t = t.take(pa.array(order))
        self.sample_tokens: list[str] = t.column("sample_token").to_pylist()
        self.scene: np.ndarray = scene_rank[order].astype(np.int64)
        self.scene_tokens: list[str] = t.column("scene_token").to_pylist()
        s = len(self.sample_tokens)

        def cols(prefix: str, comps: str) -> np.ndarray:
            return np.stack([t.column(f"{prefix}_{c}").to_numpy() for c in comps], 1).astype(np.float64)

        self.ego_pose = pose_matrices(cols("ego_translation", "xyz"), cols("ego_rotation", "wxyz"))
        self.stamp_s = t.column("timestamp").to_numpy().astype(np.float64) * 1e-6
        self.new_scene = np.r_[True, np.diff(self.scene) != 0] if s else np.zeros(0, bool)
        self._read_frames(Path(detections), ws)
        self.future_steps = 0
        self.has_targets = targets
        if targets:
            self._read_gt(ws, hint)

    def __len__(self) -> int:
        return len(self.sample_tokens)

    @property
    def scenes(self) -> int:
        return int(self.scene.max(initial=-1)) + 1

    def _read_frames(self, path: Path, ws: Workspace) -> None:
        """The per-sample inputs: here the upstream detections ``path`` (``camera_data.CameraStreams``: the
        camera images of the dataroot ``path``)."""
        pred, _ = read_predictions(path, max_boxes_per_sample=max(500, self.max_boxes))
        row = split_positions(pred, list(self.sample_tokens), path, ws.gt_meta.get("split", "?"), ws.gt)[pred.sample]
        self.det_boxes, self.det_scores, self.det_valid = perception_arrays(
            row, pred.translation, pred.size, pred.rotation, pred.velocity, pred.score, pred.detection_class,
            self.ego_pose, self.max_boxes)

    def _read_gt(self, ws: Workspace, hint: str) -> None:
        t = read_table(ws.gt_boxes, hint=hint, columns=_GT_COLUMNS)
        t = t.filter(pc.and_(pc.is_valid(t.column("detection_class")),
                             pc.greater(pc.add(t.column("num_lidar_pts"), t.column("num_radar_pts")), 0)))
        index = {tok: i for i, tok in enumerate(self.sample_tokens)}
        tokens = t.column("sample_token").to_pylist()
        if any(tok not in index for tok in tokens):
            raise DataError(f"{ws.gt_boxes}: boxes of samples missing from {ws.gt_samples}; rebuild with "
                            "`fsbench build-gt`")
        row = np.array([index[tok] for tok in tokens], np.int64)
        cls_index = {c: i for i, c in enumerate(DETECTION_CLASSES)}
        cls = np.array([cls_index[c] for c in t.column("detection_class").to_pylist()], np.int64)

        def cols(names: list[str]) -> np.ndarray:
            return np.stack([t.column(n).to_numpy() for n in names], 1).astype(np.float64) \
                if len(t) else np.zeros((0, len(names)))

        centre = cols(["translation_x", "translation_y", "translation_z"])
        steps = t.schema.field("future_valid").type.list_size
        self.future_steps = steps
        kept, smp, slot, g = pack_ranked(row, np.zeros(len(row)), len(self), None)
        pose = self.ego_pose[smp]
        c, yaw, vel = boxes_to_ego(centre[kept], cols(["rotation_w", "rotation_x", "rotation_y", "rotation_z"])[kept],
                                   cols(["velocity_x", "velocity_y"])[kept], pose)
        code = encode_boxes(*(torch.from_numpy(np.ascontiguousarray(a)) for a in
                              (c, cols(["size_w", "size_l", "size_h"])[kept], yaw, vel))).numpy()
        fut_valid = _fixed(t, "future_valid", steps).astype(bool)[kept]
        fut = futures_to_ego(_fixed(t, "future_xy", 2 * steps).reshape(-1, steps, 2)[kept], centre[kept], pose)
        fut = np.where(fut_valid[..., None], fut, 0.0)
        shape = (len(self), g)
        self.gt_boxes = _scatter(code, smp, slot, shape, 0.0)
        self.gt_class = _scatter(cls[kept], smp, slot, shape, -1)
        self.gt_future = _scatter(fut, smp, slot, shape, 0.0)
        self.gt_future_valid = _scatter(fut_valid, smp, slot, shape, False)

    # ------------------------------------------------------------------ frames and batches
    def frames(self, rows: np.ndarray, new_scene: np.ndarray | None = None) -> StreamBatch:
        """The batch of rows (B,) (-1: an idle slot, all padding); ``new_scene`` (B,) defaults to each
        row's scene start. GT padded to the largest count among the rows."""
        rows = np.asarray(rows, np.int64)
        active = rows >= 0
        r = np.where(active, rows, 0)
        if new_scene is None:
            new_scene = self.new_scene[r] & active if len(self) else np.zeros(len(rows), bool)

        def t(a: np.ndarray, pad: float | bool, dtype: torch.dtype | None) -> Tensor:
            out = a[r] if len(self) else np.zeros((len(rows),) + a.shape[1:], a.dtype)
            out = np.where(active.reshape((-1,) + (1,) * (out.ndim - 1)), out, pad)
            x = torch.from_numpy(np.ascontiguousarray(out))
            return x.to(dtype) if dtype is not None else x

        eye = np.broadcast_to(np.eye(4), (len(rows), 4, 4))
        pose = torch.from_numpy(np.where(active[:, None, None], self.ego_pose[r] if len(self) else eye, eye))
        batch = {
            "perception": PerceptionFrame(t(self.det_boxes, 0.0, self.dtype), t(self.det_scores, 0.0, self.dtype),
                                       t(self.det_valid, False, None)),
            "ego_pose": pose, "stamp_s": t(self.stamp_s, 0.0, torch.float64),
            "new_scene": torch.from_numpy(np.asarray(new_scene, bool) & active), "active": torch.from_numpy(active),
            "sample": torch.from_numpy(np.where(active, rows, -1))}
        if self.has_targets:
            valid = self.gt_class[r] >= 0 if len(self) else np.zeros((len(rows), 0), bool)
            g = int((valid & active[:, None]).sum(1).max(initial=0))
            gt_class = t(self.gt_class[:, :g], -1, torch.long)
            batch.update(gt_boxes=t(self.gt_boxes[:, :g], 0.0, self.dtype), gt_class=gt_class,
                         gt_valid=gt_class >= 0, gt_future=t(self.gt_future[:, :g], 0.0, self.dtype),
                         gt_future_valid=t(self.gt_future_valid[:, :g], False, None))
        if self.map_config is not None and self.maps is not None:
            mc = self.map_config
            batch["lanes"] = stack_map_arrays(
                [lane_node_arrays(self.maps.for_scene(self.scene_tokens[i]) if ok else None, self.ego_pose[i],
                                  mc.nodes, mc.poses_per_node) for i, ok in zip(r, active, strict=True)], self.dtype)
        return StreamBatch(**batch)

    def clips(self, seq_split: int) -> list[np.ndarray]:
        """The clips of every scene (``scene_clips``)."""
        return scene_clips(self.scene, seq_split)

    def schedule(self, batch: int, seq_split: int = 2, seed: int = 0, epoch: int = 0) -> ClipSchedule:
        """``clip_schedule`` of this split's clips."""
        return clip_schedule(self.clips(seq_split), batch, seed, epoch)

    def batches(self, batch: int, seq_split: int = 2, seed: int = 0, epoch: int = 0) -> Iterator[StreamBatch]:
        """One training epoch: per step, the B frames of the schedule (docs/foresight.md E, StreamPETR seq_mode)."""
        sched = self.schedule(batch, seq_split, seed, epoch)
        for rows, new in zip(sched.sample, sched.new_scene):
            yield self.frames(rows, new)

    def scene_batches(self, scene: int) -> Iterator[StreamBatch]:
        """Inference: the samples of scene ``scene`` in time order, one per step (B = 1), new_scene at
        the first."""
        if not 0 <= scene < self.scenes:
            raise ConfigError(f"scene {scene}: the split has scenes 0..{self.scenes - 1}")
        for row in np.flatnonzero(self.scene == scene):
            yield self.frames(np.array([row]))


__all__ = ["BOX_CODE_SIZE", "CLASSES", "ClipSchedule", "SceneStreams", "StreamBatch", "boxes_to_ego", "boxes_to_global",
           "clip_schedule", "futures_to_ego", "pack_ranked", "perception_arrays", "points_to_global", "pose_matrices",
           "scene_clips"]
