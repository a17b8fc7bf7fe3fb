"""UniAD's test pickle (``tools/test.py --out``: ``uniad/apis/test.py``, ``motion_head.get_trajs``).

``{"bbox_results": [{token, boxes_3d (A, >=7), scores_3d (A,), labels_3d (A,), track_ids (A,),
traj (A+1, M, T, 5), traj_scores (A+1, M)}, ...]}``: boxes in the sample's LIDAR_TOP frame,
``traj`` cumulative xy offsets from the box centre in the LIDAR_TOP axes (then sigma x, sigma y,
rho), ``traj_scores`` log-softmax, the last row the ego car (dropped), ``track_ids`` its
tracker's identities (read as the run's track ids when the records have them); optional
``attribute_names`` (A strings, fsbench's own extra). ``boxes_3d`` is read as
mmdet3d's LiDAR box tensor: x, y, z of the bottom centre, x_size (length), y_size (width),
z_size (height), yaw, vx, vy (an object with ``tensor`` is read through it); ``labels_3d``
index mmdet3d's nuScenes class order. Read: centres, headings and velocities by L2G, trajs =
L2G(traj[..., :2] + centre xy), probability = exp(traj_scores).
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np

import fsbench.formats.base as base
from fsbench.errors import DataError
from fsbench.runs.predictions import Predictions

_LABEL_TO_CLASS: Final = np.array([base.DETECTION_CLASSES.index(c) for c in base.MMDET3D_CLASSES], np.int64)
_CLASS_TO_LABEL: Final = np.argsort(_LABEL_TO_CLASS)


def looks_like(data: Any) -> bool:
    recs = data.get("bbox_results") if isinstance(data, dict) else None
    return isinstance(recs, list) and (not recs or (isinstance(recs[0], dict) and "traj" in recs[0]
                                                    and "boxes_3d" in recs[0]))


def as_array(value: Any, where: str, ndim: int, width: int | None = None, integer: bool = False) -> np.ndarray:
    """A pickled tensor (numpy, torch, mmdet3d boxes through ``tensor``) as a numeric array
    (``integer``: of an integer dtype, as class labels are; a float label is an error, not rounded)."""
    value = getattr(value, "tensor", value)
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    try:
        out = np.asarray(value)
    except Exception:  # noqa: BLE001 - whatever the pickled object raises
        out = None
    if out is None or out.ndim != ndim or not np.issubdtype(out.dtype, np.number) or (
            width is not None and out.shape[-1] < width):
        shape = "x".join("N" for _ in range(ndim)) + (f" (last >= {width})" if width else "")
        raise DataError(f"{where} must be a numeric array of {ndim} dimensions {shape}, found "
                        f"{type(value).__name__} {getattr(out, 'shape', '')}")
    if integer and not np.issubdtype(out.dtype, np.integer):
        raise DataError(f"{where} must hold integers (class indices), found {out.dtype} values"
                        + (f" such as {out.reshape(-1)[0]!r}" if out.size else ""))
    return out


def attribute_column(rec: dict[str, Any], n: int, where: str) -> list[str]:
    """The optional ``attribute_names`` of a sample's boxes (fsbench's exporter writes them; '' without)."""
    names = rec.get("attribute_names", [""] * n)
    if not isinstance(names, list) or len(names) != n or not all(isinstance(x, str) for x in names):
        raise DataError(f"{where}.attribute_names must be a list of {n} strings (one per box)")
    return names


def sample_records(path: Any, recs: Any, key: str) -> list[dict[str, Any]]:
    if not isinstance(recs, list) or not all(isinstance(r, dict) for r in recs):
        raise DataError(f"{path}: {key} must be a list of per-sample dicts")
    return recs


def lidar_box_columns(boxes: np.ndarray, bottom: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centre (A, 3), size w l h (A, 3), yaw (A,), velocity (A, 2)) of mmdet3d-style LiDAR boxes
    (x, y, z, l, w, h, yaw[, vx, vy]); ``bottom``: z is the bottom centre (the centre is h/2 up)."""
    centre = boxes[:, :3] + (np.stack([0 * boxes[:, 5], 0 * boxes[:, 5], boxes[:, 5] / 2], 1) if bottom else 0.0)
    vel = boxes[:, 7:9] if boxes.shape[1] >= 9 else np.full((len(boxes), 2), np.nan)
    return centre, boxes[:, [4, 3, 5]], boxes[:, 6], vel


