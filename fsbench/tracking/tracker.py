"""A streaming greedy centre-distance tracker, class-aware, in the style of CenterPoint's.

Per :meth:`Tracker.step` (one sample, its detections in the global frame, ``dt`` seconds after the
previous step of the scene):

1. detections below ``min_score`` or of a class without a gate are ignored (track id -1);
2. each remaining detection is moved back by its velocity x dt (a NaN velocity counts as 0): where
   it was at the previous step;
3. distance matrices (detections x live tracks, one block per class) from those positions to
   each track's last position (its last detection, or where it has coasted to); a pair is
   allowed when the classes are equal and the distance is at most the class's gate
   ``max_dist_m`` (inclusive);
4. greedy assignment over the allowed pairs, each taken when neither side is taken yet, in the
   order of ``greedy_order``: ``distance``, increasing distance; ``score``, the detections by
   decreasing score, each taking its nearest free track (CenterPoint walks the detections in
   its detector's order, which is by decreasing score); ties by distance, then the lower
   detection row, then the older track;
5. a matched track takes the detection's position, velocity and time (appended to its history);
   an unmatched detection with score >= ``birth_score`` starts a new track (a fresh id), one
   below it gets id -1;
6. an unmatched track coasts: its position moves on by its last velocity x dt, its miss count
   grows; it dies when the count exceeds ``max_age_frames``.

:meth:`Tracker.reset` (a new scene) forgets every track; ids are never reused by one tracker, so
a track id names one track in a whole run. Only the assignment loops in Python (over allowed
pairs, in priority order, stopping once one side is used up); the distances, gates, births,
deaths and histories are array operations over all boxes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.tracking.config import TrackerConfig


@dataclasses.dataclass(frozen=True)
class TrackHistory:
    """The histories of the tracks of the last step's N detections, T_h = ``history_frames``.

    Chronological and right-aligned: slot T_h - 1 is the detection of this step itself, slot
    T_h - 2 the track's previous detection, and so on (detections only: frames the track coasted
    through leave no slot; ``time_s`` shows the gaps). Slots before a track's first detection,
    and every slot of an untracked detection (id -1), are invalid: NaN in ``xy`` and ``time_s``.
    """

    track_id: np.ndarray  # (N,) int64, -1 for untracked detections
    xy: np.ndarray  # (N, T_h, 2) global metres
    time_s: np.ndarray  # (N, T_h) the step times (the ``time_s`` given to step)
    valid: np.ndarray  # (N, T_h) bool


class Tracker:
    """The tracker of the module docstring; ``config`` defaults to the ``centerpoint`` preset."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config if config is not None else TrackerConfig()
        self._gate = self.config.gates()  # (C,) 0 where the class is not tracked
        self._next_id = 0
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget every track (call at the start of each scene); ids keep counting."""
        h = self.config.history_frames
        self._time: float | None = None
        self._id = np.zeros(0, np.int64)  # (K,) live tracks
        self._cls = np.zeros(0, np.int64)
        self._pos = np.zeros((0, 2))  # position at the previous step's time
        self._vel = np.zeros((0, 2))  # last detection's velocity, NaN -> 0
        self._misses = np.zeros(0, np.int64)
        self._hist_xy = np.zeros((0, h, 2))
        self._hist_t = np.zeros((0, h))
        self._hist_n = np.zeros(0, np.int64)  # observations kept (<= T_h)
        self._last_rows = np.zeros(0, np.int64)  # track row of each detection of the last step, -1 for none

    @property
    def num_tracks(self) -> int:
        """Live tracks (matched this step or coasting)."""
        return len(self._id)

    @property
    def track_ids(self) -> np.ndarray:
        """(K,) ids of the live tracks (a copy)."""
        return self._id.copy()

    # ------------------------------------------------------------------ one step
    def step(self, xy: np.ndarray, velocity: np.ndarray, cls: np.ndarray, score: np.ndarray,
             time_s: float) -> np.ndarray:
        """Track ids (N,) int64 for N detections: ``xy`` (N, 2) global m, ``velocity`` (N, 2) m/s
        (NaN allowed), ``cls`` (N,) index into ``DETECTION_CLASSES``, ``score`` (N,), ``time_s``
        the sample's time (s; increasing within a scene). -1 for detections not tracked."""
        xy, vel, cls, score = _inputs(xy, velocity, cls, score)
        time_s = float(time_s)
        if not np.isfinite(time_s):
            raise ValueError(f"time_s must be finite, got {time_s}")
        if self._time is not None and not time_s > self._time:
            raise ValueError(f"time_s {time_s} is not after the previous step's {self._time}; steps of a scene "
                             "go forward in time (call reset() at the start of a scene)")
        dt = 0.0 if self._time is None else time_s - self._time
        self._time = time_s
        n, k = len(xy), len(self._id)
        vel0 = np.nan_to_num(vel, nan=0.0)

        gate = self._gate[cls]
        eligible = np.flatnonzero((gate > 0) & (score >= self.config.min_score))
        det_track = np.full(n, -1, np.int64)  # the track row each detection takes
        if len(eligible) and k:
            back = xy - vel0 * dt  # (N, 2) where the detections were at the previous step
            d_rows, t_rows, pair_d = self._candidates(back, cls, eligible)
            if self.config.greedy_order == "score":
                order = np.lexsort((t_rows, d_rows, pair_d, -score[d_rows]))
            else:
                order = np.lexsort((t_rows, d_rows, pair_d))
            rows, cols = _greedy(d_rows[order].tolist(), t_rows[order].tolist(), n, k)
            det_track[rows] = cols

        matched = det_track >= 0
        track_matched = np.zeros(k, bool)
        track_matched[det_track[matched]] = True
        # the unmatched tracks coast (they die below, once they have missed too many frames)
        self._pos[~track_matched] += self._vel[~track_matched] * dt
        self._misses[~track_matched] += 1
        # matched tracks take their detection
        m_det, m_trk = np.flatnonzero(matched), det_track[matched]
        self._pos[m_trk] = xy[m_det]
        self._vel[m_trk] = vel0[m_det]
        self._misses[m_trk] = 0
        self._push(m_trk, xy[m_det], time_s)
        # births
        born = np.zeros(n, bool)
        born[eligible] = score[eligible] >= self.config.birth_score
        born &= ~matched
        b = np.flatnonzero(born)
        if len(b):
            h = self.config.history_frames
            ids = self._next_id + np.arange(len(b), dtype=np.int64)
            self._next_id += len(b)
            self._id = np.concatenate([self._id, ids])
            self._cls = np.concatenate([self._cls, cls[b]])
            self._pos = np.concatenate([self._pos, xy[b]])
            self._vel = np.concatenate([self._vel, vel0[b]])
            self._misses = np.concatenate([self._misses, np.zeros(len(b), np.int64)])
            self._hist_xy = np.concatenate([self._hist_xy, np.full((len(b), h, 2), np.nan)])
            self._hist_t = np.concatenate([self._hist_t, np.full((len(b), h), np.nan)])
            self._hist_n = np.concatenate([self._hist_n, np.zeros(len(b), np.int64)])
            det_track[b] = k + np.arange(len(b))
            self._push(det_track[b], xy[b], time_s)
        # deaths (after the births: rows of this step's detections are remapped)
        alive = self._misses <= self.config.max_age_frames
        if not alive.all():
            new_row = np.cumsum(alive) - 1
            for name in ("_id", "_cls", "_pos", "_vel", "_misses", "_hist_xy", "_hist_t", "_hist_n"):
                setattr(self, name, getattr(self, name)[alive])
            det_track = np.where(det_track >= 0, new_row[np.maximum(det_track, 0)], -1)  # every such row is alive
        self._last_rows = det_track
        return self._ids_of(det_track)

    def _ids_of(self, rows: np.ndarray) -> np.ndarray:
        ids = np.full(len(rows), -1, np.int64)
        ids[rows >= 0] = self._id[rows[rows >= 0]]
        return ids

    def _candidates(self, back: np.ndarray, cls: np.ndarray,
                    eligible: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The allowed (detection row, track row, distance) pairs: one distance block per class
        (detections x tracks of that class), pairs within the class's gate."""
        out_d, out_t, out_dist = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros(0)]
        e_cls = cls[eligible]
        for c in np.intersect1d(e_cls, self._cls).tolist():  # at most C blocks
            dets, trks = eligible[e_cls == c], np.flatnonzero(self._cls == c)
            p, q = back[dets], self._pos[trks]
            d = np.hypot(p[:, None, 0] - q[None, :, 0], p[:, None, 1] - q[None, :, 1])
            i, j = np.nonzero(d <= self._gate[c])
            out_d.append(dets[i])
            out_t.append(trks[j])
            out_dist.append(d[i, j])
        return np.concatenate(out_d), np.concatenate(out_t), np.concatenate(out_dist)

    def _push(self, rows: np.ndarray, xy: np.ndarray, time_s: float) -> None:
        """Append one observation to the histories of ``rows`` (oldest dropped at T_h)."""
        if not len(rows):
            return
        self._hist_xy[rows] = np.concatenate([self._hist_xy[rows, 1:], xy[:, None]], axis=1)
        self._hist_t[rows] = np.concatenate([self._hist_t[rows, 1:], np.full((len(rows), 1), time_s)], axis=1)
        self._hist_n[rows] = np.minimum(self._hist_n[rows] + 1, self.config.history_frames)

    def history(self) -> TrackHistory:
        """The track histories of the last step's detections, aligned with them (see
        :class:`TrackHistory`)."""
        h = self.config.history_frames
        rows = self._last_rows
        n = len(rows)
        tracked = rows >= 0
        xy, t = np.full((n, h, 2), np.nan), np.full((n, h), np.nan)
        count = np.zeros(n, np.int64)
        xy[tracked], t[tracked], count[tracked] = (self._hist_xy[rows[tracked]], self._hist_t[rows[tracked]],
                                                   self._hist_n[rows[tracked]])
        valid = np.arange(h)[None, :] >= (h - count)[:, None]
        xy[~valid] = np.nan
        t[~valid] = np.nan
        return TrackHistory(self._ids_of(rows), xy, t, valid)


