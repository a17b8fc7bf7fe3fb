"""Track histories of the TF model as arrays (numpy; no torch): one layout for the ground truth
(training) and for the tracker's tracks (``fsbench predict --model tf``).

A history of T_h slots is chronological and right-aligned: slot T_h - 1 is the agent's current
position (always valid), slot T_h - 2 its previous observation, and so on; ``time_s`` is seconds
relative to now (<= 0), NaN and ``xy`` NaN where a slot is invalid. ``ego_offsets`` turns the global
positions into offsets from the current position in the sample's ego frame, the history encoder's
input.
"""

from __future__ import annotations

import numpy as np

from fsbench.models.foresight.data import futures_to_ego
from fsbench.tracking import TrackHistory


def gt_history(past_xy: np.ndarray, past_valid: np.ndarray, past_time_s: np.ndarray, xy: np.ndarray,
               frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Histories of N ground-truth boxes from the boxes table's past columns.

    past_xy (N, P, 2) global, past_valid (N, P), past_time_s (N, P) (<= 0; step 0 the previous sample,
    newest first, as ``fsbench build-gt`` writes them), xy (N, 2) the current centres; ``frames`` T_h.
    Returns xy (N, T_h, 2) global, time_s (N, T_h), valid (N, T_h): slot T_h - 1 the current centre at
    time 0, slot T_h - 1 - k the past step k - 1 (k = 1 .. min(P, T_h - 1)); the rest invalid."""
    n, p = past_valid.shape
    out_xy = np.full((n, frames, 2), np.nan)
    out_t = np.full((n, frames), np.nan)
    valid = np.zeros((n, frames), bool)
    out_xy[:, -1], out_t[:, -1], valid[:, -1] = xy, 0.0, True
    k = min(p, frames - 1)
    if k:
        slots = frames - 2 - np.arange(k)                         # past step j -> slot T_h - 2 - j
        ok = np.asarray(past_valid[:, :k], bool)
        valid[:, slots] = ok
        out_xy[:, slots] = np.where(ok[..., None], past_xy[:, :k], np.nan)
        out_t[:, slots] = np.where(ok, past_time_s[:, :k], np.nan)
    return out_xy, out_t, valid


def tracker_history(history: TrackHistory, xy: np.ndarray, now_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Histories of N detections from ``Tracker.history()`` after the step at ``now_s``: its slots with
    times made relative to now. An untracked detection (no valid slot) gets its current position ``xy``
    (N, 2) alone, valid at time 0 in slot T_h - 1. Returns xy (N, T_h, 2), time_s (N, T_h), valid (N, T_h)."""
    out_xy = np.array(history.xy, np.float64, copy=True)
    out_t = np.asarray(history.time_s, np.float64) - float(now_s)
    valid = np.array(history.valid, bool, copy=True)
    alone = ~valid[:, -1]
    out_xy[alone, -1], out_t[alone, -1], valid[alone, -1] = xy[alone], 0.0, True
    out_xy[~valid], out_t[~valid] = np.nan, np.nan
    return out_xy, out_t, valid


def ego_offsets(xy: np.ndarray, valid: np.ndarray, centre: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """History offsets (N, T_h, 2) in the ego frame: (R^T (p - c))_xy of global positions xy (N, T_h, 2)
    from the current centres c (N, 2+), pose (N, 4, 4) ego -> global of each agent's sample; 0 where
    invalid (N, T_h)."""
    off = futures_to_ego(np.where(valid[..., None], xy, 0.0), centre, pose)
    return np.where(valid[..., None], off, 0.0)


__all__ = ["ego_offsets", "gt_history", "tracker_history"]
