"""A detector's boxes tracked by fsbench's tracker (``centerpoint``), the tracks the tracking
tests and benchmark score: scenes and timestamps from WORK/gt/samples.parquet."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from fsbench.runs.predictions import Predictions
from fsbench.runs.submission import read_submission
from fsbench.tracking import track_detections


def tracked_detections(detections: Path, work: Path, min_score: float = 0.0) -> Predictions:
    """The boxes of the detection submission ``detections`` with track ids; boxes scoring below
    ``min_score`` are left untracked (-1), as a tracker's output gate leaves them."""
    det = read_submission(detections)
    samples = pq.read_table(work / "gt" / "samples.parquet", columns=["sample_token", "scene_token",
                                                                      "timestamp"]).to_pandas()
    pos = {t: i for i, t in enumerate(samples["sample_token"])}
    rows = np.array([pos[t] for t in det.sample_tokens], np.int64)
    scene = samples["scene_token"].astype("category").cat.codes.to_numpy()[rows]
    tid = track_detections(det.sample, det.translation[:, :2], det.velocity, det.detection_class, det.score, scene,
                           samples["timestamp"].to_numpy()[rows] / 1e6)
    tid[det.score < min_score] = -1
    return dataclasses.replace(det, track_id=tid)
