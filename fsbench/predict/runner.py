"""``fsbench predict``: run a forecaster over a detector's results, scene by scene in time order,
and write the run WORK/runs/NAME/ (predictions.parquet with trajs / trajs_prob, meta.json).

The runner reads WORK/gt/samples.parquet (the split's samples, their ego and LIDAR_TOP poses)
and the detections (a nuScenes submission JSON or a ``.parquet`` predictions table), visits the
scenes in the order the detections first list them (then the scenes they lack), and in each
scene calls ``model.reset(scene)`` and then ``model.step(frame)`` for every sample in
``index_in_scene`` order (see :mod:`fsbench.predict.protocol`). Every output is checked (shapes,
finite values, box fields); a bad one is a DataError naming the model, the sample and the field.
Rows are written in the order visited, so a detections file in the usual order (samples of a
scene together, in time order) keeps its row order and its detection scores. The run directory
appears only when everything succeeded (atomic).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa
from tqdm import tqdm

import fsbench
from fsbench.errors import DataError
from fsbench.io.parquet import read_table, write_batches
from fsbench.map.build import MapStore
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES
from fsbench.nuscenes.jsonio import sha256_of
from fsbench.predict.models import LoadedModel, load_model
from fsbench.predict.protocol import STEP_S, Boxes, Frame, ModelContext, Output
from fsbench.runs import Predictions, Workspace, check_name, publication, read_predictions
from fsbench.runs.predictions import split_positions
from fsbench.runs.store import write_meta
from fsbench.runs.tables import DICTIONARY_COLUMNS, predictions_table
from fsbench.runs.workspace import workspace

log = logging.getLogger(__name__)

MAX_BOXES_PER_SAMPLE: Final[int] = 500
BATCH_ROWS: Final[int] = 65_536
"""Rows of predictions.parquet gathered before they are encoded (one row group each)."""
BOX_FIELDS: Final[tuple[str, ...]] = tuple(f.name for f in dataclasses.fields(Boxes))


@dataclasses.dataclass
class PredictResult:
    name: str
    folder: Path
    meta: dict[str, Any]
    samples: int
    boxes: int
    seconds: float  # wall time of the model loop (reading and writing included)

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.seconds if self.seconds > 0 else float("inf")


# ---------------------------------------------------------------------------- inputs
@dataclasses.dataclass(frozen=True)
class _Samples:
    tokens: list[str]
    scene: np.ndarray  # (S,) scene index
    scene_tokens: list[str]
    scene_names: list[str]
    index_in_scene: np.ndarray
    timestamp: np.ndarray
    ego_t: np.ndarray
    ego_q: np.ndarray
    sen_t: np.ndarray
    sen_q: np.ndarray


def _read_samples(ws: Workspace) -> _Samples:
    t = read_table(ws.gt_samples, hint=f"run `fsbench build-gt --work {ws.root}` first")
    scene_col = t.column("scene_token").to_pylist()
    names = dict(zip(scene_col, t.column("scene_name").to_pylist()))  # (in the order of first appearance)
    idx = {s: i for i, s in enumerate(names)}

    def cols(prefix: str, comps: str) -> np.ndarray:
        return np.stack([t.column(f"{prefix}_{c}").to_numpy() for c in comps], axis=1).astype(np.float64)

    return _Samples(t.column("sample_token").to_pylist(), np.array([idx[s] for s in scene_col], np.int64), list(names),
                    list(names.values()), t.column("index_in_scene").to_numpy().astype(np.int64),
                    t.column("timestamp").to_numpy().astype(np.int64), cols("ego_translation", "xyz"),
                    cols("ego_rotation", "wxyz"), cols("sensor_translation", "xyz"), cols("sensor_rotation", "wxyz"))


def lane_maps(ws: Workspace) -> MapStore:
    """The lane graphs of WORK/gt/map by scene (read on first use; none for a ground truth built
    without maps). ``fsbench predict`` hands them to the models, ``fsbench render`` draws them."""
    return MapStore(ws.gt_maps, ws.gt_meta)


# ---------------------------------------------------------------------------- checks
def _array(v: Any) -> np.ndarray:
    if hasattr(v, "detach") and hasattr(v, "cpu"):  # a torch tensor
        v = v.detach().cpu().numpy()
    return np.asarray(v)


class _Checker:
    """Checks one model output; errors name the model, the sample and the field."""

    def __init__(self, spec: str, modes: int, steps: int) -> None:
        self.spec, self.modes, self.steps = spec, modes, steps
        self.tracks: bool | None = None  # whether the outputs carry track ids (set by the first one)

    def fail(self, frame: Frame, field: str, what: str) -> DataError:
        return DataError(f"model {self.spec}: sample {frame.sample_token} (scene {frame.scene_name}, index "
                         f"{frame.index_in_scene}) field '{field}' {what}")

    def float_array(self, frame: Frame, field: str, v: Any, shape: tuple[int, ...], meaning: str,
                    nan_ok: bool = False) -> np.ndarray:
        try:
            a = _array(v)
            if a.dtype.kind not in "fiu":
                raise TypeError(a.dtype)
        except (TypeError, ValueError):
            raise self.fail(frame, field, f"must be an array of numbers {shape} ({meaning}), got "
                            f"{type(v).__name__}") from None
        if a.shape != shape:
            raise self.fail(frame, field, f"has shape {a.shape}, expected {shape} ({meaning})")
        a = a.astype(np.float64, copy=False)
        bad = ~np.isfinite(a) if not nan_ok else np.isinf(a)
        if bad.any():
            i = np.unravel_index(int(np.flatnonzero(bad)[0]), a.shape)
            raise self.fail(frame, field, f"holds {a[i]} at {tuple(int(x) for x in i)}; values must be finite")
        return a

    def int_array(self, frame: Frame, field: str, v: Any, n: int, lo: int, hi: int, meaning: str) -> np.ndarray:
        a = _array(v)
        if a.shape != (n,) or (n and a.dtype.kind not in "iu"):
            raise self.fail(frame, field, f"must be an integer array of shape ({n},) ({meaning}), got "
                            f"{a.dtype} {a.shape}")
        a = a.astype(np.int64, copy=False)
        bad = (a < lo) | (a >= hi)
        if bad.any():
            raise self.fail(frame, field, f"holds {int(a[bad][0])}; {meaning} must be in [{lo}, {hi})")
        return a

    def boxes(self, frame: Frame, b: Any) -> Boxes:
        if not isinstance(b, Boxes):
            raise self.fail(frame, "boxes", f"must be a fsbench.predict.Boxes or None, got {type(b).__name__}")
        n = len(_array(b.score).reshape(-1))
        if n > MAX_BOXES_PER_SAMPLE:
            raise self.fail(frame, "boxes", f"holds {n} boxes; at most {MAX_BOXES_PER_SAMPLE} per sample "
                            "(the nuScenes rule): keep the highest-scoring ones")
        out = {
            "translation": self.float_array(frame, "boxes.translation", b.translation, (n, 3), "boxes, xyz"),
            "size": self.float_array(frame, "boxes.size", b.size, (n, 3), "boxes, w l h"),
            "rotation": self.float_array(frame, "boxes.rotation", b.rotation, (n, 4), "boxes, quaternion w x y z"),
            "velocity": self.float_array(frame, "boxes.velocity", b.velocity, (n, 2), "boxes, vx vy; NaN allowed",
                                         nan_ok=True),
            "score": self.float_array(frame, "boxes.score", b.score, (n,), "boxes"),
            "detection_class": self.int_array(frame, "boxes.detection_class", b.detection_class, n, 0,
                                              len(DETECTION_CLASSES), "indices into DETECTION_CLASSES"),
            "attribute": self.int_array(frame, "boxes.attribute", b.attribute, n, -1, len(ATTRIBUTES),
                                        "indices into ATTRIBUTES (-1 for none)"),
            "num_pts": self.int_array(frame, "boxes.num_pts", b.num_pts, n, -1, np.iinfo(np.int64).max,
                                      "point counts (-1 for unknown)"),
        }
        if (out["size"] <= 0).any():
            raise self.fail(frame, "boxes.size", f"holds {out['size'][out['size'] <= 0][0]}; sizes must be > 0")
        if n and (~np.any(out["rotation"] != 0, axis=1)).any():
            raise self.fail(frame, "boxes.rotation", "holds the zero quaternion")
        if (out["score"] < 0).any():
            raise self.fail(frame, "boxes.score", f"holds {out['score'][out['score'] < 0][0]}; scores must be >= 0")
        return Boxes(**out)

    def output(self, frame: Frame, out: Any) -> tuple[Boxes, np.ndarray, np.ndarray, np.ndarray | None]:
        if isinstance(out, tuple) and len(out) in (2, 3, 4):
            out = Output(*out)
        if not isinstance(out, Output):
            raise self.fail(frame, "output", f"must be a fsbench.predict.Output (trajs, probs, boxes=None), got "
                            f"{type(out).__name__}")
        boxes = frame.boxes if out.boxes is None else self.boxes(frame, out.boxes)
        n, m, t = len(boxes), self.modes, self.steps
        trajs = self.float_array(frame, "trajs", out.trajs, (n, m, t, 2), "boxes, modes, steps, xy")
        probs = self.float_array(frame, "probs", out.probs, (n, m), "boxes, modes")
        if (probs < 0).any():
            raise self.fail(frame, "probs", f"holds {probs[probs < 0][0]}; probabilities must be >= 0")
        track = None
        if out.track_id is not None:
            track = self.int_array(frame, "track_id", out.track_id, n, -1, np.iinfo(np.int64).max,
                                   "track ids (-1 for untracked)")
        if self.tracks is None:
            self.tracks = track is not None
        elif self.tracks != (track is not None):
            raise self.fail(frame, "track_id", "is given for some samples but not for others; give it for every "
                            "sample (-1 for untracked boxes) or for none")
        return boxes, trajs, probs, track


# ---------------------------------------------------------------------------- the loop
def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _visit_order(det_sample: np.ndarray, samples: _Samples) -> list[int]:
    """Scenes in the order the detections first list them (by their first box's row), then the
    scenes they lack, in the ground truth's order."""
    n_scenes = len(samples.scene_tokens)
    first = np.full(n_scenes, np.iinfo(np.int64).max)
    if len(det_sample):
        np.minimum.at(first, samples.scene[det_sample], np.arange(len(det_sample)))
    return np.lexsort((np.arange(n_scenes), first)).tolist()


class _Run:
    """The model loop as a generator of record batches (so that encoding overlaps it)."""

    def __init__(self, loaded: LoadedModel, pred: Predictions, det_gt: np.ndarray, samples: _Samples,
                 lanes: MapStore, progress: bool) -> None:
        self.loaded, self.samples, self.lanes, self.progress = loaded, samples, lanes, progress
        order = np.argsort(det_gt, kind="stable")
        self.cols = {f: _readonly(getattr(pred, f)[order]) for f in BOX_FIELDS}
        self.starts = np.searchsorted(det_gt[order], np.arange(len(samples.tokens) + 1))
        self.scenes = _visit_order(det_gt, samples)
        self.n_samples = 0
        self.n_boxes = 0
        self.model_s = 0.0  # seconds in model.step
        self.check_s = 0.0  # seconds checking its outputs
        self.checker = _Checker(loaded.spec, int(loaded.model.modes), int(loaded.model.steps))

    def frames(self, scene: int) -> Iterator[tuple[int, Frame]]:
        s = self.samples
        rows = np.flatnonzero(s.scene == scene)
        rows = rows[np.argsort(s.index_in_scene[rows], kind="stable")]
        t0 = s.timestamp[rows[0]] if len(rows) else 0
        lanes = self.lanes.for_scene(s.scene_tokens[scene])
        for r in rows.tolist():
            lo, hi = self.starts[r], self.starts[r + 1]
            boxes = Boxes(**{f: self.cols[f][lo:hi] for f in BOX_FIELDS})
            yield r, Frame(scene_token=s.scene_tokens[scene], scene_name=s.scene_names[scene],
                           sample_token=s.tokens[r], index_in_scene=int(s.index_in_scene[r]),
                           timestamp=int(s.timestamp[r]), scene_time_s=float(s.timestamp[r] - t0) / 1e6,
                           ego_translation=_readonly(s.ego_t[r]), ego_rotation=_readonly(s.ego_q[r]),
                           sensor_translation=_readonly(s.sen_t[r]), sensor_rotation=_readonly(s.sen_q[r]),
                           boxes=boxes, lanes=lanes, step_s=STEP_S)

    def batches(self) -> Iterator[pa.RecordBatch]:
        with tqdm(self.scenes, desc=f"predict {self.loaded.spec}", unit="scene", disable=not self.progress) as bar:
            yield from self._batches(bar)

    def _batches(self, bar: tqdm) -> Iterator[pa.RecordBatch]:
        model, spec = self.loaded.model, self.loaded.spec
        pending: list[tuple[int, Boxes, np.ndarray, np.ndarray, np.ndarray | None]] = []
        rows = 0
        schema: pa.Schema | None = None
        for scene in bar:
            token = self.samples.scene_tokens[scene]
            try:
                model.reset(token)
            except Exception as exc:
                raise DataError(f"model {spec}: reset({token!r}) (scene {self.samples.scene_names[scene]}) raised "
                                f"{type(exc).__name__}: {exc}") from exc
            for r, frame in self.frames(scene):
                t0 = time.perf_counter()
                try:
                    out = model.step(frame)
                except Exception as exc:
                    raise DataError(f"model {spec}: step() at sample {frame.sample_token} (scene {frame.scene_name}, "
                                    f"index {frame.index_in_scene}) raised {type(exc).__name__}: {exc}") from exc
                t1 = time.perf_counter()
                boxes, trajs, probs, track = self.checker.output(frame, out)
                self.model_s += t1 - t0
                self.check_s += time.perf_counter() - t1
                pending.append((r, boxes, trajs, probs, track))
                rows += len(boxes)
                self.n_samples += 1
                if rows >= BATCH_ROWS:
                    batch = self._batch(pending)
                    schema = batch.schema
                    yield batch
                    pending, rows = [], 0
            bar.set_postfix(samples=self.n_samples, boxes=self.n_boxes + rows, refresh=False)
        if pending or schema is None:
            yield self._batch(pending)

    def _batch(self, pending: list[tuple[int, Boxes, np.ndarray, np.ndarray, np.ndarray | None]]) -> pa.RecordBatch:
        m, t = self.checker.modes, self.checker.steps
        empty = Boxes(**{f: c[:0] for f, c in self.cols.items()})  # 0 boxes: widths and dtypes when none is pending
        boxes = [empty, *(b for _, b, _, _, _ in pending)]
        track = None
        if self.checker.tracks:  # every output carries track ids (the checker refuses a mix)
            track = np.concatenate([np.zeros(0, np.int64), *(k for *_, k in pending if k is not None)])
        pred = Predictions(
            sample_tokens=self.samples.tokens, meta={},
            sample=np.concatenate([np.zeros(0, np.int64),
                                   *(np.full(len(b), r, np.int64) for r, b, *_ in pending)]),
            trajs=np.concatenate([np.zeros((0, m, t, 2)), *(x for _, _, x, _, _ in pending)]),
            trajs_prob=np.concatenate([np.zeros((0, m)), *(p for _, _, _, p, _ in pending)]), track_id=track,
            **{f: np.concatenate([getattr(b, f) for b in boxes]) for f in BOX_FIELDS})
        self.n_boxes += len(pred)
        table = predictions_table(pred)
        return pa.RecordBatch.from_arrays([c.combine_chunks() for c in table.columns], schema=table.schema)


def run_predict(work: Path | Workspace, detections: Path, model: str, name: str,
                config: dict[str, Any] | None = None, *, progress: bool = True) -> PredictResult:
    """Run ``model`` over ``detections`` and write WORK/runs/NAME/ (see the module docstring)."""
    ws, detections = workspace(work), Path(detections)
    check_name(name)
    started = time.perf_counter()
    ws.require_gt()
    samples = _read_samples(ws)
    gt_meta = ws.gt_meta
    steps = int(gt_meta.get("config", {}).get("future_steps", 12))
    loaded = load_model(model, config or {}, ModelContext(work=ws.root, steps=steps))
    pred, sha256 = read_predictions(detections, MAX_BOXES_PER_SAMPLE)
    pos = split_positions(pred, list(samples.tokens), detections, gt_meta.get("split", "?"), ws.gt)
    det_gt = pos[pred.sample]
    absent = len(samples.tokens) - len(set(pos.tolist()))
    if absent and detections.suffix != ".parquet":
        log.warning("%s: %d samples of the split have no entry; the model sees them without boxes",
                    detections, absent)
    run = _Run(loaded, pred, det_gt, samples, lane_maps(ws), progress)
    submission_meta = {k: v for k, v in pred.meta.items()
                       if k != "forecast_frame"}  # the run's forecasts are global, whatever the input had
    del pred
    meta: dict[str, Any] = {
        "fsbench_version": fsbench.__version__, "name": name, "kind": "predict", "model": loaded.to_json(),
        "source": {"path": str(detections), "sha256": sha256}, "inputs": loaded.inputs,
        "forecast_frame": "global", "frame": "global",
        "forecast": {"modes": int(loaded.model.modes), "steps": int(loaded.model.steps), "step_s": STEP_S},
        "gt": {"path": str(ws.gt), "split": gt_meta.get("split"), "version": gt_meta.get("version"),
               "samples_sha256": sha256_of(ws.gt_samples)},
        "submission_meta": submission_meta,
        "sample_tokens": samples.tokens,
    }
    if "anchors" in loaded.inputs:
        meta["anchors"] = loaded.inputs["anchors"]
    with publication(ws) as pub:  # every output checked before it is published (the run's old scores dropped)
        folder = pub.run(name)
        write_batches(run.batches(), folder / "predictions.parquet", dictionary=DICTIONARY_COLUMNS)
        write_meta(folder, meta)
    folder = ws.run(name)
    seconds = time.perf_counter() - started
    log.info("predict %s: %d samples, %d boxes in %.2f s (%.0f samples/s); model.step %.2f s, output checks %.2f s",
             name, run.n_samples, run.n_boxes, seconds, run.n_samples / max(seconds, 1e-9), run.model_s, run.check_s)
    return PredictResult(name, folder, meta, run.n_samples, run.n_boxes, seconds)
