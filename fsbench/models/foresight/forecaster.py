"""ForeSight as an ``fsbench predict`` forecaster (docs/foresight.md part H): ``--model foresight``.

``ForeSightForecaster`` holds a loaded ``ForeSight`` in eval mode and walks one stream (B = 1):
``reset(scene)`` forgets the memory; ``step(frame)`` encodes ``frame.boxes`` with ``data.perception_arrays``
(the function ``SceneStreams`` trains on: top-P by score, one-hot x score class scores, NaN velocity -> 0,
the sample's ego frame by ``boxes_to_ego``), runs one frame under ``torch.inference_mode`` (ego pose from
``pose_matrices``, stamp in seconds, new_scene on a scene's first frame; gaps > max_gap_s reset inside the
memory as in training) and returns the model's own final-layer boxes in the global frame with their
forecasts: trajs (N, M, T_f, 2) global, probs (N, M) = softmax of the mode logits. A detection-only checkpoint
(``forecast.enabled`` false: propagation none, or the DP ablation ``direct_*`` with its memory) gives its boxes
the constant-velocity path of their own velocity (1 mode, probability 1, ``steps`` steps of ``STEP_S``: the
StreamPETR + CV baseline on the model's detections), so its detection metrics can be scored. ForeSight predicts no
attribute: a box takes the attribute of the nearest upstream box of its class within 2 m
(``inherited_attributes``), else mmdet3d's class-and-speed rule (``box_attributes``).

``build`` is the ``BUILTINS`` entry (imported lazily, so other models never import torch). Config keys:
``checkpoint`` (WORK/models/NAME or its ``checkpoint/`` folder; required), ``anchors`` (default
WORK/anchors/anchors.parquet), ``device`` (cpu | cuda), ``score_threshold`` (keep queries with score >=
it; 0 = all), ``nms_radius_m`` (``fast_nms`` of the kept queries; 0 = none, the default), ``max_boxes`` (P; default the checkpoint's training ``max_boxes``), ``threads`` (torch's
intra-op threads, ``torch.set_num_threads``, default 1: a B = 1 frame is too small to split).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch

from fsbench import bounds
from fsbench.errors import ConfigError, DataError
from fsbench.eval.detection.algo import center_distance
from fsbench.geometry import yaw_to_quaternion
from fsbench.models.foresight.data import (
    boxes_to_global,
    perception_arrays,
    points_to_global,
    pose_matrices,
)
from fsbench.models.foresight.map_encoder import (
    MapInput,
    lane_node_arrays,
    stack_map_arrays,
)
from fsbench.models.foresight.model import ForeSight, ForeSightOutput
from fsbench.models.foresight.scene_encoder import PerceptionFrame
from fsbench.models.foresight.train import load_checkpoint
from fsbench.models.training import CHECKPOINT, sha256
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES
from fsbench.predict.protocol import STEP_S, Boxes, Frame, ModelContext, Output
from fsbench.runs.workspace import Workspace

MAX_THREADS: Final[int] = 256
"""The most torch threads a model option may ask for."""

MAX_OUTPUT_BOXES = 500
"""The runner's (nuScenes') limit per sample: above it the highest-scoring queries are kept."""

DEFAULT_ATTRIBUTE: dict[str, str] = {
    "car": "vehicle.parked", "truck": "vehicle.parked", "bus": "vehicle.moving", "trailer": "vehicle.parked",
    "construction_vehicle": "vehicle.parked", "pedestrian": "pedestrian.moving", "motorcycle": "cycle.without_rider",
    "bicycle": "cycle.without_rider", "traffic_cone": "", "barrier": ""}
"""The nuScenes devkit's default attribute per class (the detection challenge's baseline), '' = none."""

MOVING_SPEED_MPS = 0.2
"""Above this speed a box counts as moving for its attribute (mmdet3d ``NuScenesDataset._format_bbox``)."""


def _attribute_table(moving: dict[str, str], still: dict[str, str]) -> np.ndarray:
    """(2, C) attribute index (-1: none) per [still, moving] and class, the default where not named."""
    def index(c: str, named: dict[str, str]) -> int:
        name = named.get(c, DEFAULT_ATTRIBUTE[c])
        return ATTRIBUTES.index(name) if name else -1
    return np.array([[index(c, still) for c in DETECTION_CLASSES], [index(c, moving) for c in DETECTION_CLASSES]],
                    np.int64)


_ATTRIBUTE = _attribute_table(
    moving={**{c: "vehicle.moving" for c in ("car", "construction_vehicle", "bus", "truck", "trailer")},
            "bicycle": "cycle.with_rider", "motorcycle": "cycle.with_rider"},
    still={"pedestrian": "pedestrian.standing", "bus": "vehicle.stopped"})


INHERIT_RADIUS_M = 2.0
"""An output box inherits the attribute of the nearest upstream box of its class within this BEV distance."""


def inherited_attributes(xy: np.ndarray, cls: np.ndarray, fallback: np.ndarray, up_xy: np.ndarray,
                         up_cls: np.ndarray, up_attribute: np.ndarray, radius_m: float = INHERIT_RADIUS_M
                         ) -> np.ndarray:
    """Attributes (N,) of output boxes (xy (N, 2) m global, cls (N,)): the attribute of the nearest upstream
    box (up_xy (U, 2), up_cls (U,), up_attribute (U,), -1 = none) of the same class within ``radius_m``
    (ties to the lower index), else ``fallback`` (N,). ForeSight predicts no attribute; the box it refines
    carries the detector's."""
    if len(xy) == 0 or len(up_xy) == 0:
        return fallback.copy()
    d = center_distance(xy[:, None, :], up_xy[None, :, :])
    d = np.where(cls[:, None] == up_cls[None, :], d, np.inf)
    near = d.argmin(1)
    found = d[np.arange(len(xy)), near] <= radius_m
    return np.where(found, up_attribute[near], fallback)


