"""The lock-step CLEAR-MOT engine against a plain per-frame transcription of motmetrics 1.4.0's
``MOTAccumulator.update`` and the metrics the devkit reads from its events, and hand-worked
sequences (a switch, a kept track after a gap, a fragment, a shared last track)."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from fsbench.eval.tracking.mot import MotBoxes, candidate_pairs, clear_mot

TH = 2.0


def boxes_of(gt: list[tuple], pr: list[tuple], n_scenes: int = 1, n_classes: int = 1) -> MotBoxes:
    """gt: (scene, frame, cls, obj, x, y); pr: (scene, frame, cls, trk, score, x, y); gt order = list order."""
    g = np.array(gt, dtype=np.float64).reshape(-1, 6)
    p = np.array(pr, dtype=np.float64).reshape(-1, 7)
    i = np.int64
    return MotBoxes(n_scenes, n_classes, g[:, 0].astype(i), g[:, 1].astype(i), g[:, 2].astype(i), g[:, 3].astype(i),
                    np.arange(len(g)), g[:, 4:6].copy(), p[:, 0].astype(i), p[:, 1].astype(i), p[:, 2].astype(i),
                    p[:, 3].astype(i), p[:, 4].copy(), p[:, 5:7].copy())


def reference(boxes: MotBoxes, lane_cls: list[int], lane_thr: list[float]) -> dict[str, np.ndarray]:
    """Per lane: motmetrics' events frame by frame, then the metrics as the devkit computes them."""
    out = defaultdict(list)
    n_frames = int(max(boxes.gt_frame.max(initial=-1), boxes.pr_frame.max(initial=-1))) + 1
    for c, thr in zip(lane_cls, lane_thr):
        events = []  # (scene, processed frame id, type, oid, d)
        matched_scores = []
        frames = 0
        for s in range(boxes.n_scenes):
            m: dict[int, int] = {}
            fid = 0
            for k in range(n_frames):
                gi = np.flatnonzero((boxes.gt_scene == s) & (boxes.gt_frame == k) & (boxes.gt_cls == c))
                gi = gi[np.argsort(boxes.gt_order[gi], kind="stable")]
                pi = np.flatnonzero((boxes.pr_scene == s) & (boxes.pr_frame == k) & (boxes.pr_cls == c)
                                    & (boxes.pr_score >= thr))
                if not len(gi) and not len(pi):
                    continue
                frames += 1
                oids, hids = boxes.gt_obj[gi], boxes.pr_trk[pi]
                d = np.hypot(*(boxes.gt_xy[gi][:, None, :] - boxes.pr_xy[pi][None, :, :]).transpose(2, 0, 1))
                d = d.reshape(len(gi), len(pi))
                d[d >= TH] = np.nan
                om, hm = np.zeros(len(gi), bool), np.zeros(len(pi), bool)
                if len(gi) and len(pi):
                    for i in range(len(gi)):
                        if oids[i] not in m:
                            continue
                        (js,) = np.nonzero(~hm & (hids == m[oids[i]]))
                        if len(js) and np.isfinite(d[i, js[0]]):
                            om[i], hm[js[0]] = True, True
                            events.append((s, fid, "MATCH", oids[i], d[i, js[0]]))
                            matched_scores.append(boxes.pr_score[pi[js[0]]])
                    dd = d.copy()
                    dd[om, :] = np.nan
                    dd[:, hm] = np.nan
                    valid = np.isfinite(dd)
                    if valid.any():
                        big = 2 * min(dd.shape) * (np.abs(dd[valid]).max() + 1) + 1
                        rr, cc = linear_sum_assignment(np.where(valid, dd, big))
                        for i, j in zip(rr, cc):
                            if not valid[i, j]:
                                continue
                            o, h = oids[i], hids[j]
                            kind = "SWITCH" if o in m and m[o] != h else "MATCH"
                            events.append((s, fid, kind, o, dd[i, j]))
                            if kind == "MATCH":
                                matched_scores.append(boxes.pr_score[pi[j]])
                            om[i], hm[j] = True, True
                            m[o] = h
                for o in oids[~om]:
                    events.append((s, fid, "MISS", o, np.nan))
                for _ in range(int((~hm).sum())):
                    events.append((s, fid, "FP", -1, np.nan))
                fid += 1
        kinds = [e[2] for e in events]
        out["tp"].append(kinds.count("MATCH"))
        out["ids"].append(kinds.count("SWITCH"))
        out["fp"].append(kinds.count("FP"))
        out["fn"].append(kinds.count("MISS"))
        out["frames"].append(frames)
        out["d_sum"].append(sum(e[4] for e in events if e[2] in ("MATCH", "SWITCH")))
        mt = ml = frag = tid = lgd = tracked = 0
        for o in sorted({e[3] for e in events if e[2] != "FP"}):
            seq = [(e[1], e[2] != "MISS") for e in events if e[3] == o and e[2] != "FP"]
            hit = [h for _, h in seq]
            ratio = sum(hit) / len(hit)
            mt += ratio >= 0.8
            ml += ratio < 0.2
            if any(hit):
                tracked += 1
                a, b = hit.index(True), len(hit) - 1 - hit[::-1].index(True)
                inner = hit[a:b + 1]
                frag += sum(1 for x, y in zip(inner, inner[1:]) if x and not y)
                tid += seq[a][0] - seq[0][0]
                run = best = 0
                for h in hit:
                    run = 0 if h else run + 1
                    best = max(best, run)
                lgd += best
        for name, v in (("mt", mt), ("ml", ml), ("frag", frag), ("tid_frames", tid), ("lgd_frames", lgd),
                        ("tracked_objects", tracked)):
            out[name].append(v)
        out["gt"].append(int(np.sum(boxes.gt_cls == c)))
        out["scores"].append(sorted(matched_scores))
    return {k: (np.array(v) if k != "scores" else v) for k, v in out.items()}


