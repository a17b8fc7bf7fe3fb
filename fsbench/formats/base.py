"""What every result-file format shares: the interface, the sample frames, the box transforms.

A format (:class:`Format`) is three functions: ``looks_like(data)`` (does the decoded file have
this tool's layout), ``read(data, ctx)`` (the file as :class:`~fsbench.runs.Predictions`, boxes
and forecasts in the global frame, M probabilities per box) and ``write(pred, ctx)`` (a run,
forecasts global, as the object the tool writes). Frames: ``L2G`` = ego2global o lidar2ego of the
sample (its LIDAR_TOP calibrated_sensor and ego_pose, from ``WORK/gt/samples.parquet``), applied
in 3-D with z = the box's height in the LIDAR_TOP frame, xy kept
(:func:`fsbench.eval.forecast.frames.to_global`).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
from collections.abc import Callable, Sequence
from operator import attrgetter
from pathlib import Path
from typing import Any, Final

import msgspec
import numpy as np

from fsbench.errors import DataError
from fsbench.eval.forecast.frames import ForecastFrame, from_global, to_global
from fsbench.geometry import (
    quaternion_conjugate,
    quaternion_multiply,
    quaternion_to_yaw,
    yaw_to_quaternion,
)
from fsbench.io import strictjson
from fsbench.io.parquet import read_table
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES
from fsbench.runs.predictions import NO_ATTRIBUTE, NO_NUM_PTS, Predictions, check_values
from fsbench.runs.workspace import Workspace
from fsbench.typing import BoolArray, FloatArray, IntArray

MMDET3D_CLASSES: Final[tuple[str, ...]] = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier",
                                           "motorcycle", "bicycle", "pedestrian", "traffic_cone")
"""The class order of ``labels_3d`` in mmdet3d's nuScenes configs (UniAD, SparseDrive)."""
LOG_FLOOR: Final[float] = -1e4
"""The log-probability written for a probability 0 (exp gives 0.0 back; JSON has no -inf)."""
_CLASS_INDEX: Final[dict[str, int]] = {c: i for i, c in enumerate(DETECTION_CLASSES)}
_ATTR_INDEX: Final[dict[str, int]] = {"": NO_ATTRIBUTE, **{a: i for i, a in enumerate(ATTRIBUTES)}}


@dataclasses.dataclass(frozen=True)
class Frames:
    """The LIDAR_TOP frame of every sample of WORK/gt (S samples, in samples.parquet's order)."""

    source: Path
    tokens: list[str]
    timestamp: IntArray  # (S,) µs
    to_sensor: FloatArray  # (S, 3, 3) global -> LIDAR_TOP rotation
    origin: FloatArray  # (S, 3) the sensor's global position
    l2g: FloatArray  # (S, 4) LIDAR_TOP -> global quaternion (ego2global * lidar2ego)

    @functools.cached_property
    def index(self) -> dict[str, int]:
        return {t: i for i, t in enumerate(self.tokens)}

    def positions(self, tokens: Sequence[str], path: Path) -> IntArray:
        """The rows (len(tokens),) of ``tokens``; DataError naming ``path`` and the first token
        that is not a sample of the split."""
        index = self.index
        missing = [t for t in tokens if t not in index]
        if missing:
            raise DataError(f"{path}: {len(missing)} sample tokens are not samples of the ground truth's split "
                            f"({self.source}; first: {missing[0]!r}); run build-gt for the split the file was made for")
        return np.fromiter((index[t] for t in tokens), np.int64, len(tokens))


def load_frames(ws: Workspace) -> Frames:
    """The sample frames of WORK/gt/samples.parquet."""
    from fsbench.gt.build import sensor_frames

    s = read_table(ws.gt_samples, hint="run `fsbench build-gt` first").to_pandas()
    cols = {k: s[[f"{k}_{c}" for c in comps]].to_numpy(np.float64) for k, comps in
            (("ego_translation", "xyz"), ("ego_rotation", "wxyz"), ("sensor_translation", "xyz"),
             ("sensor_rotation", "wxyz"))}
    to_sensor, origin = sensor_frames(cols["ego_translation"], cols["ego_rotation"], cols["sensor_translation"],
                                      cols["sensor_rotation"])
    return Frames(ws.gt_samples, [str(t) for t in s["sample_token"]], s["timestamp"].to_numpy(np.int64), to_sensor,
                  origin, quaternion_multiply(cols["ego_rotation"], cols["sensor_rotation"]))