def read(data: Any, ctx: base.Context) -> Predictions:
    recs = sample_records(ctx.path, data.get("bbox_results"), "bbox_results")
    parts: dict[str, list[Any]] = {k: [] for k in ("boxes", "score", "label", "traj", "logp", "attr", "track")}
    tokens: list[str] = []
    for i, r in enumerate(recs):
        where = f"{ctx.path}: bbox_results[{i}]"
        if not isinstance(r.get("token"), str):
            raise DataError(f"{where}.token is missing or not a string (the sample token)")
        tokens.append(r["token"])
        boxes = as_array(r.get("boxes_3d"), f"{where}.boxes_3d", 2, 7).astype(np.float64)
        a = len(boxes)
        traj = as_array(r.get("traj"), f"{where}.traj", 4, 2).astype(np.float64)
        logp = as_array(r.get("traj_scores"), f"{where}.traj_scores", 2).astype(np.float64)
        if len(traj) != a + 1 or len(logp) != a + 1:
            raise DataError(f"{where}: traj and traj_scores need A + 1 rows (the boxes, then the ego car) for A = {a} "
                            f"boxes_3d, found {len(traj)} and {len(logp)}")
        if parts["traj"] and (traj.shape[1:3] != parts["traj"][0].shape[1:3] or logp.shape[1] != traj.shape[1]):
            raise DataError(f"{where}.traj has M x T = {traj.shape[1]} x {traj.shape[2]} (scores {logp.shape[1]}); "
                            f"the first sample has {parts['traj'][0].shape[1]} x {parts['traj'][0].shape[2]}")
        parts["boxes"].append(boxes[:, :9] if boxes.shape[1] >= 9 else boxes[:, :7])
        parts["score"].append(as_array(r.get("scores_3d"), f"{where}.scores_3d", 1).astype(np.float64))
        parts["label"].append(as_array(r.get("labels_3d"), f"{where}.labels_3d", 1, integer=True).astype(np.int64))
        parts["attr"].append(attribute_column(r, a, where))
        parts["traj"].append(traj[:a, :, :, :2])
        parts["logp"].append(logp[:a])
        track_column(parts, r, "track_ids", a, where, first="track_ids" in recs[0])
        for k in ("score", "label"):
            if len(parts[k][-1]) != a:
                raise DataError(f"{where}: {'scores_3d' if k == 'score' else 'labels_3d'} has {len(parts[k][-1])} "
                                f"values for {a} boxes_3d")
    counts = np.array([len(b) for b in parts["boxes"]], np.int64)
    return from_lidar(ctx, tokens, counts, parts, bottom=True, offsets=True, prob=lambda lp: np.exp(lp),
                      where=lambda row, field: _where(ctx.path, "bbox_results", counts, row, field))


def track_column(parts: dict[str, list[Any]], record: dict[str, Any], key: str, n: int, where: str,
                 first: bool) -> None:
    """The record's per-box track ids (``key``, n integers) into ``parts['track']`` when the
    file's first record has them (then every record needs them)."""
    if not first:
        return
    if key not in record:
        raise DataError(f"{where}.{key} is missing (the first record has track ids: every record needs them)")
    ids = as_array(record[key], f"{where}.{key}", 1)
    if len(ids) != n or not np.issubdtype(ids.dtype, np.integer):
        raise DataError(f"{where}.{key} must be {n} integers (one per box), found {ids.dtype} x {len(ids)}")
    parts["track"].append(ids.astype(np.int64))


def _where(path: Any, key: str, counts: np.ndarray, row: int, field: str) -> str:
    s = int(np.searchsorted(np.cumsum(counts), row, side="right"))
    return f"{path}: {key}[{s}] box {row - int(counts[:s].sum())}: {field}"


