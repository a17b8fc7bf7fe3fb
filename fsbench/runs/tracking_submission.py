"""The nuScenes tracking submission JSON, read into :class:`Predictions` columns with track ids.

A tracking submission (what UniAD, ViP3D and SparseDrive write for the devkit's
``TrackingEval``) is ``{"meta": {...}, "results": {sample_token: [box, ...], ...}}``; each box
has ``sample_token`` (its key), ``translation`` (3), ``size`` (3), ``rotation`` (4, w x y z),
``velocity`` (2; NaN allowed), ``tracking_id`` (a string, or an integer as some writers give it;
one kind in the whole file: numpy turns a frame's mixed ids into strings inside the devkit's
matching, which changes its scores), ``tracking_name`` (one of the 7 tracking classes),
``tracking_score`` and optionally ``num_pts`` (an integer) and ``ego_translation`` (3, which the
devkit recomputes). Other fields are ignored, as the devkit ignores them (UniAD's file also holds
its detection and forecast fields).

The columns: ``detection_class`` the tracking class, ``score`` the tracking score, ``track_id``
(P,) int64: the tracking ids numbered in order of first appearance (an id names a track only
within its scene, which the evaluation keeps apart). Boxes keep their order (samples in file order, then list order).

Accepted is JSON as the strict reader every JSON input shares reads it (:mod:`fsbench.io.strictjson`:
no key given twice in one object, no infinity, no number beyond float64 or 64-bit integers, no
lone surrogate, NaN only in ``velocity``), the nuScenes
box rules of :func:`fsbench.runs.predictions.check_values`, scores finite and >= 0, at most
``max_boxes_per_sample`` boxes per sample; every error names the file and the JSON path of the
bad field.
"""

from __future__ import annotations

import itertools
from operator import attrgetter
from pathlib import Path
from typing import Any, Final

import msgspec
import numpy as np

from fsbench.errors import DataError
from fsbench.io import strictjson
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import NO_ATTRIBUTE, NO_NUM_PTS, Predictions, check_values
from fsbench.runs.submission import _token_path, convert_boxes, flat_boxes, submission_parts

TRACKING_NAMES: Final[tuple[str, ...]] = ("bicycle", "bus", "car", "motorcycle", "pedestrian", "trailer", "truck")
"""The classes of the nuScenes tracking benchmark (``tracking_nips_2019``)."""
_INT64: Final[int] = 1 << 63
_FIELD: Final[dict[str, str]] = {"detection_score": "tracking_score", "detection_class": "tracking_name"}


class _TrackBox(msgspec.Struct, gc=False):
    """One box of a tracking submission; unknown fields ignored (as the devkit does)."""

    sample_token: str
    translation: tuple[float, float, float]
    size: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    velocity: tuple[float, float]
    tracking_id: str | int
    tracking_name: str
    tracking_score: float
    num_pts: int | msgspec.UnsetType = msgspec.UNSET
    ego_translation: tuple[float, float, float] | msgspec.UnsetType = msgspec.UNSET


def read_tracking_submission(path: Path, max_boxes_per_sample: int = 500,
                             tracking_names: tuple[str, ...] = TRACKING_NAMES) -> Predictions:
    """Read and check a nuScenes tracking submission JSON (see the module docstring)."""
    path = Path(path)
    try:
        buf = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read the tracking submission: {exc.strerror or exc}") from None
    doc = strictjson.loads(buf, path)
    pred = tracking_predictions(path, doc.value, max_boxes_per_sample, tracking_names)
    doc.check_nans(int(np.isnan(pred.velocity).sum()))
    return pred


def tracking_predictions(path: Path, data: Any, max_boxes_per_sample: int = 500,
                         tracking_names: tuple[str, ...] = TRACKING_NAMES) -> Predictions:
    """The Predictions of a tracking submission ``data`` decoded by :func:`fsbench.io.strictjson.loads`
    (read from ``path``), every value checked; the caller checks that the file's NaNs are
    velocities (:meth:`~fsbench.io.strictjson.Document.check_nans`)."""
    meta, results = submission_parts(path, data, "tracking submission")
    return _columns(path, meta, convert_boxes(path, results, _TrackBox), max_boxes_per_sample, tracking_names)


def _columns(path: Path, meta: dict[str, Any], results: dict[str, list[_TrackBox]], max_boxes: int,
             tracking_names: tuple[str, ...]) -> Predictions:
    tokens, boxes, sample, starts = flat_boxes(path, results, max_boxes)
    n = len(boxes)

    def where(row: int, field: str | None = None) -> str:
        s = int(sample[row])
        name = _FIELD.get(field or "", field)
        return f"{path}: {_token_path(tokens[s])}[{row - starts[s]}]" + (f".{name}" if name else "")

    names = list(map(attrgetter("tracking_name"), boxes))
    index = {c: DETECTION_CLASSES.index(c) for c in tracking_names}
    cls = np.fromiter((index.get(c, -1) for c in names), np.int64, n)
    if n and cls.min() < 0:
        row = int(np.argmax(cls < 0))
        raise DataError(f"{where(row, 'tracking_name')} = {names[row]!r} is not a tracking class; known: "
                        f"{', '.join(tracking_names)}")
    score = np.fromiter(map(attrgetter("tracking_score"), boxes), np.float64, n)
    bad = ~np.isfinite(score) | (score < 0)
    if bad.any():
        row = int(np.argmax(bad))
        raise DataError(f"{where(row, 'tracking_score')} must be finite and >= 0, found {float(score[row])!r}")
    raw_ids = list(map(attrgetter("tracking_id"), boxes))
    kinds = [isinstance(v, str) for v in raw_ids]
    if n and any(kinds) and not all(kinds):
        row = kinds.index(not kinds[0])
        raise DataError(f"{where(row, 'tracking_id')} is {raw_ids[row]!r} but the first box's is {raw_ids[0]!r}: "
                        "give every tracking id as a string, or every one as an integer (the devkit compares a "
                        "frame's ids after numpy has turned them into one type, so mixed ones change its scores)")
    ids: dict[Any, int] = {}
    track = np.fromiter((ids.setdefault(v, len(ids)) for v in raw_ids), np.int64, n)
    _, first, count = np.unique(sample * max(len(ids), 1) + track, return_index=True, return_counts=True)
    if len(count) and count.max() > 1:
        row = int(first[int(np.argmax(count > 1))])
        again = int(np.flatnonzero((sample == sample[row]) & (track == track[row]))[1])
        raise DataError(f"{where(again, 'tracking_id')} is {raw_ids[row]!r}, the id of box {row - starts[sample[row]]} "
                        "of the same sample: a track has at most one box per sample")

    def vectors(field: str, width: int) -> np.ndarray:
        return np.fromiter(itertools.chain.from_iterable(map(attrgetter(field), boxes)), np.float64,
                           n * width).reshape(n, width)

    num = list(map(attrgetter("num_pts"), boxes))
    for row, v in enumerate(num):
        if v is not msgspec.UNSET and not -_INT64 <= v < _INT64:
            raise DataError(f"{where(row, 'num_pts')} = {v} does not fit a 64-bit integer")
    num_pts = np.fromiter((NO_NUM_PTS if v is msgspec.UNSET else v for v in num), np.int64, n)
    pred = Predictions(sample_tokens=tokens, sample=sample, translation=vectors("translation", 3),
                       size=vectors("size", 3), rotation=vectors("rotation", 4), velocity=vectors("velocity", 2),
                       detection_class=cls, score=score, attribute=np.full(n, NO_ATTRIBUTE, np.int64),
                       num_pts=num_pts, meta=meta, track_id=track)
    check_values(pred, where)
    return pred
