"""CLEAR-MOT events of tracks against ground-truth objects, motmetrics 1.4.0's
``MOTAccumulator.update`` rules as the nuScenes devkit drives them, for many lanes at once.

A *lane* is one class at one score threshold: the ground-truth boxes of the class against the
track boxes of the class whose score is >= the threshold, every scene. Per frame of a scene
(motmetrics' ``update``):

1. **keep**: an object whose last assigned track (from any earlier frame, however long ago) is
   present within the distance threshold takes it again, a MATCH; objects are visited in the
   frame's order, so when two objects share a last track the earlier one takes it;
2. **assign**: the remaining objects and tracks are paired by minimum-cost assignment over the
   pairs within the threshold (motmetrics fills the other entries with a cost so large that
   the solution has the most pairs, then the least total distance); a pair whose object was last
   assigned another track is a SWITCH, else a MATCH, and the object's last track becomes this one;
3. unpaired objects are MISSes, unpaired tracks FPs.

The assignment has the most pairs, then the least total distance, so it splits over the
connected components of the within-threshold pairs: a component of one pair is that pair, one
with a single object or a single track its nearest pair, and the others (a few per frame in
crowds) are solved by scipy's ``linear_sum_assignment`` as motmetrics solves the whole frame.
Equal to motmetrics except where two assignments tie in total distance, which either may break
its own way. Frames are visited in lock step: frame k of every scene and lane is one vectorised
step, so the only Python loops are over the frame index and the larger components.

Shapes: G ground-truth boxes, P track boxes, L lanes, S scenes, O objects.
"""

from __future__ import annotations

import dataclasses
from typing import Final

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from fsbench.eval.detection.algo import candidate_pairs_in_strips
from fsbench.eval.tracking.algo import ratio_flags
from fsbench.typing import FloatArray, IntArray

_COUNTS: Final[tuple[str, ...]] = ("tp", "ids", "fp", "fn", "gt", "frames", "mt", "ml", "frag", "tid_frames",
                                   "lgd_frames", "tracked_objects")


@dataclasses.dataclass(frozen=True)
class MotBoxes:
    """The boxes of one evaluation after its filters and interpolation, one class each.

    Ground truth: ``gt_scene``, ``gt_frame`` (index of the sample in its scene), ``gt_cls``,
    ``gt_obj`` (G,) the object, one per (scene, instance, class), at most one box per frame;
    ``gt_order`` (G,) the box's place in its frame's list (lower first: the devkit's order,
    which decides who keeps a shared track); ``gt_xy`` (G, 2). Tracks: ``pr_scene``,
    ``pr_frame``, ``pr_cls``, ``pr_trk`` (P,) the track (one per (scene, track id)), at most
    one box per frame; ``pr_score`` (P,) the score thresholds compare; ``pr_xy`` (P, 2).
    ``n_scenes``, ``n_classes``: the ranges of scene and class indices."""

    n_scenes: int
    n_classes: int
    gt_scene: IntArray
    gt_frame: IntArray
    gt_cls: IntArray
    gt_obj: IntArray
    gt_order: IntArray
    gt_xy: FloatArray
    pr_scene: IntArray
    pr_frame: IntArray
    pr_cls: IntArray
    pr_trk: IntArray
    pr_score: FloatArray
    pr_xy: FloatArray


@dataclasses.dataclass(frozen=True)
class Pairs:
    """The (ground truth, track box) pairs of one frame and class within the distance threshold,
    sorted by frame: ``gt``, ``pr`` (C,) rows, ``dist`` (C,) metres, ``frame_start`` (F + 1,)."""

    gt: IntArray
    pr: IntArray
    dist: FloatArray
    frame_start: IntArray