def engine(boxes: MotBoxes, lane_cls: list[int], lane_thr: list[float]) -> dict[str, np.ndarray]:
    counts = clear_mot(boxes, np.array(lane_cls), np.array(lane_thr), candidate_pairs(boxes, TH), match_scores=True)
    out = counts.totals()
    out["scores"] = [sorted(counts.match_score[counts.match_lane == lane].tolist()) for lane in range(len(lane_cls))]
    return out


def assert_same(ours: dict, ref: dict) -> None:
    for key in ("tp", "ids", "fp", "fn", "frames", "mt", "ml", "frag", "tid_frames", "lgd_frames",
                "tracked_objects", "gt"):
        np.testing.assert_array_equal(ours[key], ref[key], err_msg=key)
    np.testing.assert_allclose(ours["d_sum"], ref["d_sum"], rtol=0, atol=1e-9)
    assert ours["scores"] == ref["scores"]


def random_world(rng: np.random.Generator, n_scenes: int = 3, n_frames: int = 12, n_obj: int = 14,
                 n_classes: int = 2) -> MotBoxes:
    """Objects walking close to each other; tracks that follow them with noise, swap, drop out,
    hop to a neighbour, plus clutter; scores rounded so that many tie."""
    gt, pr = [], []
    obj = trk = 0
    for s in range(n_scenes):
        for _ in range(n_obj):
            c = int(rng.integers(n_classes))
            a, b = sorted(rng.integers(0, n_frames, 2))
            xy = rng.uniform(0, 12, 2)
            v = rng.normal(0, 0.6, 2)
            tracks = [trk, trk + 1]
            trk += 2
            switch_at = int(rng.integers(a, b + 1))
            score = round(float(rng.uniform(0.2, 1.0)), 1)
            for k in range(a, b + 1):
                p = xy + v * (k - a)
                gt.append((s, k, c, obj, *p))
                if rng.random() < 0.8:
                    t = tracks[0] if k < switch_at else tracks[1]
                    pr.append((s, k, c, t, score, *(p + rng.normal(0, 0.5, 2))))
            obj += 1
        for _ in range(n_obj):
            k = int(rng.integers(n_frames))
            pr.append((s, k, int(rng.integers(n_classes)), trk, round(float(rng.uniform(0, 1)), 1),
                       *rng.uniform(0, 12, 2)))
            trk += 1
    # at most one box per (track, frame): keep the first
    seen, kept = set(), []
    for row in pr:
        if (row[0], row[1], row[3]) not in seen:
            seen.add((row[0], row[1], row[3]))
            kept.append(row)
    gt.sort(key=lambda r: (r[0], r[1], rng.random()))
    return boxes_of(gt, kept, n_scenes, n_classes)


