"""The nuScenes prediction challenge submission (devkit ``eval/prediction/data_classes.py``).

A list of ``{instance, sample, prediction (M <= 25, T, 2), probabilities (M,)}``: forecasts for
given ground-truth agents, global (the devkit's ground truth is ``get_future_for_agent(...,
in_agent_frame=False)``). Read: identity; each forecast's box is the ground-truth box of its
instance at its sample (WORK/gt/boxes.parquet: its centre, size, rotation, velocity, detection
class), score 1, so a profile scores the forecasts of the given agents. Written: each box of a
run paired with a ground-truth box of its sample by the greedy matching of the forecast part
(score order, class-agnostic, < 2 m, ground truth of a detection class;
``fsbench.eval.forecast.matching.greedy``), the boxes without one left out.
"""

from __future__ import annotations

import functools
import logging
from typing import Any, Final

import msgspec
import numpy as np

import fsbench.formats.base as base
from fsbench.errors import DataError
from fsbench.io.parquet import read_table
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions

log = logging.getLogger(__name__)

EXPORT_MATCH_M: Final[float] = 2.0
"""A run's box takes the instance of the ground truth it matches within this distance (strict)."""
_FIELDS: Final[tuple[str, ...]] = ("instance", "sample", "prediction", "probabilities")


class _Prediction(msgspec.Struct, gc=False):
    """One prediction of the challenge (other fields ignored)."""

    instance: str
    sample: str
    prediction: list[list[tuple[float, float]]]
    probabilities: list[float]


def looks_like(data: Any) -> bool:
    return isinstance(data, list) and bool(data) and isinstance(data[0], dict) and set(_FIELDS) <= set(data[0])


@functools.lru_cache(maxsize=2)
def _agents(path: Any, mtime: float) -> dict[str, Any]:
    cols = ["sample_token", "instance_token", "detection_class", "attribute_name",
            *(f"translation_{c}" for c in "xyz"), *(f"size_{c}" for c in "wlh"), *(f"rotation_{c}" for c in "wxyz"),
            "velocity_x", "velocity_y"]
    t = read_table(path, columns=cols, hint="run `fsbench build-gt` first").to_pandas()
    return {"sample": t["sample_token"].to_numpy(str), "instance": t["instance_token"].to_numpy(str),
            "cls": t["detection_class"].to_numpy(object), "attribute": t["attribute_name"].fillna("").tolist(),
            "translation": t[cols[4:7]].to_numpy(np.float64), "size": t[cols[7:10]].to_numpy(np.float64),
            "rotation": t[cols[10:14]].to_numpy(np.float64), "velocity": t[cols[14:16]].to_numpy(np.float64)}


def agents(ctx: base.Context) -> dict[str, Any]:
    """The ground-truth boxes of WORK/gt/boxes.parquet as columns."""
    return _agents(ctx.ws.gt_boxes, ctx.ws.gt_boxes.stat().st_mtime)


def read(data: Any, ctx: base.Context) -> Predictions:
    path = ctx.path
    if not isinstance(data, list):
        raise DataError(f"{path}: a prediction challenge submission is a list of predictions, found a "
                        f"{type(data).__name__}")
    bl = base.typed_boxes(ctx, {"all": data}, _Prediction, prefix=lambda _t: "$")
    ctx.check_nans(np.zeros(0))
    samples, instances = bl.values("sample"), bl.values("instance")
    ctx.frames.positions(list(dict.fromkeys(samples)), path)
    gt = agents(ctx)
    index = {(s, i): r for r, (s, i) in enumerate(zip(gt["sample"].tolist(), gt["instance"].tolist()))}
    rows = np.fromiter((index.get(k, -1) for k in zip(samples, instances)), np.int64, len(samples))
    if len(rows) and rows.min() < 0:
        r = int(np.argmax(rows < 0))
        raise DataError(f"{path}: $[{r}]: instance {instances[r]!r} has no annotation in sample {samples[r]!r} of the "
                        f"ground truth ({ctx.ws.gt_boxes})")
    names = gt["cls"][rows]
    known = np.array([isinstance(n, str) for n in names], bool)
    if not known.all():
        r = int(np.argmin(known))
        raise DataError(f"{path}: $[{r}]: instance {instances[r]!r} is not of a detection class")
    trajs = bl.array("prediction", (-1, -1, 2))
    prob = bl.array("probabilities", (trajs.shape[1],))
    tokens = list(dict.fromkeys(samples))
    pos = {t: i for i, t in enumerate(tokens)}
    sample = np.fromiter((pos[s] for s in samples), np.int64, len(samples))
    return base.predictions(
        path, tokens, sample, translation=gt["translation"][rows], size=gt["size"][rows],
        rotation=gt["rotation"][rows], velocity=gt["velocity"][rows],
        detection_class=np.array([DETECTION_CLASSES.index(n) for n in names], np.int64),
        attribute=base.attribute_indices([gt["attribute"][r] for r in rows.tolist()], lambda r: f"$[{r}]"),
        score=np.ones(len(rows)), trajs=trajs, trajs_prob=prob, where=bl.where)


def instances_of(pred: Predictions, ctx: base.Context) -> np.ndarray:
    """The ground-truth row (P,) each box of the run is paired with (-1: none): greedy by score
    per sample, class-agnostic, < :data:`EXPORT_MATCH_M`."""
    from fsbench.eval.forecast.matching import greedy

    gt = agents(ctx)
    frames = ctx.frames
    pred_pool = frames.positions(pred.sample_tokens, ctx.path)[pred.sample]
    gt_pool = np.fromiter((frames.index.get(s, -1) for s in gt["sample"].tolist()), np.int64, len(gt["sample"]))
    gt_pool[~np.array([isinstance(c, str) for c in gt["cls"]], bool)] = -1  # agents of a detection class only
    return greedy(pred.score, pred_pool, pred.translation[:, :2], gt_pool, gt["translation"][:, :2], EXPORT_MATCH_M)


def write(pred: Predictions, ctx: base.Context) -> Any:
    trajs, prob = base.global_trajs(pred)
    match = instances_of(pred, ctx)
    keep = np.flatnonzero(match >= 0)
    if len(keep) < len(pred):
        log.warning("%s: %d of %d boxes match no ground-truth box within %g m and are left out (the prediction "
                    "challenge forecasts given agents)", ctx.path, len(pred) - len(keep), len(pred), EXPORT_MATCH_M)
    inst = agents(ctx)["instance"][match[keep]].tolist()
    tl, pl = trajs[keep].tolist(), prob[keep].tolist()
    toks = [pred.sample_tokens[s] for s in pred.sample[keep].tolist()]
    return [{"instance": inst[i], "sample": toks[i], "prediction": tl[i], "probabilities": pl[i]}
            for i in range(len(keep))]


FORMAT = base.Format("nuscenes-prediction", "nuScenes prediction challenge submission",
                     "[]: instance, sample, prediction (M x T x 2, global), probabilities (M)",
                     False, looks_like, read, write)