@dataclasses.dataclass
class Context:
    """What a reader or writer may need besides the file: its path, WORK and the sample frames."""

    path: Path
    ws: Workspace
    document: strictjson.Document | None = None  # the decoded JSON file (None for a pickle)
    _frames: Frames | None = None

    @property
    def frames(self) -> Frames:
        if self._frames is None:
            self._frames = load_frames(self.ws)
        return self._frames

    def check_nans(self, velocity: FloatArray) -> None:
        """DataError unless every NaN of the JSON file is one of the NaN velocities read (a NaN
        velocity is how the devkit writes an unknown one; NaN stands for nothing else)."""
        if self.document is not None:
            self.document.check_nans(int(np.isnan(velocity).sum()))


@dataclasses.dataclass(frozen=True)
class Format:
    """One tool's result file: how to recognise it, read it and write it (see the module docstring)."""

    name: str
    tool: str  # who writes it (docs, messages)
    layout: str  # the fields, one line
    pickle: bool
    looks_like: Callable[[Any], bool]
    read: Callable[[Any, Context], Predictions]
    write: Callable[[Predictions, Context], Any]
    forecasts: bool = True  # the layout carries a forecast for every box (every format but nuscenes-tracking)


# ---------------------------------------------------------------------------- maths
def lidar_boxes_to_global(sample: IntArray, center: FloatArray, yaw: FloatArray, velocity: FloatArray,
                          frames: Frames) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Boxes (P,) in their sample's LIDAR_TOP frame as global centres (P, 3), quaternions (P, 4)
    and velocities (P, 2), as the devkit's ``Box.rotate`` / ``translate`` move them:
    c_g = R c + o, q_g = q_L2G * q_z(yaw), v_g = (R (vx, vy, 0))_xy, R = L2G's rotation (sample)."""
    rot = np.transpose(frames.to_sensor[sample], (0, 2, 1))  # sensor -> global
    c = np.einsum("pij,pj->pi", rot, center) + frames.origin[sample]
    q = quaternion_multiply(frames.l2g[sample], yaw_to_quaternion(yaw))
    v = np.einsum("pij,pj->pi", rot[:, :2, :2], velocity)
    return c, q, v


def global_boxes_to_lidar(sample: IntArray, translation: FloatArray, rotation: FloatArray, velocity: FloatArray,
                          frames: Frames) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The inverse of :func:`lidar_boxes_to_global`: centres (P, 3), yaw (P,) and velocities (P, 2)
    in the sample's LIDAR_TOP frame (exact for boxes and sensors rotated about z only)."""
    c = np.einsum("pij,pj->pi", frames.to_sensor[sample], translation - frames.origin[sample])
    yaw = quaternion_to_yaw(quaternion_multiply(quaternion_conjugate(frames.l2g[sample]), rotation))
    v = np.einsum("pij,pj->pi", frames.to_sensor[sample][:, :2, :2], velocity)
    return c, yaw, v


def lidar_trajs_to_global(trajs: FloatArray, sample: IntArray, translation: FloatArray, frames: Frames) -> FloatArray:
    """Absolute LIDAR_TOP positions (P, M, T, 2) as global xy: L2G with z = the box's height."""
    return to_global(trajs, ForecastFrame.LIDAR, sample, translation, frames.to_sensor, frames.origin)


def global_trajs_to_lidar(trajs: FloatArray, sample: IntArray, translation: FloatArray, frames: Frames) -> FloatArray:
    """The inverse of :func:`lidar_trajs_to_global`."""
    return from_global(trajs, ForecastFrame.LIDAR, sample, translation, frames.to_sensor, frames.origin)


def log_prob(prob: FloatArray) -> FloatArray:
    """log p (P, M), :data:`LOG_FLOOR` where p = 0 (log-softmax scores when p sums to 1 per box)."""
    with np.errstate(divide="ignore"):
        return np.maximum(np.log(prob), LOG_FLOOR)