@dataclasses.dataclass(frozen=True)
class LaneCounts:
    """The CLEAR-MOT counts of every lane, per scene: each (L, S) array. ``tp`` MATCH and ``ids``
    SWITCH events, ``fp``, ``fn`` (misses), ``gt`` object boxes, ``d_sum`` the distances of the
    matches and switches, ``frames`` the frames with a box of the lane (motmetrics' frames), per
    object ``mt`` / ``ml`` (mostly tracked / lost), ``frag`` (matched runs interrupted and
    resumed), and over the ``tracked_objects`` (matched at least once) ``tid_frames`` (frames
    from the first appearance to the first match) and ``lgd_frames`` (the longest unmatched
    run). ``match_lane``, ``match_score``: the lane and score of every MATCH (not SWITCH) box,
    when asked for (the recall thresholds are made from them)."""

    tp: IntArray
    ids: IntArray
    fp: IntArray
    fn: IntArray
    gt: IntArray
    d_sum: FloatArray
    frames: IntArray
    mt: IntArray
    ml: IntArray
    frag: IntArray
    tid_frames: IntArray
    lgd_frames: IntArray
    tracked_objects: IntArray
    match_lane: IntArray
    match_score: FloatArray

    def totals(self) -> dict[str, np.ndarray]:
        """Every count summed over the scenes: (L,) arrays."""
        out: dict[str, np.ndarray] = {k: getattr(self, k).sum(axis=1) for k in _COUNTS}
        out["d_sum"] = self.d_sum.sum(axis=1)
        return out


def candidate_pairs(boxes: MotBoxes, dist_th_m: float) -> Pairs:
    """Every pair of a ground-truth box and a track box of one scene, frame and class whose
    centre distance (xy, metres) is below ``dist_th_m`` (the devkit sets the others to NaN: no
    pair), sorted by frame."""
    n_frames = _n_frames(boxes)

    def group(scene: IntArray, frame: IntArray, cls: IntArray) -> IntArray:
        return (scene.astype(np.int64) * n_frames + frame) * boxes.n_classes + cls

    c = candidate_pairs_in_strips(group(boxes.pr_scene, boxes.pr_frame, boxes.pr_cls), boxes.pr_xy,
                                  group(boxes.gt_scene, boxes.gt_frame, boxes.gt_cls), boxes.gt_xy, dist_th_m)
    order = np.argsort(boxes.gt_frame[c.gt], kind="stable")
    g, p, d = c.gt[order], c.pred[order], c.dist[order]
    start = np.searchsorted(boxes.gt_frame[g], np.arange(n_frames + 1))
    return Pairs(g, p, d, start)


def _n_frames(boxes: MotBoxes) -> int:
    return int(max(boxes.gt_frame.max(initial=-1), boxes.pr_frame.max(initial=-1))) + 1


