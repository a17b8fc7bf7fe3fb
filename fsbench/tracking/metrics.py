"""CLEAR-MOT counts of tracks against ground-truth tracks (Bernardin & Stiefelhagen 2008).

Per frame, in frame order:

1. every ground-truth object whose last matched track (in any earlier frame) is present, of the
   same class and within ``radius_m``, keeps that match (the CLEAR-MOT rule; in increasing
   distance where two objects claim one track);
2. the remaining objects and tracks are matched by the Hungarian algorithm
   (``scipy.optimize.linear_sum_assignment``, minimum total centre distance) over the same-class
   pairs within ``radius_m`` (2-D centre distance, inclusive);
3. a match whose object was last matched to a different track is an ID switch.

Counts over all frames (a ground-truth object present in G frames counts G times):

- ``misses`` FN: objects present but unmatched; ``false_positives`` FP: track boxes unmatched;
- ``id_switches`` IDSW: as above; ``fragments`` FRAG: over each object's own frames (those it is
  present in), the number of times its matched span is interrupted: a matched frame, one or more
  unmatched frames, then a matched frame again (py-motmetrics' ``num_fragmentations``);
- ``MOTA = 1 - (FN + FP + IDSW) / GT`` (GT: the object boxes, summed over frames; NaN without
  any), ``MOTP`` the mean distance of the matches (m).

Boxes with a track id < 0 (detections the tracker did not track) are left out.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

_FAR = 1e9


@dataclasses.dataclass(frozen=True)
class MotCounts:
    """The counts of :func:`mot_counts` (see the module docstring)."""

    gt: int
    predictions: int
    matches: int
    misses: int
    false_positives: int
    id_switches: int
    fragments: int
    distance_sum_m: float

    @property
    def mota(self) -> float:
        """1 - (FN + FP + IDSW) / GT; NaN without ground truth."""
        if self.gt == 0:
            return float("nan")
        return 1.0 - (self.misses + self.false_positives + self.id_switches) / self.gt

    @property
    def motp_m(self) -> float:
        """Mean centre distance of the matches (m); NaN without any."""
        return self.distance_sum_m / self.matches if self.matches else float("nan")

    def to_json(self) -> dict[str, Any]:
        return {"gt": self.gt, "predictions": self.predictions, "matches": self.matches, "misses": self.misses,
                "false_positives": self.false_positives, "id_switches": self.id_switches,
                "fragments": self.fragments, "mota": self.mota, "motp_m": self.motp_m}


def mot_counts(gt_frame: np.ndarray, gt_id: np.ndarray, gt_xy: np.ndarray, gt_cls: np.ndarray,
               track_frame: np.ndarray, track_id: np.ndarray, track_xy: np.ndarray, track_cls: np.ndarray,
               radius_m: float = 2.0) -> MotCounts:
    """CLEAR-MOT counts (module docstring) of G ground-truth boxes against P track boxes.

    ``*_frame`` (G,) / (P,) integer frame of each box (frames are visited in increasing order;
    number them across scenes so that they never interleave); ``gt_id`` (G,) object id (an
    integer, unique across scenes), ``track_id`` (P,) track id (-1: left out; unique across
    scenes); ``*_xy`` (., 2) centres (m); ``*_cls`` (.,) class labels (compared with ``==``).
    One object or track appears at most once per frame."""
    gt_frame, gt_id = np.asarray(gt_frame, np.int64), np.asarray(gt_id, np.int64)
    gt_xy, gt_cls = np.asarray(gt_xy, np.float64).reshape(-1, 2), np.asarray(gt_cls)
    keep = np.asarray(track_id) >= 0
    tr_frame, tr_id = np.asarray(track_frame, np.int64)[keep], np.asarray(track_id, np.int64)[keep]
    tr_xy, tr_cls = np.asarray(track_xy, np.float64).reshape(-1, 2)[keep], np.asarray(track_cls)[keep]
    if not radius_m > 0:
        raise ValueError(f"radius_m must be > 0, got {radius_m}")

    frames = np.union1d(gt_frame, tr_frame)
    g_order, t_order = np.argsort(gt_frame, kind="stable"), np.argsort(tr_frame, kind="stable")
    g_bounds = np.searchsorted(gt_frame[g_order], frames, side="left"), np.searchsorted(gt_frame[g_order], frames,
                                                                                        side="right")
    t_bounds = np.searchsorted(tr_frame[t_order], frames, side="left"), np.searchsorted(tr_frame[t_order], frames,
                                                                                        side="right")
    last_match: dict[int, int] = {}  # object id -> track id of its last match
    was_matched: dict[int, bool] = {}  # object id -> matched at its previous frame
    ever: set[int] = set()
    matches = idsw = frag = 0
    dist_sum = 0.0
    for f in range(len(frames)):
        g = g_order[g_bounds[0][f]:g_bounds[1][f]]
        t = t_order[t_bounds[0][f]:t_bounds[1][f]]
        gid, tid = gt_id[g].tolist(), tr_id[t].tolist()
        if len(g) and len(t):
            d = np.hypot(gt_xy[g, None, 0] - tr_xy[None, t, 0], gt_xy[g, None, 1] - tr_xy[None, t, 1])
            d[(gt_cls[g][:, None] != tr_cls[t][None, :]) | (d > radius_m)] = np.inf
        else:
            d = np.full((len(g), len(t)), np.inf)
        g_taken, t_taken = np.zeros(len(g), bool), np.zeros(len(t), bool)
        pairs: list[tuple[int, int]] = []
        # 1. matches kept from earlier frames
        col_of = {x: j for j, x in enumerate(tid)}
        keep_pairs = [(d[i, col_of[last_match[o]]], i, col_of[last_match[o]]) for i, o in enumerate(gid)
                      if o in last_match and last_match[o] in col_of and np.isfinite(d[i, col_of[last_match[o]]])]
        for _, i, j in sorted(keep_pairs):
            if not t_taken[j]:
                g_taken[i] = t_taken[j] = True
                pairs.append((i, j))
        # 2. Hungarian over the rest
        gi, tj = np.flatnonzero(~g_taken), np.flatnonzero(~t_taken)
        if len(gi) and len(tj):
            sub = d[np.ix_(gi, tj)]
            if np.isfinite(sub).any():
                r, c = linear_sum_assignment(np.where(np.isfinite(sub), sub, _FAR))
                ok = np.isfinite(sub[r, c])
                for i, j in zip(gi[r[ok]].tolist(), tj[c[ok]].tolist()):
                    g_taken[i] = t_taken[j] = True
                    pairs.append((i, j))
        # 3. ID switches, fragments
        for i, j in pairs:
            o, h = gid[i], tid[j]
            if o in last_match and last_match[o] != h:
                idsw += 1
            last_match[o] = h
            dist_sum += float(d[i, j])
        matches += len(pairs)
        for i, o in enumerate(gid):
            now = bool(g_taken[i])
            if now and o in ever and not was_matched[o]:
                frag += 1
            was_matched[o] = now
            if now:
                ever.add(o)
    n_gt, n_tr = len(gt_id), len(tr_id)
    return MotCounts(gt=n_gt, predictions=n_tr, matches=matches, misses=n_gt - matches,
                     false_positives=n_tr - matches, id_switches=idsw, fragments=frag, distance_sum_m=dist_sum)