def box_attributes(cls: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """Attribute indices (N,) (-1: none) of boxes of class cls (N,) with velocity (N, 2) m/s, by the rule
    of mmdet3d's nuScenes formatting (StreamPETR's, for models that predict no attribute): speed above
    ``MOVING_SPEED_MPS``: vehicles ``vehicle.moving``, bicycles / motorcycles ``cycle.with_rider``; at or
    below it: pedestrians ``pedestrian.standing``, buses ``vehicle.stopped``; otherwise the class's
    ``DEFAULT_ATTRIBUTE``."""
    moving = np.hypot(velocity[:, 0], velocity[:, 1]) > MOVING_SPEED_MPS
    return _ATTRIBUTE[moving.astype(np.int64), cls]


# ---------------------------------------------------------------------------- pure array functions
def frame_perception(boxes: Boxes, pose: np.ndarray, max_boxes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sample's perception arrays (1, P, 10), (1, P, C), (1, P) from its global boxes (N) and its
    ego pose (1, 4, 4): ``perception_arrays`` with every box in sample 0 (the training encoding)."""
    return perception_arrays(np.zeros(len(boxes), np.int64), boxes.translation, boxes.size, boxes.rotation,
                             boxes.velocity, boxes.score, boxes.detection_class, pose, max_boxes)


def decode_output(code: np.ndarray, logits: np.ndarray, waypoints: np.ndarray, mode_logits: np.ndarray,
                  pose: np.ndarray) -> tuple[Boxes, np.ndarray, np.ndarray]:
    """Final-layer outputs of one sample in the global frame.

    code (Q, 10) box codes (x y z, log w l h, sin cos, vx vy; ego frame), logits (Q, C), waypoints
    (Q, M, T, 2) absolute ego xy, mode_logits (Q, M), pose (4, 4) ego -> global. Boxes: centre, yaw
    (atan2(sin, cos)), velocity by ``boxes_to_global``, size = exp(log size), class = argmax logit,
    score = max sigmoid, attribute ``box_attributes`` (class and speed), num_pts -1; trajs (Q, M, T, 2) by
    ``points_to_global``; probs (Q, M) = softmax(mode_logits)."""
    yaw_ego = np.arctan2(code[:, 6], code[:, 7])
    centre, yaw, velocity = boxes_to_global(code[:, :3], yaw_ego, code[:, 8:10], pose)
    cls = logits.argmax(1).astype(np.int64)
    score = 1.0 / (1.0 + np.exp(-logits.max(1)))
    shifted = np.exp(mode_logits - mode_logits.max(1, keepdims=True))
    probs = shifted / shifted.sum(1, keepdims=True)
    boxes = Boxes(translation=centre, size=np.exp(code[:, 3:6]), rotation=yaw_to_quaternion(yaw), velocity=velocity,
                  score=score, detection_class=cls, attribute=box_attributes(cls, velocity),
                  num_pts=np.full(len(cls), -1, np.int64))
    return boxes, points_to_global(waypoints, code[:, :3], centre, pose), probs


def keep_rows(score: np.ndarray, threshold: float, limit: int = MAX_OUTPUT_BOXES) -> np.ndarray:
    """Rows (K,) of the queries with score >= threshold, at most ``limit`` (the highest scores, stable
    on ties), in query order."""
    rows = np.flatnonzero(score >= threshold)
    if len(rows) > limit:
        rows = np.sort(rows[np.argsort(-score[rows], kind="stable")[:limit]])
    return rows


def fast_nms(xy: np.ndarray, score: np.ndarray, cls: np.ndarray, radius_m: float) -> np.ndarray:
    """Keep mask (N,) of BEV centre-distance NMS, the vectorised "Fast NMS" form (YOLACT; the distance test
    of CenterPoint's circle NMS): box j is dropped when a box i of the same class ranks above it (higher
    score; on equal scores the lower index) and lies within ``radius_m`` of it, whether or not i is itself
    dropped. xy (N, 2) m, score (N,), cls (N,). radius_m <= 0 keeps every box."""
    n = len(score)
    if radius_m <= 0 or n == 0:
        return np.ones(n, bool)
    order = np.lexsort((np.arange(n), -score))           # rank 0 = best
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    close = center_distance(xy[:, None, :], xy[None, :, :]) < radius_m
    above = (rank[:, None] < rank[None, :]) & (cls[:, None] == cls[None, :]) & close   # i (row) outranks j
    return ~above.any(0)


def constant_velocity_waypoints(code: np.ndarray, steps: int, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One constant-velocity mode per box of a detection-only model (``forecast.enabled`` false): waypoints
    (A, 1, T, 2) = centre + v (k + 1) step_s for k = 0 .. T-1 from box codes (A, 10) (centre code[:, :2], velocity
    code[:, 8:10], ego frame) and its mode logits (A, 1) zeros."""
    t = step_s * np.arange(1, steps + 1, dtype=np.float64)
    wp = code[:, None, None, :2] + code[:, None, None, 8:10] * t[None, None, :, None]
    return wp, np.zeros((len(code), 1))


# ---------------------------------------------------------------------------- the forecaster
class ForeSightForecaster:
    """A loaded ``ForeSight`` as a streaming ``Forecaster`` (see the module docstring)."""

    def __init__(self, model: ForeSight, max_boxes: int, score_threshold: float = 0.0, device: str = "cpu",
                 nms_radius_m: float = 0.0, steps: int | None = None) -> None:
        """``steps``: the constant-velocity steps of a detection-only model (default its memory.future_steps);
        a forecasting model has its own M modes x T_f steps."""
        c = model.config
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.max_boxes, self.score_threshold, self.nms_radius_m = max_boxes, score_threshold, nms_radius_m
        if c.forecast_enabled:
            self.modes, self.steps = c.forecast.modes, c.forecast.future_steps
        else:
            self.modes, self.steps = 1, c.memory.future_steps if steps is None else steps
        self._first = True

    def reset(self, scene_token: str) -> None:
        self.model.reset_memory()
        self._first = True

    def inputs(self, frame: Frame) -> tuple[PerceptionFrame, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(perception frame, ego pose (1, 4, 4) float64, stamp_s (1,) float64, new_scene (1,)) of one sample,
        as ``SceneStreams.frames`` + ``train.batch_inputs`` give them in training."""
        pose = pose_matrices(frame.ego_translation[None], frame.ego_rotation[None])
        boxes, scores, valid = frame_perception(frame.boxes, pose, self.max_boxes)
        dtype, dev = torch.float32, self.device
        perception = PerceptionFrame(torch.from_numpy(boxes).to(dev, dtype), torch.from_numpy(scores).to(dev, dtype),
                                     torch.from_numpy(valid).to(dev))
        stamp = torch.tensor([frame.timestamp * 1e-6], dtype=torch.float64, device=dev)
        return perception, torch.from_numpy(pose).to(dev), stamp, torch.tensor([self._first], device=dev)

    def lanes(self, frame: Frame, pose: torch.Tensor) -> MapInput | None:
        """The frame's lane nodes (``map_encoder.lane_node_arrays`` of ``frame.lanes``, the scene's lane graph;
        all invalid without one) when the model reads the map, else None: the same cut as training's."""
        mc = self.model.config.map
        if not mc.enabled:
            return None
        arrays = lane_node_arrays(frame.lanes, pose[0].cpu().numpy(), mc.nodes, mc.poses_per_node)
        return stack_map_arrays([arrays]).to(self.device)

    def forward(self, frame: Frame) -> ForeSightOutput:
        perception, pose, stamp, new = self.inputs(frame)
        lanes = self.lanes(frame, pose)
        with torch.inference_mode():
            out = self.model(perception, pose, stamp, new, lanes=lanes)
        self._first = False
        return out

    def step(self, frame: Frame) -> Output:
        out = self.forward(frame)

        def arr(x: torch.Tensor) -> np.ndarray:
            return x[0].detach().to("cpu", torch.float64).numpy()

        pose = pose_matrices(frame.ego_translation[None], frame.ego_rotation[None])[0]
        logits, code = arr(out.final_logits), arr(out.final_boxes)
        score = 1.0 / (1.0 + np.exp(-logits.max(1)))
        rows = keep_rows(score, self.score_threshold)
        rows = rows[fast_nms(code[rows, :2], score[rows], logits[rows].argmax(1), self.nms_radius_m)]
        if out.final_waypoints is None or out.final_mode_logits is None:  # detection only: its own velocity
            waypoints, mode_logits = constant_velocity_waypoints(code[rows], self.steps, STEP_S)
        else:
            waypoints, mode_logits = arr(out.final_waypoints)[rows], arr(out.final_mode_logits)[rows]
        boxes, trajs, probs = decode_output(code[rows], logits[rows], waypoints, mode_logits, pose)
        up = frame.boxes
        boxes = dataclasses.replace(boxes, attribute=inherited_attributes(
            boxes.translation[:, :2], boxes.detection_class, boxes.attribute, up.translation[:, :2],
            up.detection_class, up.attribute))
        return Output(trajs, probs, boxes)


# ---------------------------------------------------------------------------- the builtin
def checkpoint_dir(value: Any, model: str = "foresight", kind: str = "ForeSight",
                   train: str = "fsbench train") -> Path:
    """The checkpoint directory named by a predict model's ``checkpoint`` config value (WORK/models/NAME
    or its ``checkpoint/`` folder), checked to hold safetensors weights; errors name the model
    (``model``), the checkpoint ``kind`` and the command that trains one (``train``)."""
    if not isinstance(value, str) or not value:
        raise ConfigError(f'model {model}: config key checkpoint is required: the trained model directory, '
                          'e.g. --checkpoint WORK/models/NAME (or --config \'{"checkpoint": "WORK/models/NAME"}\')')
    path = Path(value)
    if path.is_file():
        raise ConfigError(f"model {model}: checkpoint {path} is a file; give the model directory WORK/models/NAME "
                          f"written by `{train}` (safetensors weights; .pt / pickle files are never loaded)")
    if not path.is_dir():
        raise DataError(f"model {model}: checkpoint {path} does not exist (train one with `{train}`)")
    ckpt = path / CHECKPOINT if (path / CHECKPOINT).is_dir() else path
    weights = ckpt / "model.safetensors"
    if not weights.is_file():
        raise DataError(f"model {model}: {weights} does not exist: {path} is not a {kind} checkpoint "
                        f"(`{train}` writes WORK/models/NAME/checkpoint/model.safetensors)")
    return ckpt


def device_and_threads(config: dict[str, Any], model: str) -> tuple[str, int]:
    """The checked ``device`` (cpu | cuda, cuda only where torch sees one) and ``threads`` (an integer >= 1,
    default 1) of a predict model's config, applying ``torch.set_num_threads``: B = 1 frames are small
    matrices, so intra-op threads only contend (docs/benchmarks.md). Errors name ``model``."""
    device = config.get("device", "cpu")
    if device not in ("cpu", "cuda"):
        raise ConfigError(f"model {model}: device must be cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"model {model}: device cuda asked for, but torch sees no CUDA device (use cpu)")
    threads = bounds.integer(config.get("threads", 1), f"model {model}: threads", 1, MAX_THREADS, "torch threads")
    torch.set_num_threads(threads)
    return device, threads


def load_forecaster_model(ckpt: Path, anchors: Path, device: str) -> tuple[ForeSight, dict[str, Any]]:
    """(model, meta) of a checkpoint directory by ``train.load_checkpoint``, which must forecast at the
    scored step (or be detection only, ``forecast.enabled`` false); errors name the model."""
    try:
        model, meta = load_checkpoint(ckpt, anchors, device=device)
    except (ConfigError, DataError) as exc:
        raise type(exc)(f"model foresight: {exc}") from None
    config = model.config
    if config.forecast_enabled and config.forecast.step_dt_s != STEP_S:
        raise ConfigError(f"model foresight: {ckpt / 'config.json'} forecasts every {config.forecast.step_dt_s} s; "
                          f"runs are scored at {STEP_S} s steps")
    return model, meta


def build(config: dict[str, Any], ctx: ModelContext) -> tuple[ForeSightForecaster, dict[str, Any], dict[str, Any]]:
    """``BUILTINS["foresight"]``: (forecaster, resolved config, inputs {checkpoint, anchors: {path, sha256}})."""
    known = ("checkpoint", "anchors", "device", "score_threshold", "nms_radius_m", "max_boxes", "threads")
    unknown = sorted(set(config) - set(known))
    if unknown:
        raise ConfigError(f"model foresight: unknown configuration keys {unknown}; known: {', '.join(known)}")
    ckpt = checkpoint_dir(config.get("checkpoint"))
    anchors = Path(config.get("anchors") or Workspace(ctx.work).anchors_file)
    threshold = bounds.number(config.get("score_threshold", 0.0), "model foresight: score_threshold", 0.0, 1.0)
    nms = bounds.number(config.get("nms_radius_m", 0.0), "model foresight: nms_radius_m", 0.0, 100.0,
                        hint="metres; 0: no NMS")
    if "max_boxes" in config:  # (checked before the checkpoint is loaded)
        bounds.integer(config["max_boxes"], "model foresight: max_boxes", 1, MAX_OUTPUT_BOXES, "boxes per sample")
    device, threads = device_and_threads(config, "foresight")
    model, meta = load_forecaster_model(ckpt, anchors, device)
    max_boxes = bounds.integer(config.get("max_boxes", meta.get("train", {}).get("max_boxes", 200)),
                               "model foresight: max_boxes", 1, MAX_OUTPUT_BOXES, "boxes per sample")
    forecaster = ForeSightForecaster(model, max_boxes, float(threshold), device, float(nms), steps=ctx.steps)
    weights = ckpt / "model.safetensors"
    resolved = {"checkpoint": str(ckpt), "anchors": str(anchors), "device": device,
                "score_threshold": float(threshold), "nms_radius_m": float(nms), "max_boxes": max_boxes,
                "threads": threads, "model": model.config.to_json(),
                "epoch": meta.get("epoch"), "modes": forecaster.modes, "steps": forecaster.steps}
    inputs = {"checkpoint": {"path": str(weights), "sha256": sha256(weights)},
              "checkpoint_config": {"path": str(ckpt / "config.json"), "sha256": sha256(ckpt / "config.json")},
              "anchors": {"path": str(anchors), "sha256": sha256(anchors)}}
    return forecaster, resolved, inputs


__all__ = ["DEFAULT_ATTRIBUTE", "ForeSightForecaster", "box_attributes", "build", "checkpoint_dir", "decode_output",
           "device_and_threads", "fast_nms",
           "frame_perception", "inherited_attributes", "keep_rows", "load_forecaster_model"]