def clear_mot(boxes: MotBoxes, lane_cls: IntArray, lane_thr: FloatArray, pairs: Pairs,
              match_scores: bool = False) -> LaneCounts:
    """The CLEAR-MOT counts (module docstring) of every lane: ``lane_cls`` (L,) its class,
    ``lane_thr`` (L,) its score threshold (-inf: every box); lanes sorted by class, then by
    threshold ascending. ``pairs``: :func:`candidate_pairs` of ``boxes``."""
    lane_cls = np.asarray(lane_cls, np.int64)
    lane_thr = np.asarray(lane_thr, np.float64)
    n_lanes, n_sc, n_cls = len(lane_cls), boxes.n_scenes, boxes.n_classes
    if n_lanes and (np.any(lane_cls[1:] < lane_cls[:-1])
                    or np.any((lane_cls[1:] == lane_cls[:-1]) & (lane_thr[1:] < lane_thr[:-1]))):
        raise ValueError("lanes must be sorted by class, then by threshold")
    lane_start = np.searchsorted(lane_cls, np.arange(n_cls))
    lanes_of = np.bincount(lane_cls, minlength=n_cls)

    # objects: their class, scene, span and box count; their index among the objects of their class
    n_obj = int(boxes.gt_obj.max(initial=-1)) + 1
    obj_cls = np.zeros(n_obj, np.int64)
    obj_cls[boxes.gt_obj] = boxes.gt_cls
    obj_scene = np.zeros(n_obj, np.int64)
    obj_scene[boxes.gt_obj] = boxes.gt_scene
    obj_first = np.full(n_obj, np.iinfo(np.int64).max)
    np.minimum.at(obj_first, boxes.gt_obj, boxes.gt_frame)
    obj_last = np.full(n_obj, -1)
    np.maximum.at(obj_last, boxes.gt_obj, boxes.gt_frame)
    obj_count = np.bincount(boxes.gt_obj, minlength=n_obj)
    by_cls = np.argsort(obj_cls, kind="stable")
    objs_of = np.bincount(obj_cls, minlength=n_cls)
    local = np.empty(n_obj, np.int64)
    local[by_cls] = np.arange(n_obj) - np.repeat(np.cumsum(objs_of) - objs_of, objs_of)

    # the (lane, object) state: one slot per object of the lane's class, lane after lane
    slots_of = lanes_of * objs_of
    class_base = np.cumsum(slots_of) - slots_of
    lane_base = class_base[lane_cls] + (np.arange(n_lanes) - lane_start[lane_cls]) * objs_of[lane_cls]
    n_slots = int(slots_of.sum())
    last_track = np.full(n_slots, -1, np.int64)  # motmetrics' m: the object's last assigned track
    first_hit = np.full(n_slots, -1, np.int64)
    last_hit = np.full(n_slots, -1, np.int64)
    hits = np.zeros(n_slots, np.int64)
    frag = np.zeros(n_slots, np.int64)
    mid_gap = np.zeros(n_slots, np.int64)

    # how many lanes of its class each track box passes (thresholds ascending: a prefix of them)
    n_pass = np.zeros(len(boxes.pr_cls), np.int64)
    for c in range(n_cls):
        sel = boxes.pr_cls == c
        thr = lane_thr[lane_start[c]:lane_start[c] + lanes_of[c]]
        n_pass[sel] = np.searchsorted(thr, boxes.pr_score[sel], side="right")

    cells = n_lanes * n_sc
    tp = np.zeros(cells, np.int64)
    ids = np.zeros(cells, np.int64)
    d_sum = np.zeros(cells, np.float64)
    m_lane: list[IntArray] = []
    m_score: list[FloatArray] = []
    n_pr = max(len(boxes.pr_cls), 1)
    for k in range(len(pairs.frame_start) - 1):
        lo, hi = int(pairs.frame_start[k]), int(pairs.frame_start[k + 1])
        if lo == hi:
            continue
        g, p, d = pairs.gt[lo:hi], pairs.pr[lo:hi], pairs.dist[lo:hi]
        rep = n_pass[p]
        total = int(rep.sum())
        if total == 0:
            continue
        within = np.arange(total) - np.repeat(np.cumsum(rep) - rep, rep)
        el = np.repeat(lane_start[boxes.pr_cls[p]], rep) + within
        eg, ep, ed = np.repeat(g, rep), np.repeat(p, rep), np.repeat(d, rep)
        es = lane_base[el] + local[boxes.gt_obj[eg]]
        eh = boxes.pr_trk[ep]
        pk = el * n_pr + ep
        kept = _kept(es, eh, pk, boxes.gt_order[eg], last_track)
        free = np.flatnonzero(~(np.isin(es, es[kept]) | np.isin(pk, pk[kept])))
        assigned = _assign(free, es, pk, ed, boxes.gt_order[eg], ep)
        switch = (last_track[es[assigned]] >= 0) & (last_track[es[assigned]] != eh[assigned])
        last_track[es[assigned]] = eh[assigned]
        matched = np.concatenate([kept, assigned])
        is_switch = np.concatenate([np.zeros(len(kept), bool), switch])
        cell = el[matched] * n_sc + boxes.gt_scene[eg[matched]]
        tp += np.bincount(cell[~is_switch], minlength=cells)
        ids += np.bincount(cell[is_switch], minlength=cells)
        d_sum += np.bincount(cell, weights=ed[matched], minlength=cells)
        if match_scores:
            m_lane.append(el[matched[~is_switch]])
            m_score.append(boxes.pr_score[ep[matched[~is_switch]]])
        s = es[matched]  # one per (lane, object)
        before = first_hit[s] >= 0
        first_hit[s] = np.where(before, first_hit[s], k)
        frag[s] += before & (last_hit[s] < k - 1)
        mid_gap[s] = np.where(before, np.maximum(mid_gap[s], k - last_hit[s] - 1), mid_gap[s])
        last_hit[s] = k
        hits[s] += 1

    out = {"tp": tp.reshape(n_lanes, n_sc), "ids": ids.reshape(n_lanes, n_sc), "d_sum": d_sum.reshape(n_lanes, n_sc)}
    out |= _object_counts(lane_cls, n_sc, lane_base, objs_of, by_cls, obj_scene, obj_first, obj_last, obj_count,
                          first_hit, last_hit, hits, frag, mid_gap)
    gt_cs = np.bincount(boxes.gt_cls * n_sc + boxes.gt_scene, minlength=n_cls * n_sc).reshape(n_cls, n_sc)
    out["gt"] = gt_cs[lane_cls]
    out["fn"] = out["gt"] - out["tp"] - out["ids"]
    out["fp"] = _passing(boxes.pr_cls, boxes.pr_scene, n_pass, lane_start, lanes_of, n_sc) - out["tp"] - out["ids"]
    out["frames"] = _frames(boxes, lane_thr, lane_start, lanes_of)
    return LaneCounts(**out, match_lane=np.concatenate([np.zeros(0, np.int64), *m_lane]),
                      match_score=np.concatenate([np.zeros(0), *m_score]))