def from_lidar(ctx: base.Context, tokens: list[str], counts: np.ndarray, parts: dict[str, list[np.ndarray]], *,
               bottom: bool, offsets: bool, prob: Any, where: Any) -> Predictions:
    """The Predictions of per-sample LIDAR_TOP boxes and forecasts (UniAD's and SparseDrive's pickles)."""
    widths = {b.shape[1] for b in parts["boxes"] if len(b)}
    width = min(widths) if widths else 9
    boxes = np.concatenate([b[:, :width] for b in parts["boxes"]]) if parts["boxes"] else np.zeros((0, 9))
    n = len(boxes)
    m, t = (parts["traj"][0].shape[1:3]) if parts["traj"] else (1, 1)
    traj = np.concatenate(parts["traj"]).reshape(n, m, t, 2) if parts["traj"] else np.zeros((0, m, t, 2))
    score_m = np.concatenate(parts["logp"]).reshape(n, m) if parts["logp"] else np.zeros((0, m))
    label = np.concatenate(parts["label"]) if parts["label"] else np.zeros(0, np.int64)
    if n and (label.min() < 0 or label.max() >= len(_LABEL_TO_CLASS)):
        row = int(np.argmax((label < 0) | (label >= len(_LABEL_TO_CLASS))))
        raise DataError(f"{where(row, 'labels_3d')} = {label[row]} is not an index of mmdet3d's nuScenes classes "
                        f"({', '.join(base.MMDET3D_CLASSES)})")
    sample = np.repeat(np.arange(len(tokens), dtype=np.int64), counts)
    frame_row = ctx.frames.positions(tokens, ctx.path)[sample]
    centre, size, yaw, vel = lidar_box_columns(boxes, bottom)
    translation, rotation, velocity = base.lidar_boxes_to_global(frame_row, centre, yaw, vel, ctx.frames)
    local = traj + centre[:, None, None, :2] if offsets else traj
    trajs = base.lidar_trajs_to_global(local, frame_row, translation, ctx.frames)
    return base.predictions(ctx.path, tokens, sample, translation=translation, size=size, rotation=rotation,
                            velocity=velocity, detection_class=_LABEL_TO_CLASS[label],
                            score=np.concatenate(parts["score"]) if parts["score"] else np.zeros(0),
                            attribute=base.attribute_indices([a for attrs in parts["attr"] for a in attrs],
                                                             lambda row: where(row, "attribute_names")),
                            trajs=trajs, trajs_prob=prob(score_m), where=where,
                            track_id=base.track_ids(np.concatenate(parts["track"]).tolist(), lambda row: where(
                                row, "track id")) if parts.get("track") else None)


def to_lidar(pred: Predictions, ctx: base.Context, bottom: bool) -> tuple[np.ndarray, np.ndarray]:
    """The run's boxes as mmdet3d-style LiDAR boxes (P, 9) and its forecasts as LIDAR_TOP
    positions (P, M, T, 2): the inverse of :func:`from_lidar`."""
    trajs, _ = base.global_trajs(pred)
    frame_row = ctx.frames.positions(pred.sample_tokens, ctx.path)[pred.sample]
    centre, yaw, vel = base.global_boxes_to_lidar(frame_row, pred.translation, pred.rotation, pred.velocity, ctx.frames)
    if bottom:
        centre = centre - np.stack([0 * yaw, 0 * yaw, pred.size[:, 2] / 2], 1)
    boxes = np.concatenate([centre, pred.size[:, [1, 0, 2]], yaw[:, None], vel], axis=1)
    return boxes, base.global_trajs_to_lidar(trajs, frame_row, pred.translation, ctx.frames)


def write(pred: Predictions, ctx: base.Context) -> Any:
    boxes, local = to_lidar(pred, ctx, bottom=True)
    _, prob = base.global_trajs(pred)
    logp = base.log_prob(prob)
    m, t = local.shape[1:3]
    offsets = local - boxes[:, None, None, :2]  # cumulative offsets from the centre
    out = []
    attrs = np.array(base.attribute_names(pred.attribute), dtype=object)
    for token, rows in zip(pred.sample_tokens, base.by_sample(pred)):
        traj = np.zeros((len(rows) + 1, m, t, 5))  # sigma x, sigma y, rho: 0 (fsbench has none); last row: the ego car
        traj[:-1, :, :, :2] = offsets[rows]
        scores = np.concatenate([logp[rows], np.full((1, m), -np.log(m))])
        out.append({"token": token, "boxes_3d": boxes[rows], "scores_3d": pred.score[rows],
                    "labels_3d": _CLASS_TO_LABEL[pred.detection_class[rows]],
                    "track_ids": base.written_track_ids(pred, rows),
                    "traj": traj, "traj_scores": scores, "attribute_names": attrs[rows].tolist()})
    return {"bbox_results": out}


FORMAT = base.Format("uniad-pkl", "UniAD test pickle",
                     "bbox_results[]: token, boxes_3d (LIDAR_TOP), scores_3d, labels_3d, track_ids, "
                     "traj (A+1 x M x T x 5, "
                     "cumulative offsets), traj_scores (A+1 x M, log-softmax)", True, looks_like, read, write)