def _greedy(rows: list[int], cols: list[int], n_rows: int, n_cols: int) -> tuple[list[int], list[int]]:
    """Greedy one-to-one assignment over candidate pairs given in priority order: each pair is
    taken when its row and its column are both free; stops once either side is used up."""
    row_used, col_used = [False] * n_rows, [False] * n_cols
    limit = min(len(set(rows)), len(set(cols)))
    out_r: list[int] = []
    out_c: list[int] = []
    for r, c in zip(rows, cols):
        if row_used[r] or col_used[c]:
            continue
        row_used[r] = col_used[c] = True
        out_r.append(r)
        out_c.append(c)
        if len(out_r) == limit:
            break
    return out_r, out_c


def _inputs(xy: np.ndarray, velocity: np.ndarray, cls: np.ndarray,
            score: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    xy = np.asarray(xy, np.float64)
    n = len(xy) if xy.ndim else -1
    vel = np.asarray(velocity, np.float64)
    cls_a = np.asarray(cls)
    score = np.asarray(score, np.float64)
    if xy.shape != (n, 2) or vel.shape != (n, 2) or cls_a.shape != (n,) or score.shape != (n,):
        raise ValueError(f"step expects xy (N, 2), velocity (N, 2), cls (N,), score (N,); got {xy.shape}, "
                         f"{vel.shape}, {cls_a.shape}, {score.shape}")
    if n and cls_a.dtype.kind not in "iu":
        raise ValueError(f"cls must hold integer class indices, got {cls_a.dtype}")
    cls_a = cls_a.astype(np.int64)
    if ((cls_a < 0) | (cls_a >= len(DETECTION_CLASSES))).any():
        raise ValueError(f"cls must index DETECTION_CLASSES (0..{len(DETECTION_CLASSES) - 1}), got "
                         f"{cls_a[(cls_a < 0) | (cls_a >= len(DETECTION_CLASSES))][0]}")
    if not np.isfinite(xy).all() or np.isinf(vel).any() or not np.isfinite(score).all():
        raise ValueError("xy and score must be finite and velocity finite or NaN")
    return xy, vel, cls_a, score