def normalised(score: FloatArray) -> FloatArray:
    """score / its sum over the modes (P, M); NaN where a box's scores sum to 0 (reported by the checks)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return score / score.sum(axis=1, keepdims=True)


# ---------------------------------------------------------------------------- reading helpers
def fields_of(data: Any) -> list[str]:
    """The field names a decoded file shows: its top-level keys, and those of its first record
    (``KEY.field``; ``[].field`` for a list of records)."""
    out: list[str] = []

    def first_record(v: Any) -> Any:
        if isinstance(v, dict) and v:
            v = next(iter(v.values()))
        if isinstance(v, list) and v:
            return v[0]
        return v

    if isinstance(data, dict):
        out += [str(k) for k in data]
        for key in ("results", "bbox_results"):
            rec = first_record(data.get(key))
            if isinstance(rec, dict):
                out += [f"{key}.{k}" for k in rec]
        if "results" not in data and "bbox_results" not in data:
            rec = first_record(data)
            if isinstance(rec, dict):
                out += [f"<token>.{k}" for k in rec]
    elif isinstance(data, list):
        rec = data[0] if data else None
        if isinstance(rec, dict):
            out += [f"[].{k}" for k in rec]
            for k, v in rec.items():
                if isinstance(v, dict):
                    out += [f"[].{k}.{kk}" for kk in v]
    return out


def first_box(data: Any, key: str | None = "results") -> dict[str, Any] | None:
    """The first box of ``{key: {token: [box, ...]}}`` (``key`` None: the top level maps tokens)."""
    results = data.get(key) if key is not None and isinstance(data, dict) else data
    if not isinstance(results, dict):
        return None
    for boxes in results.values():
        if isinstance(boxes, list) and boxes:
            return boxes[0] if isinstance(boxes[0], dict) else None
    return None


def token_path(token: str) -> str:
    return f"$.results[{json.dumps(token)}]"


@dataclasses.dataclass(frozen=True)
class BoxList:
    """The typed boxes (msgspec structs) of ``{token: [box, ...]}`` flattened in file order, with
    their JSON paths; a field a box leaves out is ``msgspec.UNSET``."""

    path: Path
    tokens: list[str]
    sample: IntArray  # (P,) index into tokens
    boxes: list[Any]
    starts: IntArray
    prefix: Callable[[str], str] = token_path

    def where(self, row: int, field: str | None = None) -> str:
        s = int(self.sample[row])
        return f"{self.path}: {self.prefix(self.tokens[s])}[{row - self.starts[s]}]" + (f".{field}" if field else "")

    def values(self, field: str, default: Any = msgspec.UNSET) -> list[Any]:
        """The field of every box (``default`` where a box leaves it out)."""
        values = list(map(attrgetter(field), self.boxes))
        if default is not msgspec.UNSET and msgspec.UNSET in values:
            values = [default if v is msgspec.UNSET else v for v in values]
        return values

    def present(self, field: str) -> BoolArray:
        """(P,) whether each box gives the field."""
        return np.fromiter((v is not msgspec.UNSET for v in map(attrgetter(field), self.boxes)), bool, len(self.boxes))

    def array(self, field: str, shape: tuple[int, ...], default: Any = msgspec.UNSET) -> FloatArray:
        """The field of every box as float64 (P, *shape); ``shape`` may hold -1 for the first
        box's size (modes, steps). DataError naming the first box that does not fit."""
        values = self.values(field, default)
        n = len(values)
        try:
            out = np.array(values, dtype=np.float64)
            if n and out.ndim == 1 + len(shape) and all(s in (-1, d) for s, d in zip(shape, out.shape[1:])):
                return out
        except (ValueError, TypeError):
            pass
        if not n:
            return np.zeros((0, *[max(s, 0) for s in shape]))
        first = _shape(values[0])
        want = tuple(f if s == -1 else s for s, f in zip(shape, first)) if len(first) == len(shape) else shape
        for row, v in enumerate(values):
            if _shape(v) != want or (want and 0 in want):
                raise DataError(f"{self.where(row, field)} must be {' x '.join(map(str, want)) or 'a number'} numbers "
                                f"(the first box's shape), found {str(v)[:80]}")
        raise DataError(f"{self.path}: {field}: not an array of numbers")


def _shape(v: Any) -> tuple[int, ...]:
    if isinstance(v, (list, tuple)):
        inner = {_shape(x) for x in v}
        return (len(v), *inner.pop()) if len(inner) == 1 else (len(v), -2) if inner else (0,)
    return ()


def typed_boxes(ctx: Context, results: Any, model: type, where: str = "$.results",
                prefix: Callable[[str], str] = token_path) -> BoxList:
    """The boxes of a ``{token: [box, ...]}`` mapping, each typed as ``model`` (a msgspec struct:
    strict types, fields outside it ignored); DataError naming the JSON path of the first value
    that does not fit, or ``where`` when ``results`` is not such a mapping."""
    if not isinstance(results, dict):
        raise DataError(f"{ctx.path}: {where} must map sample tokens to lists of boxes, found a "
                        f"{type(results).__name__}")
    tokens = list(results)
    per_sample = [strictjson.convert(v, list[model], ctx.path, prefix(t)) for t, v in results.items()]
    counts = np.fromiter(map(len, per_sample), np.int64, len(tokens))
    boxes = list(itertools.chain.from_iterable(per_sample))
    return BoxList(ctx.path, tokens, np.repeat(np.arange(len(tokens), dtype=np.int64), counts), boxes,
                   np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), prefix)


