"""UniAD's ``results_nusc.json`` (``nuscenes_e2e_dataset.py`` ``_format_bbox``).

``{"meta": ..., "results": {token: [{translation, size, rotation, velocity, detection_name,
detection_score, attribute_name?, tracking_id, predict_traj (M, T, 2), predict_traj_score (M,)}]}}``:
boxes global, ``predict_traj`` absolute positions in the sample's LIDAR_TOP frame, scores
log-softmax. Read: trajs = L2G(predict_traj), probability = exp(predict_traj_score), track_id =
the ``tracking_id`` (UniAD's tracker; its ``tracking_name`` / ``tracking_score`` equal the
detection name and score, which are read).
"""

from __future__ import annotations

from typing import Any

import msgspec
import numpy as np

import fsbench.formats.base as base
from fsbench.errors import DataError
from fsbench.io import strictjson
from fsbench.runs.predictions import Predictions

_Unset = msgspec.UnsetType


class ResultsFile(msgspec.Struct):
    """The top level of a ``results_nusc.json`` (UniAD, ViP3D): ``results`` typed box by box."""

    results: dict[str, Any]
    meta: dict[str, Any] = {}


def box_model(name: str, score: str, trajs: str, probs: str) -> type:
    """The typed box of a ``results_nusc.json`` whose class, score, forecast and mode-score
    fields are named ``name``, ``score``, ``trajs`` (M x T x 2) and ``probs`` (M), with an optional
    ``tracking_id`` (a string or an integer); other fields are ignored."""
    return msgspec.defstruct(f"Box_{trajs}", [
        ("translation", tuple[float, float, float]), ("size", tuple[float, float, float]),
        ("rotation", tuple[float, float, float, float]), (name, str), (score, float),
        (trajs, list[list[tuple[float, float]]]), (probs, list[float]),
        ("velocity", tuple[float, float] | _Unset, msgspec.UNSET), ("attribute_name", str, ""),
        ("sample_token", str | _Unset, msgspec.UNSET), ("tracking_id", str | int | _Unset, msgspec.UNSET)],
        gc=False)


_BOX = box_model("detection_name", "detection_score", "predict_traj", "predict_traj_score")


def looks_like(data: Any) -> bool:
    box = base.first_box(data)
    return box is not None and "predict_traj" in box and "predict_traj_score" in box


def read_results(data: Any, ctx: base.Context, model: type) -> tuple[dict[str, Any], base.BoxList]:
    """The meta and the typed boxes of a ``results_nusc.json``."""
    top = strictjson.convert(data, ResultsFile, ctx.path)
    return top.meta, base.typed_boxes(ctx, top.results, model)


def nuscenes_boxes(bl: base.BoxList, name: str = "detection_name", score: str = "detection_score"
                   ) -> dict[str, Any]:
    """The nuScenes box fields of every box (global): translation, size, rotation, velocity
    (NaN allowed), class, score, attribute ('' when absent), and the track ids of ``tracking_id``
    when the boxes have it (UniAD's and ViP3D's trackers)."""
    tokens = bl.values("sample_token", "")
    bad = [i for i, t in enumerate(tokens) if t and t != bl.tokens[bl.sample[i]]]
    if bad:
        raise DataError(f"{bl.where(bad[0], 'sample_token')} is {tokens[bad[0]]!r}, not the sample it is "
                        "listed under")
    return {"translation": bl.array("translation", (3,)), "size": bl.array("size", (3,)),
            "rotation": bl.array("rotation", (4,)), "velocity": bl.array("velocity", (2,), (np.nan, np.nan)),
            "detection_class": base.class_indices(bl.values(name), lambda r: bl.where(r, name)),
            "score": bl.array(score, ()),
            "attribute": base.attribute_indices(bl.values("attribute_name"), lambda r: bl.where(r, "attribute_name")),
            "track_id": _track_ids(bl)}


