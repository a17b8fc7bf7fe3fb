"""The nuScenes tracking submission (what the devkit's ``TrackingEval`` reads; UniAD, ViP3D and
SparseDrive write it for their tracking scores).

``{"meta": ..., "results": {token: [{sample_token, translation, size, rotation, velocity,
tracking_id, tracking_name, tracking_score, num_pts?}]}}``: boxes global, no forecasts. Read by
:mod:`fsbench.runs.tracking_submission` (other fields ignored, as the devkit ignores them):
class = tracking_name, score = tracking_score, track_id = the tracking ids numbered in order of
first appearance. Written: the run's tracked boxes (``track_id`` >= 0) of the 7 tracking classes,
``tracking_id`` the track id as a string, every sample of the run (empty lists included);
``num_pts`` where the run knows it.
"""

from __future__ import annotations

import logging
from typing import Any, Final

import numpy as np

from fsbench.errors import DataError
import fsbench.formats.base as base
from fsbench.runs.predictions import NO_NUM_PTS, Predictions
from fsbench.runs.tracking_submission import TRACKING_NAMES, tracking_predictions

log = logging.getLogger(__name__)

_FORECAST_FIELDS: Final[tuple[str, ...]] = ("predict_traj", "pred_outputs", "trajs", "traj")


def looks_like(data: Any) -> bool:
    box = base.first_box(data)
    return (box is not None and {"tracking_id", "tracking_name", "tracking_score"} <= set(box)
            and not any(f in box for f in _FORECAST_FIELDS))


def read(data: Any, ctx: base.Context) -> Predictions:
    pred = tracking_predictions(ctx.path, data)
    ctx.check_nans(pred.velocity)
    ctx.frames.positions(pred.sample_tokens, ctx.path)
    return pred


def write(pred: Predictions, ctx: base.Context) -> Any:
    if pred.track_id is None:
        raise DataError(f"{ctx.path}: the run has no track ids (track_id); a tracking submission holds tracks: "
                        "run a tracker (e.g. predict --model tf) first")
    tracked = np.isin(pred.detection_class, [base.DETECTION_CLASSES.index(c) for c in TRACKING_NAMES]) & (
        pred.track_id >= 0)
    if not tracked.all():
        log.warning("%s: %d of %d boxes are untracked or not of a tracking class; left out", ctx.path,
                    int((~tracked).sum()), len(pred))
    results: dict[str, list[dict[str, Any]]] = {}
    names = np.array(base.DETECTION_CLASSES, object)
    for token, rows in zip(pred.sample_tokens, base.by_sample(pred)):
        rows = rows[tracked[rows]]
        t, s, q, v = (pred.translation[rows].tolist(), pred.size[rows].tolist(), pred.rotation[rows].tolist(),
                      pred.velocity[rows].tolist())
        cls, sc, ids, pts = (names[pred.detection_class[rows]].tolist(), pred.score[rows].tolist(),
                             pred.track_id[rows].tolist(), pred.num_pts[rows].tolist())
        results[token] = [{"sample_token": token, "translation": t[i], "size": s[i], "rotation": q[i],
                           "velocity": v[i], "tracking_id": str(ids[i]), "tracking_name": cls[i],
                           "tracking_score": sc[i], **({} if pts[i] == NO_NUM_PTS else {"num_pts": pts[i]})}
                          for i in range(len(rows))]
    return {"meta": {k: v for k, v in pred.meta.items() if k != "forecast_frame"}, "results": results}


FORMAT = base.Format("nuscenes-tracking", "nuScenes tracking submission",
                     "results.<token>[]: translation, size, rotation, velocity, tracking_id, tracking_name, "
                     "tracking_score (global, no forecasts)", False, looks_like, read, write, forecasts=False)
