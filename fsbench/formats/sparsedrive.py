"""SparseDrive's test pickle (``tools/test.py``; ``models/motion/decoder.py``).

A list, one entry per sample: ``{"img_bbox": {boxes_3d (N, >=7), scores_3d, labels_3d,
instance_ids?, trajs_3d (N, M, T, 2), trajs_score (N, M), ...}}`` (``instance_ids``: its tracker's
identities, read as the run's track ids when the entries have them): boxes in the sample's
LIDAR_TOP frame as SparseDrive's decoder writes them (x, y, z of the centre, length, width,
height, yaw, vx, vy), ``trajs_3d`` absolute LIDAR_TOP positions (cumsum of offsets + box xy),
``trajs_score`` a per-mode sigmoid, not normalised (optional ``attribute_names``, fsbench's
extra); ``labels_3d`` index mmdet3d's nuScenes class order. The sample of an entry is its
``token`` (or ``sample_token``, beside or inside ``img_bbox``); a file without tokens must list
every sample of the split, in the order of mmdet3d's info files (timestamp order). Read:
centres, headings and velocities by L2G, trajs = L2G(trajs_3d), probability = trajs_score / its
sum over the modes.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

import fsbench.formats.base as base
from fsbench.errors import DataError
from fsbench.formats.uniad_pkl import (
    _CLASS_TO_LABEL,
    _where,
    as_array,
    attribute_column,
    from_lidar,
    to_lidar,
    track_column,
)
from fsbench.runs.predictions import Predictions

log = logging.getLogger(__name__)


def looks_like(data: Any) -> bool:
    return (isinstance(data, list) and bool(data) and isinstance(data[0], dict)
            and isinstance(data[0].get("img_bbox"), dict) and "trajs_3d" in data[0]["img_bbox"])


def _token(entry: dict[str, Any]) -> str | None:
    for d in (entry, entry.get("img_bbox", {})):
        for k in ("token", "sample_token"):
            if isinstance(d.get(k), str):
                return d[k]
    return None


def read(data: Any, ctx: base.Context) -> Predictions:
    tokens = [_token(e) if isinstance(e, dict) else None for e in data]
    if any(t is None for t in tokens):
        frames = ctx.frames
        if any(t is not None for t in tokens) or len(data) != len(frames.tokens):
            raise DataError(f"{ctx.path}: {sum(t is None for t in tokens)} of {len(data)} entries have no 'token': "
                            "give "
                            f"every entry its sample token, or list all {len(frames.tokens)} samples of the split in "
                            "mmdet3d's info order (timestamp)")
        order = np.lexsort((np.array(frames.tokens, dtype=object).astype(str), frames.timestamp))
        tokens = [frames.tokens[i] for i in order]
        log.warning("%s: no sample tokens; entries taken as the split's samples in timestamp order (mmdet3d's info "
                    "files)", ctx.path)
    parts: dict[str, list[Any]] = {k: [] for k in ("boxes", "score", "label", "traj", "logp", "attr", "track")}
    has_ids = isinstance(data[0], dict) and "instance_ids" in data[0].get("img_bbox", {}) if data else False
    for i, e in enumerate(data):
        where = f"{ctx.path}: [{i}].img_bbox"
        d = e.get("img_bbox") if isinstance(e, dict) else None
        if not isinstance(d, dict):
            raise DataError(f"{ctx.path}: [{i}] must be a dict with 'img_bbox'")
        boxes = as_array(d.get("boxes_3d"), f"{where}.boxes_3d", 2, 7).astype(np.float64)
        trajs = as_array(d.get("trajs_3d"), f"{where}.trajs_3d", 4, 2).astype(np.float64)
        score = as_array(d.get("trajs_score"), f"{where}.trajs_score", 2).astype(np.float64)
        if len(trajs) != len(boxes) or len(score) != len(boxes) or score.shape[1] != trajs.shape[1]:
            raise DataError(f"{where}: trajs_3d {trajs.shape} and trajs_score {score.shape} need one row per box "
                            f"of boxes_3d ({len(boxes)}) and one score per mode")
        if parts["traj"] and trajs.shape[1:3] != parts["traj"][0].shape[1:3]:
            raise DataError(f"{where}.trajs_3d has M x T = {trajs.shape[1]} x {trajs.shape[2]}; the first entry "
                            f"has {parts['traj'][0].shape[1]} x {parts['traj'][0].shape[2]}")
        parts["boxes"].append(boxes[:, :9] if boxes.shape[1] >= 9 else boxes[:, :7])
        parts["score"].append(as_array(d.get("scores_3d"), f"{where}.scores_3d", 1).astype(np.float64))
        parts["label"].append(as_array(d.get("labels_3d"), f"{where}.labels_3d", 1, integer=True).astype(np.int64))
        parts["attr"].append(attribute_column(d, len(boxes), where))
        parts["traj"].append(trajs[:, :, :, :2])
        parts["logp"].append(score)
        track_column(parts, d, "instance_ids", len(boxes), where, first=has_ids)
        for k in ("score", "label"):
            if len(parts[k][-1]) != len(boxes):
                raise DataError(f"{where}: {k}s_3d has {len(parts[k][-1])} values for {len(boxes)} boxes_3d")
    counts = np.array([len(b) for b in parts["boxes"]], np.int64)
    return from_lidar(ctx, tokens, counts, parts, bottom=False, offsets=False, prob=base.normalised,
                      where=lambda row, field: _where(ctx.path, "", counts, row, field))


def write(pred: Predictions, ctx: base.Context) -> Any:
    boxes, local = to_lidar(pred, ctx, bottom=False)
    _, prob = base.global_trajs(pred)
    attrs = np.array(base.attribute_names(pred.attribute), dtype=object)
    return [{"token": token, "img_bbox": {"boxes_3d": boxes[rows], "scores_3d": pred.score[rows],
                                          "labels_3d": _CLASS_TO_LABEL[pred.detection_class[rows]],
                                          "instance_ids": base.written_track_ids(pred, rows), "trajs_3d": local[rows],
                                          "trajs_score": prob[rows], "attribute_names": attrs[rows].tolist()}}
            for token, rows in zip(pred.sample_tokens, base.by_sample(pred))]


FORMAT = base.Format("sparsedrive", "SparseDrive test pickle",
                     "[].img_bbox: boxes_3d (LIDAR_TOP), scores_3d, labels_3d, trajs_3d (N x M x T x 2, LIDAR_TOP), "
                     "trajs_score (N x M, sigmoid)", True, looks_like, read, write)