def _kept(es: IntArray, eh: IntArray, pk: IntArray, order: IntArray, last_track: IntArray) -> IntArray:
    """Step 1: the pairs (positions) of objects taking their last track again; of objects
    sharing one, the first in frame order."""
    kept = np.flatnonzero(last_track[es] == eh)
    if len(kept) > 1:
        kept = kept[np.lexsort((order[kept], pk[kept]))]
        key = pk[kept]
        kept = kept[np.r_[True, key[1:] != key[:-1]]]
    return kept


def _assign(free: IntArray, es: IntArray, pk: IntArray, dist: FloatArray, order: IntArray, pr: IntArray
            ) -> IntArray:
    """Step 2: the pairs (positions) of a most-pairs, least-total-distance assignment among the
    ``free`` pairs, object nodes ``es``, track nodes ``pk`` (module docstring)."""
    if not len(free):
        return free
    _, oi = np.unique(es[free], return_inverse=True)
    _, ti = np.unique(pk[free], return_inverse=True)
    single = (np.bincount(oi)[oi] == 1) & (np.bincount(ti)[ti] == 1)
    rest = free[~single]
    if not len(rest):
        return free[single]
    o_nodes, oi = np.unique(es[rest], return_inverse=True)
    t_nodes, ti = np.unique(pk[rest], return_inverse=True)
    n_o, n_t = len(o_nodes), len(t_nodes)
    graph = coo_matrix((np.ones(len(rest)), (oi, n_o + ti)), shape=(n_o + n_t, n_o + n_t))
    _, label = connected_components(graph, directed=False)
    comp = label[oi]
    objects = np.bincount(label[:n_o])
    tracks = np.bincount(label[n_o:], minlength=len(objects))
    star = (objects[comp] == 1) | (tracks[comp] == 1)
    picked = [free[single]]
    if star.any():  # one object or one track: its nearest pair (the first of equal distances)
        s, c = rest[star], comp[star]
        by = np.lexsort((dist[s], c))
        s, c = s[by], c[by]
        picked.append(s[np.r_[True, c[1:] != c[:-1]]])
    general = np.flatnonzero(~star)
    if len(general):
        by_comp = general[np.argsort(comp[general], kind="stable")]
        bounds = np.flatnonzero(np.r_[True, np.diff(comp[by_comp]) != 0, True])
        for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
            picked.append(_solve(rest[by_comp[a:b]], es, pk, dist, order, pr))
    return np.concatenate(picked)


def _solve(cand: IntArray, es: IntArray, pk: IntArray, dist: FloatArray, order: IntArray, pr: IntArray) -> IntArray:
    """One component by scipy as motmetrics' ``lsa_solve_scipy`` solves a frame: rows the objects
    in frame order, columns the track boxes in row order, missing pairs at 2 r c + 1 (r the
    smaller side, c the largest distance + 1), assignments on them dropped."""
    rows, ri = np.unique(es[cand], return_inverse=True)
    cols, ci = np.unique(pk[cand], return_inverse=True)
    row_rank = np.empty(len(rows), np.int64)
    first = np.full(len(rows), np.iinfo(np.int64).max)
    np.minimum.at(first, ri, order[cand])
    row_rank[np.argsort(first, kind="stable")] = np.arange(len(rows))
    col_first = np.full(len(cols), np.iinfo(np.int64).max)
    np.minimum.at(col_first, ci, pr[cand])
    col_rank = np.empty(len(cols), np.int64)
    col_rank[np.argsort(col_first, kind="stable")] = np.arange(len(cols))
    costs = np.full((len(rows), len(cols)), np.nan)
    costs[row_rank[ri], col_rank[ci]] = dist[cand]
    valid = np.isfinite(costs)
    big = 2 * min(costs.shape) * (np.abs(costs[valid]).max() + 1) + 1
    r, c = linear_sum_assignment(np.where(valid, costs, big))
    keep = valid[r, c]
    at = np.full(costs.shape, -1, np.int64)
    at[row_rank[ri], col_rank[ci]] = cand
    return at[r[keep], c[keep]]


