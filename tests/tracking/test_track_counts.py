"""benchmarks/track_counts.py on the tiny world: the ground truth as detections tracks perfectly."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from fsbench.gt.build import build_gt
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions
from fsbench.runs.workspace import Workspace
from fsbench.tracking import TrackerConfig
from tests.helpers.tiny_world import write_tiny_dataroot

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "track_counts.py"


def load_script():
    spec = importlib.util.spec_from_file_location("track_counts", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_ground_truth_as_detections(tmp_path):
    build_gt(write_tiny_dataroot(tmp_path / "data"), "v1.0-mini", "mini_val", tmp_path / "work")
    ws = Workspace(tmp_path / "work")
    gt = pq.read_table(ws.gt_boxes).to_pandas()
    gt = gt[gt.detection_class.notna()].reset_index(drop=True)  # the car (3 samples), the pedestrian (2)
    tokens = list(dict.fromkeys(gt.sample_token))
    n = len(gt)
    pred = Predictions(
        sample_tokens=tokens, sample=np.array([tokens.index(t) for t in gt.sample_token]),
        translation=gt[["translation_x", "translation_y", "translation_z"]].to_numpy(),
        size=gt[["size_w", "size_l", "size_h"]].to_numpy(),
        rotation=gt[["rotation_w", "rotation_x", "rotation_y", "rotation_z"]].to_numpy(),
        velocity=gt[["velocity_x", "velocity_y"]].to_numpy(),
        detection_class=np.array([DETECTION_CLASSES.index(c) for c in gt.detection_class]),
        score=np.full(n, 0.9), attribute=np.full(n, -1), num_pts=np.full(n, -1), meta={})
    out = load_script().count_tracks(ws, pred, TrackerConfig(), [0.0, 0.95], 2.0, per_class=True)
    assert out["tracked"] == n == 5 and out["tracks"] == 2
    full = out["gates"]["0.0"]
    assert full["all"]["gt"] == 5 and full["all"]["matches"] == 5 and full["all"]["id_switches"] == 0
    assert full["all"]["mota"] == 1.0 and full["car"]["gt"] == 3 and full["pedestrian"]["gt"] == 2
    none = out["gates"]["0.95"]["all"]  # every box below the gate: all missed
    assert (none["predictions"], none["misses"], none["mota"]) == (0, 5, 0.0)