def class_indices(names: Sequence[str], where: Callable[[int], str]) -> IntArray:
    """Detection-class indices of class names; DataError naming the first unknown one."""
    idx = np.fromiter((_CLASS_INDEX.get(n, -1) for n in names), np.int64, len(names))
    if len(idx) and idx.min() < 0:
        row = int(np.argmax(idx < 0))
        raise DataError(f"{where(row)} = {names[row]!r} is not a detection class; known: "
                        f"{', '.join(DETECTION_CLASSES)}")
    return idx


def attribute_indices(names: Sequence[str], where: Callable[[int], str]) -> IntArray:
    idx = np.fromiter((_ATTR_INDEX.get(n, -99) for n in names), np.int64, len(names))
    if len(idx) and idx.min() == -99:
        row = int(np.argmax(idx == -99))
        raise DataError(f"{where(row)} = {names[row]!r} is not a nuScenes attribute; known: '' (none), "
                        + ", ".join(ATTRIBUTES))
    return idx


def attribute_names(attribute: IntArray) -> list[str]:
    names = np.array([*ATTRIBUTES, ""], dtype=object)
    return names[np.where(attribute == NO_ATTRIBUTE, len(ATTRIBUTES), attribute)].tolist()


def class_names(detection_class: IntArray) -> list[str]:
    return np.array(DETECTION_CLASSES, dtype=object)[detection_class].tolist()


def track_ids(values: Sequence[Any], where: Callable[[int], str]) -> IntArray:
    """The track id (P,) of every box from a tool's per-box track identities (strings, or
    integers, one kind in a file), numbered in order of first appearance; DataError naming the
    first box of another kind."""
    kinds = [isinstance(v, str) for v in values]
    for row, v in enumerate(values):
        ok = isinstance(v, str) or (isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)))
        if not ok or kinds[row] != kinds[0]:
            raise DataError(f"{where(row)} = {v!r}: track ids must be all strings or all integers (the first box "
                            f"has {values[0]!r})")
    ids: dict[Any, int] = {}
    return np.fromiter((ids.setdefault(v if kinds[0] else int(v), len(ids)) for v in values), np.int64, len(values))


def written_track_ids(pred: Predictions, rows: IntArray) -> IntArray:
    """The track id a writer gives each of ``rows``: the run's (a box without a track, or a run
    without any, gets one of its own: above every track id, by row)."""
    if pred.track_id is None:
        return rows.astype(np.int64)
    own = int(pred.track_id.max(initial=-1)) + 1 + rows
    return np.where(pred.track_id[rows] >= 0, pred.track_id[rows], own).astype(np.int64)


def predictions(path: Path, tokens: list[str], sample: IntArray, *, translation: FloatArray, size: FloatArray,
                rotation: FloatArray, velocity: FloatArray, detection_class: IntArray, score: FloatArray,
                trajs: FloatArray, trajs_prob: FloatArray, where: Callable[[int, str], str],
                attribute: IntArray | None = None, num_pts: IntArray | None = None,
                meta: dict[str, Any] | None = None, track_id: IntArray | None = None) -> Predictions:
    """The checked Predictions of a format's columns (forecasts global), every value rule of a
    submission applied (:func:`check_values`)."""
    n = len(score)
    pred = Predictions(sample_tokens=tokens, sample=sample, translation=translation.reshape(n, 3),
                       size=size.reshape(n, 3), rotation=rotation.reshape(n, 4), velocity=velocity.reshape(n, 2),
                       detection_class=detection_class, score=score.astype(np.float64),
                       attribute=np.full(n, NO_ATTRIBUTE, np.int64) if attribute is None else attribute,
                       num_pts=np.full(n, NO_NUM_PTS, np.int64) if num_pts is None else num_pts,
                       meta=dict(meta or {}), trajs=trajs, trajs_prob=trajs_prob, track_id=track_id)
    check_values(pred, where)
    return pred


def by_sample(pred: Predictions) -> list[IntArray]:
    """The rows of each of the run's samples (in sample_tokens order), in row order."""
    order = np.argsort(pred.sample, kind="stable")
    return np.split(order, np.cumsum(np.bincount(pred.sample, minlength=len(pred.sample_tokens)))[:-1])


def global_trajs(pred: Predictions) -> tuple[FloatArray, FloatArray]:
    """The run's forecasts (P, M, T, 2) global and probabilities (P, M); DataError without any."""
    if pred.trajs is None or pred.trajs_prob is None:
        raise DataError("the run has no forecasts (trajs, trajs_prob): these formats carry forecasts for every box")
    return pred.trajs, pred.trajs_prob