@pytest.mark.parametrize("seed", range(6))
def test_engine_equals_the_per_frame_transcription(seed: int) -> None:
    rng = np.random.default_rng(seed)
    boxes = random_world(rng)
    lane_cls = [0, 0, 0, 1, 1]
    lane_thr = [-np.inf, 0.4, 0.75, -np.inf, 0.5]
    assert_same(engine(boxes, lane_cls, lane_thr), reference(boxes, lane_cls, lane_thr))


def test_crowds_with_components_larger_than_a_star() -> None:
    rng = np.random.default_rng(42)
    boxes = random_world(rng, n_scenes=2, n_frames=10, n_obj=30, n_classes=1)
    assert_same(engine(boxes, [0, 0], [-np.inf, 0.5]), reference(boxes, [0, 0], [-np.inf, 0.5]))


def test_a_switch_a_kept_track_after_a_gap_and_a_fragment() -> None:
    # object 0 at x = 0, 1, 2, 3, 4; track 7 follows it in frames 0-1, is gone in 2, back in 3;
    # track 8 takes it in frame 4: one switch, one fragment (frame 2 missed between matches)
    gt = [(0, k, 0, 0, float(k), 0.0) for k in range(5)]
    pr = [(0, 0, 0, 7, 0.9, 0.1, 0.0), (0, 1, 0, 7, 0.9, 1.1, 0.0), (0, 3, 0, 7, 0.9, 3.1, 0.0),
          (0, 3, 0, 8, 0.9, 3.0, 0.5), (0, 4, 0, 8, 0.9, 4.0, 0.5)]
    out = engine(boxes_of(gt, pr), [0], [-np.inf])
    # frame 3: track 7 kept (the object's last track, within 2 m) though track 8 is nearer; 8 is a FP
    assert out["tp"].tolist() == [3] and out["ids"].tolist() == [1] and out["fp"].tolist() == [1]
    assert out["fn"].tolist() == [1] and out["frag"].tolist() == [1] and out["lgd_frames"].tolist() == [1]
    assert out["tid_frames"].tolist() == [0] and out["mt"].tolist() == [1] and out["frames"].tolist() == [5]
    np.testing.assert_allclose(out["d_sum"], [0.1 + 0.1 + 0.1 + 0.5])


def test_two_objects_sharing_a_last_track_the_first_in_frame_order_keeps_it() -> None:
    # frame 0: track 5 on object 0; frame 1: object 0 missed, track 5 on object 1 (object 1 had
    # none: a match); frame 2: both near track 5, object 1 listed first: it keeps the track
    gt = [(0, 0, 0, 0, 0.0, 0.0), (0, 1, 0, 0, 10.0, 0.0), (0, 1, 0, 1, 0.0, 0.5),
          (0, 2, 0, 1, 0.0, 0.5), (0, 2, 0, 0, 0.0, -0.5)]
    pr = [(0, 0, 0, 5, 1.0, 0.0, 0.0), (0, 1, 0, 5, 1.0, 0.0, 0.4), (0, 2, 0, 5, 1.0, 0.0, 0.0)]
    out = engine(boxes_of(gt, pr), [0], [-np.inf])
    assert out["tp"].tolist() == [3] and out["ids"].tolist() == [0] and out["fn"].tolist() == [2]
    assert_same(out, reference(boxes_of(gt, pr), [0], [-np.inf]))


def test_a_threshold_drops_boxes_and_frames() -> None:
    gt = [(0, 0, 0, 0, 0.0, 0.0)]
    pr = [(0, 0, 0, 1, 0.3, 0.5, 0.0), (0, 1, 0, 2, 0.3, 9.0, 9.0)]
    out = engine(boxes_of(gt, pr), [0, 0], [-np.inf, 0.3 + 1e-9])
    assert out["tp"].tolist() == [1, 0] and out["fp"].tolist() == [1, 0] and out["frames"].tolist() == [2, 1]
    assert out["fn"].tolist() == [0, 1] and out["ml"].tolist() == [0, 1]
