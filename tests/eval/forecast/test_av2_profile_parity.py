"""Parity of the ``av2`` profile with Argoverse 2's forecasting evaluation (av2 0.3.6,
``av2.evaluation.forecasting.eval.evaluate``, top_k 5, max_range_m 50) on moving agents.

The world: two scenes of 14 frames at 0.5 s, ego at the origin; tracks of cars, trucks, buses and
pedestrians that stand, move at a constant velocity or turn and accelerate (static, linear and
non-linear ground truth), every current position within 45 m. Detections lie up to ~2.5 m from
their box (matched at some thresholds and not others); their 5 or 6 modes are the true future
plus noise whose endpoint error straddles the speed-widened thresholds (threshold + elapsed /
3 s x the category's mean speed), the best mode is sometimes the least probable (outside the
first five), some are constant-velocity or stationary; false positives move or stand. The av2
submission stores the modes sorted by probability.

Compared, to 1e-12: every (class, motion profile) cell's mAP_F, ADE and FDE against av2's
``evaluate`` (its rounding switched off), and the overall NaN-skipping means (av2's runner).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fsbench.eval.detection.evaluate import pred_ego_dist
from fsbench.eval.forecast.evaluate import evaluate_forecast
from fsbench.eval.profiles import AV2_MOTION_PROFILES, load_profile
from tests.helpers.devkit_oracle import AV2, run_oracle
from tests.helpers.forecast_world import STEPS, Box, Pred, predictions, world

pytestmark = pytest.mark.oracle
AV2_NAME = {"car": "REGULAR_VEHICLE", "truck": "TRUCK", "bus": "BUS", "pedestrian": "PEDESTRIAN"}
AV2_PROFILE = {"static": "static", "linear": "linear", "non_linear": "non-linear"}
FRAMES, SCENES, HORIZON, DT = 14, 2, 6, 0.5


def _track(rng: np.random.Generator, kind: str, n: int) -> np.ndarray:
    """Positions (n, 2) at frames 0..n-1 of a static, linear or turning track within 45 m."""
    p0 = rng.uniform(-30, 30, 2)
    t = DT * np.arange(n)
    if kind == "static":
        return p0 + rng.normal(0, 0.05, (n, 2))
    speed, heading = rng.uniform(1, 5), rng.uniform(0, 2 * np.pi)
    if kind == "linear":
        return p0 + speed * t[:, None] * np.array([np.cos(heading), np.sin(heading)])
    yaw = heading + rng.uniform(0.3, 0.8) * t  # turning while speeding up
    v = (speed + 0.8 * t)[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    return p0 + np.concatenate([np.zeros((1, 2)), np.cumsum(v[:-1] * DT, axis=0)], axis=0)


def build(seed: int, n_modes: int):
    rng = np.random.default_rng(seed)
    boxes, preds, labels, av2_preds = [], [], {}, {}
    classes = list(AV2_NAME)
    for s in range(SCENES):
        n_inst = 14
        start = rng.integers(0, FRAMES // 2, n_inst)
        start[0] = 0
        end = np.minimum(start + rng.integers(3, FRAMES, n_inst), FRAMES - 1)
        end[0] = FRAMES - 1
        kinds = rng.choice(["static", "linear", "non_linear"], n_inst, p=[0.3, 0.35, 0.35])
        cls = rng.choice(classes, n_inst, p=[0.4, 0.2, 0.1, 0.3])
        tracks = [_track(rng, k, FRAMES) for k in kinds]
        seq = f"seq{s}"
        labels[seq], av2_preds[seq] = [], {}
        for f in range(FRAMES):
            sample = s * FRAMES + f
            present = np.flatnonzero((start <= f) & (end >= f))
            labels[seq].append({
                "translation_m": [[*tracks[i][f], 0.0] for i in present], "track_id": present.tolist(),
                "name": [AV2_NAME[cls[i]] for i in present], "size": [[4.0, 2.0, 1.5]] * len(present),
                "yaw": [0.0] * len(present), "velocity_m_per_s": [[0.0, 0.0, 0.0]] * len(present),
                "label": [0] * len(present), "ego_translation_m": [[0.0, 0.0, 0.0]] * len(present),
                "timestamp_ns": f * 500_000_000})
            for i in present:
                fut = [tuple(tracks[i][g]) for g in range(f + 1, min(end[i], f + HORIZON) + 1)]
                boxes.append(Box(sample, str(cls[i]), tuple(tracks[i][f]), fut, scene=s))
            agents = []
            if f < FRAMES - 1:  # the last frame has no ground truth with a future: av2 never visits it
                for i in present:
                    if rng.random() < 0.15:
                        continue
                    ang, d = rng.uniform(0, 2 * np.pi), rng.uniform(0, 2.5)
                    c = tracks[i][f] + d * np.array([np.cos(ang), np.sin(ang)])
                    true = np.array([tracks[i][min(g, end[i])] for g in range(f + 1, f + 1 + STEPS)])
                    modes = []
                    for _ in range(n_modes):
                        r = rng.random()
                        if r < 0.15:  # stationary at the detection
                            modes.append(np.repeat(c[None], STEPS, axis=0))
                        elif r < 0.3:  # constant velocity from the first true step
                            vel = (true[0] - tracks[i][f]) * rng.uniform(0.5, 1.5)
                            modes.append(c + vel * np.arange(1, STEPS + 1)[:, None])
                        else:  # the true future with an error growing to 0-5 m at the end
                            drift = rng.normal(0, 1, 2)
                            drift *= rng.uniform(0, 5) / max(np.linalg.norm(drift), 1e-9)
                            modes.append(true + (c - tracks[i][f]) * 0.3 + drift * np.linspace(0.2, 1, STEPS)[:, None])
                    prob = rng.dirichlet(np.ones(n_modes))
                    if rng.random() < 0.3:  # the best mode is the least probable one
                        modes[int(np.argmin(prob))] = true
                    preds.append(Pred(sample, str(cls[i]), tuple(c), float(rng.random()),
                                      [list(map(tuple, m)) for m in modes], prob.tolist()))
                for _ in range(rng.integers(0, 4)):  # false positives, moving or standing
                    c = rng.uniform(-35, 35, 2)
                    vel = rng.normal(0, 2, 2) * (rng.random() < 0.6)
                    modes = [c + vel * np.arange(1, STEPS + 1)[:, None] * rng.uniform(0.8, 1.2) for _ in range(n_modes)]
                    preds.append(Pred(sample, str(rng.choice(classes)), tuple(c), float(rng.random()),
                                      [list(map(tuple, m)) for m in modes], rng.dirichlet(np.ones(n_modes)).tolist()))
            for pr in [q for q in preds if q.sample == sample]:
                order = np.argsort(-np.array(pr.prob), kind="stable")  # av2 reads modes 0-4 in stored order
                agents.append({"current_translation_m": list(pr.xy), "detection_score": pr.score,
                               "prediction_m": [pr.modes[m][:HORIZON] for m in order],
                               "score": [pr.prob[m] for m in order], "name": AV2_NAME[pr.cls]})
            av2_preds[seq][str(f * 500_000_000)] = agents
    return boxes, preds, {"labels": labels, "predictions": av2_preds}


def score(boxes, preds, cfg=None):
    gt, fgt = world(boxes, SCENES * FRAMES)
    pr, trajs, prob = predictions(preds, SCENES * FRAMES)
    profile = load_profile("av2")
    cfg = cfg or profile.forecast
    res = evaluate_forecast(pr, trajs, prob, pr.sample, pred_ego_dist(pr, pr.sample, gt), gt, fgt, cfg,
                            dict(profile.detection.class_range_m))
    return {(r["class"], r["metric"]): r["value"] for r in res.rows if r["metric"].startswith("av2_")}


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_av2_profile_matches_av2_evaluate(av2_python, tmp_path, seed):
    n_modes = 5 + seed % 2
    boxes, preds, av2_input = build(seed, n_modes)
    (tmp_path / "in.json").write_text(json.dumps(av2_input))
    run_oracle("forecast_eval.py", tmp_path / "in.json", tmp_path / "out.json", spec=AV2)
    ref = json.loads((tmp_path / "out.json").read_text())
    ours = score(boxes, preds)
    moving_cells = 0
    for cls, name in AV2_NAME.items():
        for prof in AV2_MOTION_PROFILES:
            cell = ref[AV2_PROFILE[prof]][name]
            for metric, key in (("map_f", "mAP_F"), ("ade", "ADE"), ("fde", "FDE")):
                got, want = ours[(cls, f"av2_{metric}_{prof}")], cell[key]
                if np.isnan(want):
                    assert np.isnan(got), (cls, prof, metric)
                else:
                    assert got == pytest.approx(want, abs=1e-12), (cls, prof, metric)
            moving_cells += prof != "static" and 0 < cell["mAP_F"] < 1
    assert moving_cells >= 3  # the linear and non-linear cells carry the comparison
    for metric, key in (("map_f", "mAP_F"), ("ade", "ADE"), ("fde", "FDE")):
        want = np.nanmean([c[key] for p in ref.values() for c in p.values()])
        assert ours[("all", f"av2_{metric}")] == pytest.approx(want, abs=1e-12)
    # the speed-widened thresholds decide: without them the moving cells change
    base = load_profile("av2").forecast
    still = dataclasses.replace(base, av2=dataclasses.replace(
        base.av2, category_speed_m_s={k: 0.0 for k in base.av2.category_speed_m_s}))
    flat = score(boxes, preds, still)
    assert any(flat[(c, f"av2_map_f_{p}")] != ours[(c, f"av2_map_f_{p}")]
               for c in AV2_NAME for p in ("linear", "non_linear") if not np.isnan(ours[(c, f"av2_map_f_{p}")]))
