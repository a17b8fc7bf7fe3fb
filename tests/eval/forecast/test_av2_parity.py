"""Parity with Argoverse 2's forecasting evaluation (av2 0.3.6, ``av2.evaluation.forecasting``)
on an input where both conventions coincide: 6-step (3 s) horizon, static ground truth (a single
motion profile), predictions whose most probable mode is stationary or that move far away
(so AV2's speed-widened thresholds and its min-ADE mode choice decide as fsbench's endpoint rule
does), boxes within 40 m of the ego, every ground truth with at most one prediction near it.

Compared: fsbench's forecast_ap (mean over 0.5, 1, 2, 4 m) per class against av2's mAP_F of the
static profile per category (car -> REGULAR_VEHICLE, pedestrian -> PEDESTRIAN), to 1e-12.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fsbench.eval.detection.evaluate import pred_ego_dist
from fsbench.eval.forecast.evaluate import evaluate_forecast
from fsbench.eval.profiles import load_profile
from tests.helpers.devkit_oracle import AV2, run_oracle
from tests.helpers.forecast_world import STEPS, Box, Pred, predictions, world

pytestmark = pytest.mark.oracle
AV2_NAME = {"car": "REGULAR_VEHICLE", "pedestrian": "PEDESTRIAN"}
FRAMES, SCENES, HORIZON = 14, 2, 6


def build(seed: int):
    rng = np.random.default_rng(seed)
    cells = [(x, y) for x in range(-30, 31, 20) for y in range(-30, 31, 20) if np.hypot(x, y) < 40]
    boxes, preds, labels, av2_preds = [], [], {}, {}
    for s in range(SCENES):
        n_inst = len(cells)
        start = rng.integers(0, FRAMES // 2, n_inst)
        start[0] = 0
        end = np.minimum(start + rng.integers(3, FRAMES, n_inst), FRAMES - 1)
        end[0] = FRAMES - 1  # one instance through the whole scene: every frame but the last has a future
        cls = np.where(rng.random(n_inst) < 0.6, "car", "pedestrian")
        xy = np.array(cells, float) + rng.uniform(-2, 2, (n_inst, 2))
        seq = f"seq{s}"
        labels[seq], av2_preds[seq] = [], {}
        for f in range(FRAMES):
            sample = s * FRAMES + f
            present = np.flatnonzero((start <= f) & (end >= f))
            labels[seq].append({
                "translation_m": [[*xy[i], 0.0] for i in present], "track_id": present.tolist(),
                "name": [AV2_NAME[cls[i]] for i in present], "size": [[4.0, 2.0, 1.5]] * len(present),
                "yaw": [0.0] * len(present), "velocity_m_per_s": [[0.0, 0.0, 0.0]] * len(present),
                "label": [0] * len(present), "ego_translation_m": [[0.0, 0.0, 0.0]] * len(present),
                "timestamp_ns": f * 500_000_000})
            for i in present:
                n_fut = int(min(end[i], f + HORIZON) - f)
                boxes.append(Box(sample, str(cls[i]), tuple(xy[i]), [tuple(xy[i])] * n_fut, scene=s))
            agents = []
            if f < FRAMES - 1:  # the last frame has no ground truth with a future: av2 drops its predictions
                for i in present:
                    if rng.random() < 0.2:
                        continue
                    if rng.random() < 0.75 or end[i] == f:  # stationary at an offset of up to 5 m
                        ang, d = rng.uniform(0, 2 * np.pi), rng.uniform(0, 5)
                        p = xy[i] + d * np.array([np.cos(ang), np.sin(ang)])
                        modes = [[tuple(p)] * STEPS] * 5
                    else:  # on a box with a future, racing away (a forecast miss at every threshold; av2
                        # leaves out unmatched predictions of another motion profile)
                        p = xy[i] + np.array([0.2, 0.0])
                        modes = [[(p[0] + 10.0 * (t + 1), p[1]) for t in range(STEPS)]] * 5
                    preds.append(Pred(sample, str(cls[i]), tuple(p), float(rng.random()), modes, [0.3, 0.2, 0.2, 0.2, 0.1]))
                for _ in range(rng.integers(0, 3)):  # false positives between the cells
                    c = cells[rng.integers(len(cells))]
                    p = (c[0] + 10.0, c[1] + 10.0 * rng.choice([-1, 1]))
                    if np.hypot(*p) >= 40:
                        continue
                    name = str(rng.choice(["car", "pedestrian"]))
                    preds.append(Pred(sample, name, p, float(rng.random()), [[p] * STEPS] * 5, [0.3, 0.2, 0.2, 0.2, 0.1]))
            for pr in [q for q in preds if q.sample == sample]:
                agents.append({"current_translation_m": list(pr.xy), "detection_score": pr.score,
                               "prediction_m": [m[:HORIZON] for m in pr.modes], "score": pr.prob, "name": AV2_NAME[pr.cls]})
            av2_preds[seq][str(f * 500_000_000)] = agents
    return boxes, preds, {"labels": labels, "predictions": av2_preds}


@pytest.mark.parametrize("seed", [0, 1])
def test_forecast_ap_matches_av2(av2_python, tmp_path, seed):
    boxes, preds, av2_input = build(seed)
    (tmp_path / "in.json").write_text(json.dumps(av2_input))
    run_oracle("forecast_eval.py", tmp_path / "in.json", tmp_path / "out.json", spec=AV2)
    ref = json.loads((tmp_path / "out.json").read_text())
    gt, fgt = world(boxes, SCENES * FRAMES)
    pr, trajs, prob = predictions(preds, SCENES * FRAMES)
    base = load_profile("foresight")
    cfg = dataclasses.replace(base.forecast, future_steps=HORIZON, horizons_s=(1.0, 2.0, 3.0))
    res = evaluate_forecast(pr, trajs, prob, pr.sample, pred_ego_dist(pr, pr.sample, gt), gt, fgt, cfg,
                            dict(base.detection.class_range_m))
    ours = {r["class"]: r["value"] for r in res.rows if r["metric"] == "forecast_ap"}
    for cls, name in AV2_NAME.items():
        expected = ref["static"][name]["mAP_F"]
        assert 0 < expected < 1
        assert ours[cls] == pytest.approx(expected, abs=1e-12), cls
