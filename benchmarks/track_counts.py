"""CLEAR-MOT counts of the tracker over a detection set on a workspace's ground truth.

Usage::

    python benchmarks/track_counts.py --work WORK (--detections FILE | --run NAME)
        [--tracker centerpoint | config.json] [--min-score S] [--birth-score S]
        [--score-gates 0 0.3 0.5] [--radius 2.0] [--per-class] [--json OUT]

The detections (a submission JSON or Parquet table, or the boxes of WORK/runs/NAME) go through
``fsbench.tracking.track_detections``: scenes of WORK/gt/samples.parquet in turn, samples in time
order. The ground truth is WORK/gt/boxes.parquet (``instance_token`` as the object id), kept as
the nuScenes tracking evaluation keeps it: classes the tracker tracks, at least one lidar or
radar point, within the class range of ``detection_cvpr_2019`` from the ego (``ego_dist``), not
in a bicycle rack; the tracked boxes are range-filtered the same way (distance to the sample's
ego pose). For every
score gate, the tracked boxes at or above it are counted against the ground truth with
``fsbench.tracking.mot_counts`` (CLEAR-MOT, class-aware, ``--radius`` m).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fsbench.eval.detection.config import DetectionConfig
from fsbench.io.parquet import read_table
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.predictions import Predictions, split_positions
from fsbench.runs.store import read_predictions, read_run
from fsbench.runs.workspace import Workspace
from fsbench.tracking import (
    TrackerConfig,
    load_tracker_config,
    mot_counts,
    track_detections,
)


def count_tracks(ws: Workspace, pred: Predictions, config: TrackerConfig, gates: list[float], radius_m: float,
                 per_class: bool) -> dict:
    """Track ``pred`` and count it against WORK/gt at each score gate (see the module docstring)."""
    samples = read_table(ws.gt_samples, hint=f"run `fsbench build-gt --work {ws.root}` first")
    tokens = samples.column("sample_token").to_pylist()
    _, scene = np.unique(np.array(samples.column("scene_token").to_pylist(), dtype=object), return_inverse=True)
    t_s = samples.column("timestamp").to_numpy().astype(np.float64) / 1e6
    ego = np.stack([samples.column(f"ego_translation_{c}").to_numpy() for c in "xy"], 1).astype(np.float64)
    frame = np.empty(len(tokens), np.int64)
    frame[np.lexsort((t_s, scene))] = np.arange(len(tokens))  # frames never interleave across scenes

    box_sample = split_positions(pred, tokens, "detections", ws.gt_meta.get("split", "?"), ws.gt)[pred.sample]
    xy = pred.translation[:, :2]
    started = time.perf_counter()
    track_id = track_detections(box_sample, xy, pred.velocity, pred.detection_class, pred.score, scene, t_s, config)
    track_s = time.perf_counter() - started

    ranges = DetectionConfig().class_range_m
    class_range = np.array([ranges[c] for c in DETECTION_CLASSES])
    tracked_classes = [c for c in DETECTION_CLASSES if c in config.max_dist_m]
    pred_dist = np.hypot(*(xy - ego[box_sample]).T)
    pred_keep = (track_id >= 0) & (pred_dist < class_range[pred.detection_class])

    gt = read_table(ws.gt_boxes, hint=f"run `fsbench build-gt --work {ws.root}` again")
    gt_cls_name = np.array(gt.column("detection_class").to_pylist(), dtype=object)
    gt_cls = np.array([DETECTION_CLASSES.index(c) if c in tracked_classes else -1 for c in gt_cls_name])
    pts = gt.column("num_lidar_pts").to_numpy() + gt.column("num_radar_pts").to_numpy()
    gt_dist = gt.column("ego_dist").to_numpy()
    gt_keep = ((gt_cls >= 0) & (pts > 0) & (gt_dist < class_range[np.maximum(gt_cls, 0)])
               & ~gt.column("in_bike_rack").to_numpy(zero_copy_only=False))
    index = {t: i for i, t in enumerate(tokens)}
    gt_frame = frame[np.array([index[t] for t in gt.column("sample_token").to_pylist()], np.int64)]
    _, gt_id = np.unique(np.array(gt.column("instance_token").to_pylist(), dtype=object), return_inverse=True)
    gt_xy = np.stack([gt.column(f"translation_{c}").to_numpy() for c in "xy"], 1)

    out = {"tracker": config.to_json(), "radius_m": radius_m, "boxes": len(pred), "tracked": int((track_id >= 0).sum()),
           "tracks": len(np.unique(track_id[track_id >= 0])), "track_s": round(track_s, 3),
           "gt_boxes": int(gt_keep.sum()), "gt_objects": len(np.unique(gt_id[gt_keep])), "gates": {}}
    for gate in gates:
        keep = pred_keep & (pred.score >= gate)
        rows = {"all": mot_counts(gt_frame[gt_keep], gt_id[gt_keep], gt_xy[gt_keep], gt_cls[gt_keep],
                                  frame[box_sample[keep]], track_id[keep], xy[keep], pred.detection_class[keep],
                                  radius_m).to_json()}
        if per_class:
            for c in tracked_classes:
                ci = DETECTION_CLASSES.index(c)
                g, p = gt_keep & (gt_cls == ci), keep & (pred.detection_class == ci)
                rows[c] = mot_counts(gt_frame[g], gt_id[g], gt_xy[g], gt_cls[g], frame[box_sample[p]], track_id[p],
                                     xy[p], pred.detection_class[p], radius_m).to_json()
        out["gates"][str(gate)] = rows
    return out


def _table(result: dict) -> str:
    keys = ("gt", "predictions", "matches", "misses", "false_positives", "id_switches", "fragments", "mota", "motp_m")
    lines = ["| score gate | subset | GT | tracked boxes | matches | FN | FP | IDSW | FRAG | MOTA | MOTP m |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for gate, rows in result["gates"].items():
        for subset, c in rows.items():
            vals = [f"{c[k]:.3f}" if isinstance(c[k], float) else str(c[k]) for k in keys]
            lines.append(f"| {gate} | {subset} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, required=True)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--detections", type=Path, help="a submission JSON or .parquet predictions table")
    source.add_argument("--run", help="the boxes of WORK/runs/NAME")
    parser.add_argument("--tracker", default="centerpoint", help="preset name or JSON file")
    parser.add_argument("--min-score", type=float, help="override the config's min_score")
    parser.add_argument("--birth-score", type=float, help="override the config's birth_score")
    parser.add_argument("--score-gates", type=float, nargs="+", default=[0.0, 0.3, 0.5])
    parser.add_argument("--radius", type=float, default=2.0)
    parser.add_argument("--per-class", action="store_true")
    parser.add_argument("--json", type=Path, help="also write the counts here")
    args = parser.parse_args()
    config = load_tracker_config(args.tracker)
    overrides = {k: v for k, v in (("min_score", args.min_score), ("birth_score", args.birth_score)) if v is not None}
    if overrides:
        config = dataclasses.replace(config, **overrides)
    ws = Workspace(args.work)
    pred = read_run(ws, args.run)[0] if args.run else read_predictions(args.detections)[0]
    result = count_tracks(ws, pred, config, args.score_gates, args.radius, args.per_class)
    result["source"] = str(args.detections) if args.detections else f"run {args.run}"
    print(f"{result['source']}: {result['boxes']} boxes, {result['tracked']} tracked in {result['tracks']} tracks "
          f"({result['track_s']} s); ground truth {result['gt_boxes']} boxes of {result['gt_objects']} objects")
    print(_table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