def _object_counts(lane_cls: IntArray, n_sc: int, lane_base: IntArray, objs_of: IntArray, by_cls: IntArray,
                   obj_scene: IntArray, obj_first: IntArray, obj_last: IntArray, obj_count: IntArray,
                   first_hit: IntArray, last_hit: IntArray, hits: IntArray, frag: IntArray, mid_gap: IntArray
                   ) -> dict[str, IntArray]:
    """MT, ML, FRAG, the TID and LGD frame sums and the tracked objects per (lane, scene) (L, S)
    from the (lane, object) slots."""
    n_lanes = len(lane_cls)
    lane_of_slot = np.repeat(np.arange(n_lanes), objs_of[lane_cls])
    class_first_obj = np.cumsum(objs_of) - objs_of
    obj = by_cls[class_first_obj[lane_cls[lane_of_slot]] + np.arange(len(lane_of_slot)) - lane_base[lane_of_slot]]
    cell = lane_of_slot * n_sc + obj_scene[obj]
    mt, ml = ratio_flags(hits, obj_count[obj])
    tracked = hits > 0
    lead = first_hit - obj_first[obj]
    gap = np.maximum(np.maximum(lead, mid_gap), obj_last[obj] - last_hit)

    def per_cell(values: np.ndarray) -> IntArray:
        ints = np.asarray(values, np.int64)
        return np.bincount(cell, weights=ints, minlength=n_lanes * n_sc).astype(np.int64).reshape(n_lanes, n_sc)

    return {"mt": per_cell(mt), "ml": per_cell(ml), "frag": per_cell(frag),
            "tid_frames": per_cell(np.where(tracked, lead, 0)), "lgd_frames": per_cell(np.where(tracked, gap, 0)),
            "tracked_objects": per_cell(tracked)}


def _at_least(scene: IntArray, n_pass: IntArray, lanes: int, n_sc: int) -> IntArray:
    """(lanes, S): per lane j of a class, the items of each scene with ``n_pass`` > j."""
    hist = np.bincount(scene * (lanes + 1) + n_pass, minlength=n_sc * (lanes + 1)).reshape(n_sc, lanes + 1)
    return np.cumsum(hist[:, ::-1], axis=1)[:, ::-1][:, 1:].T


def _passing(cls: IntArray, scene: IntArray, n_pass: IntArray, lane_start: IntArray, lanes_of: IntArray,
             n_sc: int) -> IntArray:
    """Per (lane, scene) (L, S) the track boxes that pass the lane."""
    out = np.zeros((int(lanes_of.sum()), n_sc), np.int64)
    for c, n in enumerate(lanes_of.tolist()):
        if n:
            sel = cls == c
            out[lane_start[c]:lane_start[c] + n] = _at_least(scene[sel], n_pass[sel], n, n_sc)
    return out


def _frames(boxes: MotBoxes, lane_thr: FloatArray, lane_start: IntArray, lanes_of: IntArray) -> IntArray:
    """Per (lane, scene) (L, S) the frames with a ground-truth box of the lane's class or a track
    box at or above its threshold (motmetrics counts the frames the devkit updates)."""
    n_sc, width = boxes.n_scenes, _n_frames(boxes)
    out = np.zeros((int(lanes_of.sum()), n_sc), np.int64)
    for c, n in enumerate(lanes_of.tolist()):
        if not n:
            continue
        g = boxes.gt_cls == c
        has_gt = np.zeros(n_sc * width, bool)
        has_gt[boxes.gt_scene[g] * width + boxes.gt_frame[g]] = True
        p = boxes.pr_cls == c
        best = np.full(n_sc * width, -np.inf)
        np.maximum.at(best, boxes.pr_scene[p] * width + boxes.pr_frame[p], boxes.pr_score[p])
        only_pr = np.flatnonzero(~has_gt & (best > -np.inf))
        passes = np.searchsorted(lane_thr[lane_start[c]:lane_start[c] + n], best[only_pr], side="right")
        gt_frames = np.bincount(np.flatnonzero(has_gt) // width, minlength=n_sc)
        out[lane_start[c]:lane_start[c] + n] = gt_frames[None, :] + _at_least(only_pr // width, passes, n, n_sc)
    return out
