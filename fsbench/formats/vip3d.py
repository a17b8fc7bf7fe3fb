"""ViP3D's ``results_nusc.json`` (``plugin/vip3d/dataset.py`` ``_format_bbox``).

``{"results": {token: [{translation, size, rotation, velocity, tracking_name, tracking_score,
tracking_id, pred_outputs (M, T, 2), pred_probs (M,)}]}}``: everything global (ViP3D moves its
ego-frame forecasts by ego2global before writing), ``pred_probs`` log-softmax. Read: positions
as they are, probability = exp(pred_probs), track_id = the ``tracking_id`` (ViP3D's tracker).
"""

from __future__ import annotations

from typing import Any

import numpy as np

import fsbench.formats.base as base
from fsbench.formats.uniad import box_model, file_nans, nuscenes_boxes, read_results, results_document
from fsbench.runs.predictions import Predictions

_BOX = box_model("tracking_name", "tracking_score", "pred_outputs", "pred_probs")


def looks_like(data: Any) -> bool:
    box = base.first_box(data)
    return box is not None and "pred_outputs" in box and "pred_probs" in box


def read(data: Any, ctx: base.Context) -> Predictions:
    meta, bl = read_results(data, ctx, _BOX)
    cols = nuscenes_boxes(bl, "tracking_name", "tracking_score")
    ctx.check_nans(file_nans(bl, cols["velocity"]))
    ctx.frames.positions(bl.tokens, ctx.path)
    trajs = bl.array("pred_outputs", (-1, -1, 2))
    logp = bl.array("pred_probs", (trajs.shape[1],))
    return base.predictions(ctx.path, bl.tokens, bl.sample, **cols, trajs=trajs, trajs_prob=np.exp(logp),
                            where=bl.where, meta=meta)


def write(pred: Predictions, ctx: base.Context) -> Any:
    trajs, prob = base.global_trajs(pred)
    return results_document(pred, trajs, base.log_prob(prob), ("pred_outputs", "pred_probs"),
                            ("tracking_name", "tracking_score"))


FORMAT = base.Format("vip3d", "ViP3D results_nusc.json",
                     "results.<token>[]: translation, size, rotation, velocity, tracking_name, tracking_score, "
                     "tracking_id, pred_outputs (M x T x 2, global), pred_probs (M, log-softmax)",
                     False, looks_like, read, write)
