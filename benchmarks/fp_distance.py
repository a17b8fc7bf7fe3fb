"""Where a run's EPA false positives lie: a diagnostic for docs/benchmarks.md.

The boxes of the foresight profile's 7 movable classes with score >= the gate (0.35) and within their
class range (the devkit's 50 m / 40 m of the ego) are paired with the ground truth (the same classes,
within range, with at least one lidar or radar point) as EPA pairs them: ViP3D's Hungarian matching per
sample, class-agnostic, pairs <= 2 m. Each unpaired box (an EPA false positive, up to the profile's
sample and bike-rack details) is binned by the distance to the nearest ground truth of its sample, any
class, and to the nearest of its own class.

    python benchmarks/fp_distance.py --work WORK --runs anchors foresight [--gate 0.35]
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from scipy.spatial import cKDTree

from fsbench.eval.forecast.matching import hungarian
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.store import read_run

RANGE_M = {"car": 50.0, "truck": 50.0, "bus": 50.0, "trailer": 50.0, "pedestrian": 40.0, "motorcycle": 40.0,
           "bicycle": 40.0}
BINS_M = (0.0, 2.0, 4.0, 8.0, np.inf)
SEPARATION_M = 1e6  # samples placed this far apart so that one KD-tree answers per-sample queries


def _nearest(sample_q: np.ndarray, xy_q: np.ndarray, sample_r: np.ndarray, xy_r: np.ndarray) -> np.ndarray:
    """Distance (Q,) from each query point to the nearest reference point of the same sample (inf for none)."""
    if len(xy_r) == 0:
        return np.full(len(xy_q), np.inf)
    def offset(s: np.ndarray) -> np.ndarray:
        return np.column_stack([s * SEPARATION_M, np.zeros(len(s))])

    d, _ = cKDTree(xy_r + offset(sample_r)).query(xy_q + offset(sample_q))
    return np.where(d < SEPARATION_M / 2, d, np.inf)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--runs", nargs="+", required=True)
    ap.add_argument("--gate", type=float, default=0.35)
    args = ap.parse_args()
    gt = pq.read_table(args.work / "gt" / "boxes.parquet", columns=[
        "sample_token", "detection_class", "translation_x", "translation_y", "num_lidar_pts", "num_radar_pts",
        "ego_dist"]).to_pandas()
    gt = gt[gt.detection_class.isin(list(RANGE_M)) & (gt.num_lidar_pts + gt.num_radar_pts > 0)]
    gt = gt[gt.ego_dist < gt.detection_class.map(RANGE_M)]
    samples = pq.read_table(args.work / "gt" / "samples.parquet",
                            columns=["sample_token", "ego_translation_x", "ego_translation_y"]).to_pandas()
    index = {t: i for i, t in enumerate(samples.sample_token)}
    ego = samples[["ego_translation_x", "ego_translation_y"]].to_numpy()
    g_sample = gt.sample_token.map(index).to_numpy()
    g_xy = gt[["translation_x", "translation_y"]].to_numpy()
    g_cls = gt.detection_class.to_numpy()
    names = np.array(DETECTION_CLASSES, dtype=object)
    print(f"gate {args.gate}; false positives by the distance to the nearest ground truth (any class | same class)")
    for run in args.runs:
        pred, _ = read_run(args.work, run)
        sample = np.array([index[t] for t in pred.sample_tokens])[pred.sample]
        cls = names[pred.detection_class]
        xy = pred.translation[:, :2]
        limit = np.array([RANGE_M.get(c, -1.0) for c in cls])
        keep = (pred.score >= args.gate) & (np.linalg.norm(xy - ego[sample], axis=1) < limit)
        sample, cls, xy = sample[keep], cls[keep], xy[keep]
        paired = hungarian(sample, xy, g_sample, g_xy, 2.0, inclusive=True) >= 0
        fp = ~paired
        d_any = _nearest(sample[fp], xy[fp], g_sample, g_xy)
        d_same = np.full(int(fp.sum()), np.inf)
        for c in np.unique(cls[fp]):
            rows, ref = cls[fp] == c, g_cls == c
            d_same[rows] = _nearest(sample[fp][rows], xy[fp][rows], g_sample[ref], g_xy[ref])
        h_any, _ = np.histogram(d_any, BINS_M)
        h_same, _ = np.histogram(d_same, BINS_M)
        labels = [f"{a:g}-{b:g} m" for a, b in itertools.pairwise(BINS_M)]
        cells = " ".join(f"{lab}: {a} | {s}" for lab, a, s in zip(labels, h_any, h_same))
        print(f"{run}: paired {int(paired.sum())}, false positives {int(fp.sum())}; {cells}")


if __name__ == "__main__":
    main()
