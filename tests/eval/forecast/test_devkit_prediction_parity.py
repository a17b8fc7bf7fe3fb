"""Parity with the nuScenes devkit's prediction metrics (MinADEK, MinFDEK, MissRateTopK with
k in {1, 5, 10}) on matched agents, through fsbench's whole forecast evaluation.

Every agent has a full 6 s future (the devkit requires it) and the predictions sit on the ground
truth boxes, so every agent is matched; mode probabilities are distinct (the devkit's quicksort
order of equal probabilities is not defined). fsbench's settings that express the devkit's
rules: K by probability, ADE over the (all valid) steps, FDE at the last step, a miss when every
one of the K modes has a largest error >= 2 m, plain means.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fsbench.eval.detection.evaluate import pred_ego_dist
from fsbench.eval.forecast.evaluate import evaluate_forecast
from fsbench.eval.profiles import Endpoint, MissRule, NoFuture, load_profile
from tests.helpers.devkit_oracle import run_oracle
from tests.helpers.forecast_world import STEPS, Box, Pred, predictions, world

pytestmark = pytest.mark.oracle


@pytest.mark.parametrize("modes", [6, 10, 3])
def test_min_ade_fde_miss_rate_match_devkit(devkit_python, tmp_path, modes):
    rng = np.random.default_rng(modes)
    n = 300
    start = np.stack([np.arange(n) * 10.0, np.zeros(n)], axis=1)
    vel = rng.normal(0, 2, (n, 2))
    gt = start[:, None, :] + vel[:, None, :] * 0.5 * np.arange(1, STEPS + 1)[None, :, None]
    gt = gt + rng.normal(0, 0.3, gt.shape)
    pred = gt[:, None] + rng.normal(0, 1.0, (n, modes, STEPS, 2)).cumsum(axis=2) * rng.uniform(0.1, 1.5, (n, modes, 1, 1))
    prob = rng.dirichlet(np.ones(modes), n)
    np.savez(tmp_path / "in.npz", pred=pred, prob=prob, gt=gt)
    run_oracle("prediction_metrics.py", tmp_path / "in.npz", tmp_path / "out.json")
    ref = json.loads((tmp_path / "out.json").read_text())

    boxes = [Box(i, "car", tuple(start[i]), [tuple(p) for p in gt[i]]) for i in range(n)]
    preds = [Pred(i, "car", tuple(start[i]), 0.9, pred[i].tolist(), prob[i].tolist()) for i in range(n)]
    g, fgt = world(boxes)
    pr, trajs, pb = predictions(preds, n)
    base = load_profile("foresight")
    for j, k in enumerate([1, 5, 10]):
        cfg = dataclasses.replace(base.forecast, modes=k, miss_rule=MissRule.MAX_ANY_STEP, miss_inclusive=True,
                                  endpoint=Endpoint.LAST_VALID, no_future=NoFuture.IGNORE, range_filter_predictions=False)
        res = evaluate_forecast(pr, trajs, pb, pr.sample, pred_ego_dist(pr, pr.sample, g), g, fgt, cfg,
                                {c: 1e9 for c in base.detection.class_range_m})
        got = {r["metric"]: r["value"] for r in res.rows if r["class"] == "all"}
        assert got["matched_recall"] == 1.0
        for name in ("min_ade", "min_fde", "miss_rate"):
            assert got[name] == pytest.approx(ref[name]["row_mean"][j], abs=1e-12, rel=1e-12), (name, k)
        per_agent = res.pairs.sort_by("gt_row")
        for name in ("min_ade", "min_fde", "miss_rate"):
            np.testing.assert_allclose(per_agent.column(name).to_numpy(),
                                       np.array(ref[name]["per_agent"])[:, j], rtol=1e-12, atol=1e-12)