def _track_ids(bl: base.BoxList) -> np.ndarray | None:
    """The run's track ids from the boxes' ``tracking_id`` (None when the first box has none);
    DataError naming a box without one when the first has one."""
    present = bl.present("tracking_id")
    if not len(present) or not present[0]:
        return None
    if not present.all():
        row = int(np.argmin(present))
        raise DataError(f"{bl.where(row, 'tracking_id')} is missing: the first box has a tracking_id, so every box "
                        "needs one")
    return base.track_ids(bl.values("tracking_id"), lambda r: bl.where(r, "tracking_id"))


def file_nans(bl: base.BoxList, velocity: np.ndarray) -> np.ndarray:
    """The velocities (P, 2) the file gives (those of boxes without one are no NaN of the file)."""
    return velocity[bl.present("velocity")]


def box_records(pred: Predictions, rows: np.ndarray, name: str = "detection_name", score: str = "detection_score",
                ) -> list[dict[str, Any]]:
    """The nuScenes box fields of the rows of one sample, as JSON records."""
    tok = pred.sample_tokens[int(pred.sample[rows[0]])] if len(rows) else ""
    names, attrs = base.class_names(pred.detection_class[rows]), base.attribute_names(pred.attribute[rows])
    t, s, q, v = (pred.translation[rows].tolist(), pred.size[rows].tolist(), pred.rotation[rows].tolist(),
                  pred.velocity[rows].tolist())
    sc = pred.score[rows].tolist()
    return [{"sample_token": tok, "translation": t[i], "size": s[i], "rotation": q[i], "velocity": v[i],
             name: names[i], score: sc[i], "attribute_name": attrs[i], "tracking_id": str(r)}
            for i, r in enumerate(base.written_track_ids(pred, rows).tolist())]


def read(data: Any, ctx: base.Context) -> Predictions:
    meta, bl = read_results(data, ctx, _BOX)
    cols = nuscenes_boxes(bl)
    ctx.check_nans(file_nans(bl, cols["velocity"]))
    sample = ctx.frames.positions(bl.tokens, ctx.path)[bl.sample]
    local = bl.array("predict_traj", (-1, -1, 2))
    m = local.shape[1]
    logp = bl.array("predict_traj_score", (m,))
    trajs = base.lidar_trajs_to_global(local, sample, cols["translation"], ctx.frames)
    return base.predictions(ctx.path, bl.tokens, bl.sample, **cols, trajs=trajs, trajs_prob=np.exp(logp),
                            where=bl.where, meta=meta)


def write(pred: Predictions, ctx: base.Context) -> Any:
    trajs, prob = base.global_trajs(pred)
    sample = ctx.frames.positions(pred.sample_tokens, ctx.path)[pred.sample]
    local = base.global_trajs_to_lidar(trajs, sample, pred.translation, ctx.frames)
    return results_document(pred, local, base.log_prob(prob), ("predict_traj", "predict_traj_score"))


def results_document(pred: Predictions, trajs: np.ndarray, logp: np.ndarray, keys: tuple[str, str],
                     names: tuple[str, str] = ("detection_name", "detection_score")) -> dict[str, Any]:
    """``{"meta", "results": {token: [box record + keys[0]: trajs (M x T x 2), keys[1]: logp (M,)]}}``, the
    results_nusc.json layout UniAD and ViP3D share (box fields by ``box_records`` with the name / score keys
    ``names``); the run's meta without ``forecast_frame``."""
    results: dict[str, Any] = {}
    for token, rows in zip(pred.sample_tokens, base.by_sample(pred)):
        recs = box_records(pred, rows, *names)
        lt, lp = trajs[rows].tolist(), logp[rows].tolist()
        for i, rec in enumerate(recs):
            rec[keys[0]], rec[keys[1]] = lt[i], lp[i]
        results[token] = recs
    return {"meta": {k: v for k, v in pred.meta.items() if k != "forecast_frame"}, "results": results}


FORMAT = base.Format("uniad", "UniAD results_nusc.json",
                     "results.<token>[]: translation, size, rotation, velocity, detection_name, detection_score, "
                     "tracking_id, predict_traj (M x T x 2, LIDAR_TOP), predict_traj_score (M, log-softmax)",
                     False, looks_like, read, write)
