"""Hand-made ground truth and predictions, in memory, for the forecast-metric tests.

Every sample has its ego pose and LIDAR_TOP sensor at the global origin with no rotation, so
local and global coordinates agree. A box is given by its sample, class, xy and the xy of its
future steps (a valid prefix, or explicit per-step validity).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from fsbench.eval.forecast.selection import ForecastGroundTruth
from fsbench.eval.ground_truth import EvalGroundTruth
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs import Predictions

STEPS = 12


def line(x0: float, y0: float, dx: float, dy: float = 0.0, n: int = STEPS) -> list[tuple[float, float]]:
    """n future positions moving by (dx, dy) per step from (x0, y0)."""
    return [(x0 + dx * (t + 1), y0 + dy * (t + 1)) for t in range(n)]


@dataclass
class Box:
    sample: int
    cls: str
    xy: tuple[float, float]
    future: list[tuple[float, float]] = field(default_factory=list)
    valid: list[bool] | None = None  # per step; default: the listed steps
    num_pts: int = 10
    scene: int = 0
    motion: str = "linear"


def world(boxes: list[Box], n_samples: int | None = None) -> tuple[EvalGroundTruth, ForecastGroundTruth]:
    n = len(boxes)
    n_samples = n_samples or (max(b.sample for b in boxes) + 1 if boxes else 1)
    fut = np.full((n, STEPS, 2), np.nan)
    valid = np.zeros((n, STEPS), dtype=bool)
    for i, b in enumerate(boxes):
        for t, p in enumerate(b.future):
            fut[i, t] = p
        v = b.valid if b.valid is not None else [t < len(b.future) for t in range(STEPS)]
        valid[i] = v
        fut[i, ~valid[i]] = np.nan
    xyz = np.array([[b.xy[0], b.xy[1], 0.0] for b in boxes]).reshape(n, 3)
    sample = np.array([b.sample for b in boxes], dtype=np.int64)
    sample_scene = np.zeros(n_samples, dtype=np.int64)
    for b in boxes:
        sample_scene[b.sample] = b.scene
    n_scenes = int(sample_scene.max()) + 1
    gt = EvalGroundTruth(
        sample_tokens=pa.array([f"s{i}" for i in range(n_samples)]), ego_xy=np.zeros((n_samples, 2)),
        token=pa.array([f"a{i}" for i in range(n)], pa.string()), sample=sample,
        detection_class=np.array([DETECTION_CLASSES.index(b.cls) for b in boxes], dtype=np.int64),
        is_rack=np.zeros(n, dtype=bool), translation=xyz, size=np.ones((n, 3)), rotation=np.tile([1.0, 0, 0, 0], (n, 1)),
        velocity=np.zeros((n, 2)), num_pts=np.array([b.num_pts for b in boxes], dtype=np.int64),
        attribute=np.full(n, -1), num_attributes=np.zeros(n, dtype=np.int64),
        ego_dist=np.hypot(xyz[:, 0], xyz[:, 1]), in_bike_rack=np.zeros(n, dtype=bool),
        visibility=np.array(["4"] * n, dtype=object), motion_label=np.array([b.motion for b in boxes], dtype=object),
        checksum_source=__import__("pathlib").Path("memory"))
    offset = np.where(valid, np.arange(1, STEPS + 1)[None, :], -1)
    fgt = ForecastGroundTruth(
        future_xy=fut, future_valid=valid, future_num_pts=np.where(valid, 10, -1), future_offset=offset,
        future_local_xy=fut.copy(), local_xy=xyz[:, :2].copy(), scene=sample_scene[sample],
        sample_scene=sample_scene, scene_tokens=[f"scene{i}" for i in range(n_scenes)],
        to_sensor=np.tile(np.eye(3), (n_samples, 1, 1)), sensor_origin=np.zeros((n_samples, 3)))
    return gt, fgt


@dataclass
class Pred:
    sample: int
    cls: str
    xy: tuple[float, float]
    score: float
    modes: list[list[tuple[float, float]]]  # M x T positions
    prob: list[float] | None = None


def predictions(preds: list[Pred], n_samples: int) -> tuple[Predictions, np.ndarray, np.ndarray]:
    """The Predictions (sample index = GT sample index), trajs (P, M, T, 2) and prob (P, M)."""
    n = len(preds)
    m = max(len(p.modes) for p in preds) if preds else 1
    trajs = np.zeros((n, m, STEPS, 2))
    prob = np.zeros((n, m))
    for i, p in enumerate(preds):
        trajs[i] = np.array(p.modes, dtype=float)
        prob[i] = p.prob if p.prob is not None else np.full(m, 1.0 / m)
    xyz = np.array([[p.xy[0], p.xy[1], 0.0] for p in preds]).reshape(n, 3)
    kw: dict[str, Any] = {"trajs": trajs, "trajs_prob": prob}
    pred = Predictions(
        sample_tokens=[f"s{i}" for i in range(n_samples)], sample=np.array([p.sample for p in preds], dtype=np.int64),
        translation=xyz, size=np.ones((n, 3)), rotation=np.tile([1.0, 0, 0, 0], (n, 1)), velocity=np.zeros((n, 2)),
        detection_class=np.array([DETECTION_CLASSES.index(p.cls) for p in preds], dtype=np.int64),
        score=np.array([p.score for p in preds]), attribute=np.full(n, -1), num_pts=np.full(n, -1), meta={}, **kw)
    return pred, trajs, prob


def metric_rows(boxes: list[Box], preds: list[Pred], cfg: Any, prefix: str) -> dict[tuple[str, str], float]:
    """{(class, metric): value} of the forecast rows whose metric starts with ``prefix``, scoring
    ``preds`` against the one-sample world of ``boxes`` under the forecast config ``cfg``."""
    from fsbench.eval.detection.evaluate import pred_ego_dist
    from fsbench.eval.forecast.evaluate import evaluate_forecast

    gt, fgt = world(boxes, 1)
    pr, trajs, prob = predictions(preds, 1)
    res = evaluate_forecast(pr, trajs, prob, pr.sample, pred_ego_dist(pr, pr.sample, gt), gt, fgt, cfg, {})
    return {(r["class"], r["metric"]): r["value"] for r in res.rows if r["metric"].startswith(prefix)}
