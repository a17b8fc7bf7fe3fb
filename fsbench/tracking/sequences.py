"""The tracker over a whole detection set: every scene in turn, each sample in time order."""

from __future__ import annotations

import numpy as np

from fsbench.tracking.config import TrackerConfig
from fsbench.tracking.tracker import Tracker


def track_detections(sample: np.ndarray, xy: np.ndarray, velocity: np.ndarray, cls: np.ndarray,
                     score: np.ndarray, sample_scene: np.ndarray, sample_time_s: np.ndarray,
                     config: TrackerConfig | None = None) -> np.ndarray:
    """Track ids (P,) int64 of P detections (-1: not tracked), ids unique over the call.

    ``sample`` (P,) index of each box's sample; ``xy``, ``velocity`` (P, 2), ``cls``, ``score``
    (P,) as :meth:`Tracker.step` takes them; ``sample_scene`` (S,) the scene (any integer) and
    ``sample_time_s`` (S,) the time (s) of each sample. Scenes are visited in increasing scene
    number, with a reset before each; samples in increasing time; a sample's boxes in their
    order. Samples without boxes are steps with no detections (their tracks coast)."""
    sample = np.asarray(sample, np.int64)
    sample_scene, sample_time_s = np.asarray(sample_scene), np.asarray(sample_time_s, np.float64)
    xy, velocity = np.asarray(xy, np.float64), np.asarray(velocity, np.float64)
    cls, score = np.asarray(cls, np.int64), np.asarray(score, np.float64)
    if len(sample) and ((sample < 0) | (sample >= len(sample_scene))).any():
        raise ValueError(f"sample indices must be in [0, {len(sample_scene)})")
    tracker = Tracker(config)
    out = np.full(len(sample), -1, np.int64)
    by_sample = np.argsort(sample, kind="stable")
    starts = np.searchsorted(sample[by_sample], np.arange(len(sample_scene) + 1))
    visit = np.lexsort((sample_time_s, sample_scene))  # scene, then time
    prev_scene = None
    for s in visit.tolist():
        if sample_scene[s] != prev_scene:
            tracker.reset()
            prev_scene = sample_scene[s]
        rows = by_sample[starts[s]:starts[s + 1]]
        out[rows] = tracker.step(xy[rows], velocity[rows], cls[rows], score[rows], float(sample_time_s[s]))
    return out
