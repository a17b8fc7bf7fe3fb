"""EPA over the score gate (epa_curve): the gate grid and its sums, Hungarian matching at every
gate, a hand-worked curve, and the curve against scoring with the profile's gate overridden."""

from __future__ import annotations

import numpy as np
import pytest

from fsbench.eval.detection.evaluate import pred_ego_dist
from fsbench.eval.forecast import gates as gm
from fsbench.eval.forecast import matching as mt
from fsbench.eval.forecast.epa import CURVE_COLUMNS
from fsbench.eval.forecast.evaluate import evaluate_forecast
from fsbench.eval.profiles import Profile, load_profile
from tests.helpers.forecast_world import Box, Pred, line, predictions, world


# ---------------------------------------------------------------------------- gates and sums
def test_gate_grid_and_gate_counts() -> None:
    grid = gm.gate_grid(0.35)
    assert len(grid) == 101 and grid[0] == 0.0 and grid[-1] == 1.0 and grid[35] == 0.35  # 0.35 is on the grid
    assert np.all(np.diff(grid) > 0)
    odd = gm.gate_grid(0.355)
    assert len(odd) == 102 and odd[36] == 0.355 and odd[35] == 0.35 and odd[37] == 0.36
    scores = np.array([0.0, 0.35, 0.351, 1.0])
    # s >= g: 0.0 passes gate 0 only (1 gate); 0.35 passes 0.00..0.35 (36); 0.351 the same; 1.0 all 101
    np.testing.assert_array_equal(gm.gates_passed(scores, grid, True), [1, 36, 36, 101])
    # s > g: 0.0 passes none; 0.35 passes 0.00..0.34 (35); 0.351 passes 0.35 too (36); 1.0 all but 1.00
    np.testing.assert_array_equal(gm.gates_passed(scores, grid, False), [0, 35, 36, 100])


def test_interval_and_prefix_sums() -> None:
    # 3 gates, 2 keys. Items: [0, 3) key 0 w 1; [1, 2) key 0 w 2; [2, 3) key 1 w 5; [0, 0) key 1 w 7 (empty)
    s = gm.interval_sums(np.array([0, 1, 2, 0]), np.array([3, 2, 3, 0]), np.array([0, 0, 1, 1]),
                         np.array([1.0, 2.0, 5.0, 7.0]), 3, 2)
    np.testing.assert_array_equal(s, [[1, 0], [3, 0], [1, 5]])
    # prefix items present at j < n: n = 2 (key 0, w 1), n = 3 (key 0, w 4), n = 0 (key 1, w 9), n = 1 (key 1, w 2)
    w = np.array([[1.0, 10.0], [4.0, 0.0], [9.0, 9.0], [2.0, 1.0]])
    p = gm.prefix_sums(np.array([2, 3, 0, 1]), np.array([0, 0, 1, 1]), w, 3, 2)
    np.testing.assert_array_equal(p[..., 0], [[5, 2], [5, 0], [4, 0]])
    np.testing.assert_array_equal(p[..., 1], [[10, 1], [10, 0], [0, 0]])
    none = np.zeros(0, dtype=np.int64)
    assert gm.interval_sums(none, none, none, np.zeros((0, 2)), 3, 2).shape == (3, 2, 2)


def test_best_gate_prefers_the_profile_gate_on_ties() -> None:
    gates = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    assert gm.best_gate(gates, np.array([0.1, 0.5, np.nan, 0.5, 0.2]), 0.35) == (0.3, 0.5)
    assert gm.best_gate(gates, np.array([0.1, 0.5, np.nan, 0.5, 0.2]), 0.2) == (0.1, 0.5)  # equally near: the lower
    assert gm.best_gate(gates, np.zeros(5), 0.2) == (0.2, 0.0)
    assert gm.best_gate(gates, np.full(5, np.nan), 0.2) is None


# ---------------------------------------------------------------------------- Hungarian at every gate
def _pairs_at(result: tuple[np.ndarray, ...], j: int) -> set[tuple[int, int]]:
    p, g, lo, hi = result
    at = (lo <= j) & (j < hi)
    return set(zip(p[at].tolist(), g[at].tolist()))


def _hungarian_at(pool_p, xy_p, pool_g, xy_g, n_present, j, threshold, inclusive) -> set[tuple[int, int]]:
    present = np.flatnonzero(n_present > j)
    m = mt.hungarian(pool_p[present], xy_p[present], pool_g, xy_g, threshold, inclusive)
    return {(int(present[i]), int(m[i])) for i in np.flatnonzero(m >= 0)}


@pytest.mark.parametrize("seed", range(6))
def test_hungarian_by_gate_equals_hungarian_at_every_gate(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_p, n_g, n_pools = 60, 25, 3  # dense: components of several predictions and ground truths
    pool_p, pool_g = rng.integers(0, n_pools, n_p), rng.integers(0, n_pools, n_g)
    xy_p, xy_g = rng.uniform(0, 10, (n_p, 2)), rng.uniform(0, 10, (n_g, 2))
    grid = gm.gate_grid(0.35)
    inclusive = seed % 2 == 0
    n_present = gm.gates_passed(rng.uniform(0, 1, n_p).round(2), grid, inclusive)
    result = mt.hungarian_by_gate(pool_p, xy_p, pool_g, xy_g, n_present, 2.0, inclusive)
    for j in range(len(grid)):
        assert _pairs_at(result, j) == _hungarian_at(pool_p, xy_p, pool_g, xy_g, n_present, j, 2.0, inclusive), j
    # a finer pooling (each coarse pool split in two) from the coarse result: the same as solving it alone
    near = mt.near_pairs(pool_p, xy_p, pool_g, xy_g, 2.0, inclusive)
    live = n_present[near.pred] > 0
    near = type(near)(near.pred[live], near.gt[live], near.dist[live])
    label = mt.near_components(n_p, n_g, near.pred, near.gt)[0]
    fine_p, fine_g = pool_p * 2 + rng.integers(0, 2, n_p), pool_g * 2 + rng.integers(0, 2, n_g)
    keep_p, keep_g = rng.uniform(size=n_p) < 0.9, rng.uniform(size=n_g) < 0.9
    refined = mt.refine_by_gate(result, near, label, True, fine_p, xy_p, fine_g, xy_g, n_present, 2.0, inclusive,
                                keep_p, keep_g)
    alone_p, alone_g = np.where(keep_p, fine_p, -1), np.where(keep_g, fine_g, -2)
    for j in range(len(grid)):
        assert _pairs_at(refined, j) == _hungarian_at(alone_p, xy_p, alone_g, xy_g, np.where(keep_p, n_present, 0), j,
                                                      2.0, inclusive), j


def test_hungarian_by_gate_non_prefix_case_and_large_pool_fallback() -> None:
    # GT at x = 0 and 1.5; P0 at 0.8 (in at gates j < 3), P1 at 2.6 (j < 1). With both: P0-G0 (0.8) and
    # P1-G1 (1.1), two pairs; P0 alone takes the nearer G1 (0.7 m): the pair P0-G0 holds on j < 1 only.
    xy_p, xy_g = np.array([[0.8, 0.0], [2.6, 0.0]]), np.array([[0.0, 0.0], [1.5, 0.0]])
    zeros = np.zeros(2, dtype=np.int64)
    result = mt.hungarian_by_gate(zeros, xy_p, zeros, xy_g, np.array([3, 1]), 2.0, True)
    assert [_pairs_at(result, j) for j in range(4)] == [{(0, 0), (1, 1)}, {(0, 1)}, {(0, 1)}, set()]
    # a threshold so large that near pairs could sum past FAR_COST: solved gate by gate, same pairs
    big = mt.hungarian_by_gate(zeros, xy_p * 3000, zeros, xy_g * 3000, np.array([3, 1]), 6000.0, True)
    assert [_pairs_at(big, j) for j in range(4)] == [{(0, 0), (1, 1)}, {(0, 1)}, {(0, 1)}, set()]


# ---------------------------------------------------------------------------- a hand-worked curve
GT_A, GT_B = line(0, 0, 1.0), line(1.5, 0, 0.0, 1.0)  # A along +x, B along +y, 12 full steps each


def _curve(profile: Profile | str, boxes: list[Box], preds: list[Pred]):
    prof = load_profile(profile) if isinstance(profile, str) else profile
    gt, fgt = world(boxes)
    pred, trajs, prob = predictions(preds, len(gt.sample_tokens))
    res = evaluate_forecast(pred, trajs, prob, pred.sample, pred_ego_dist(pred, pred.sample, gt), gt, fgt,
                            prof.forecast, dict(prof.detection.class_range_m))
    return res, res.curve.to_pandas()


HAND_BOXES = [Box(0, "car", (0, 0), GT_A), Box(0, "car", (1.5, 0), GT_B)]
HAND_PREDS = [Pred(0, "car", (0.8, 0), 0.9, [GT_A]),  # P1: A's future; 0.8 m from A, 0.7 m from B
              Pred(0, "car", (2.6, 0), 0.6, [GT_B]),  # P2: B's future; 1.1 m from B, 2.6 m from A
              Pred(0, "car", (30, 0), 0.5, [line(30, 0, 1.0)])]  # P3: far from both
ADE_P1_B = float(np.mean(np.hypot(np.arange(1, 13) - 1.5, np.arange(1, 13))))  # P1's forecast against B
FDE_P1_B = float(np.hypot(12 - 1.5, 12))


def test_hand_worked_curve_vip3d() -> None:
    # vip3d (Hungarian for the pairs and EPA, hit: step 12 within 2 m, EPA clipped, gates >=):
    # gates 0.00-0.50: P1-A, P2-B (1.9 m in all beats P1-B alone) both hit; P3 a FP: (2 - 0.5) / 2 = 0.75
    # gates 0.51-0.60: P3 out: 2 / 2 = 1
    # gates 0.61-0.90: P1 alone takes the nearer B and misses: 0 / 2 = 0; its minADE / minFDE against B, a miss
    # gates 0.91-1.00: nothing: 0, no pair
    res, c = _curve("vip3d", HAND_BOXES, HAND_PREDS)
    assert list(c.columns) == list(CURVE_COLUMNS)
    a = c[c.unit == "all"].set_index("gate")
    assert len(a) == 101
    assert set(zip(c.unit, c.level)) == {("vehicle", "group"), ("pedestrian", "group"), ("all", "all")}
    expected = {  # gate range: (epa, hits, false positives, plain matches, matched, minADE, minFDE, MR)
        (0.00, 0.50): (0.75, 2, 1, 2, 2, 0.0, 0.0, 0.0),
        (0.51, 0.60): (1.0, 2, 0, 2, 2, 0.0, 0.0, 0.0),
        (0.61, 0.90): (0.0, 0, 0, 1, 1, ADE_P1_B, FDE_P1_B, 1.0),
        (0.91, 1.00): (0.0, 0, 0, 0, 0, np.nan, np.nan, np.nan)}
    for (lo, hi), (epa, hits, fp, tp, matched, ade, fde, mr) in expected.items():
        rows = a[(a.index >= lo - 1e-9) & (a.index <= hi + 1e-9)]
        assert len(rows) == round((hi - lo) * 100) + 1
        np.testing.assert_array_equal(rows.epa, epa)
        np.testing.assert_array_equal(rows.hits, hits)
        np.testing.assert_array_equal(rows.false_positives, fp)
        np.testing.assert_array_equal(rows.plain_matches, tp)
        np.testing.assert_array_equal(rows["gt"], 2)
        np.testing.assert_array_equal(rows.matched, matched)
        np.testing.assert_allclose(rows.min_ade, ade, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rows.min_fde, fde, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(rows.miss_rate, mr)
    # the best gate: EPA 1 on 0.51-0.60, the nearest to the profile's 0.35 is 0.51
    assert res.gate == {"unit": "all", "profile_gate": 0.35, "profile_epa": 0.75, "best_gate": 0.51, "best_epa": 1.0}


def test_hand_worked_curve_uniad_is_prefix_counts() -> None:
    # uniad (greedy by score, 2 m strict; the trajectory test inside the matching; (H - 0.5 F) / (N + 1e-5)):
    # P1 (0.9) is nearest to B and misses it: no hit, B stays free; P2 (0.6) then takes B with a hit. Plain
    # matching: P1-B, P2 finds A at 2.6 m: a FP; P3 a FP. Gates 0.00-0.50: H 1, F 2: 0; 0.51-0.60: H 1, F 1:
    # 0.5 / (2 + 1e-5); 0.61-0.90: P1 only, H 0, F 0: 0; 0.91-1.00: nothing. The pairs: P1-B wherever P1 is in.
    res, c = _curve("uniad", HAND_BOXES, HAND_PREDS)
    a = c[c.unit == "all"].set_index("gate")
    expected = {(0.00, 0.50): (0.0, 1, 2, 1, 1), (0.51, 0.60): (0.5 / (2 + 1e-5), 1, 1, 1, 1),
                (0.61, 0.90): (0.0, 0, 0, 1, 1), (0.91, 1.00): (0.0, 0, 0, 0, 0)}
    for (lo, hi), (epa, hits, fp, tp, matched) in expected.items():
        rows = a[(a.index >= lo - 1e-9) & (a.index <= hi + 1e-9)]
        np.testing.assert_allclose(rows.epa, epa, rtol=0, atol=1e-15)
        assert rows.hits.tolist() == [hits] * len(rows) and rows.false_positives.tolist() == [fp] * len(rows)
        assert rows.plain_matches.tolist() == [tp] * len(rows) and rows.matched.tolist() == [matched] * len(rows)
    np.testing.assert_allclose(a.loc[0.2:0.9, "min_ade"], ADE_P1_B, rtol=0, atol=1e-12)  # plain mean, not the TP curve
    assert a.loc[0.35, "epa"] == res.summary["epa/all"] == 0.0
    assert res.gate["best_gate"] == 0.51 and res.gate["best_epa"] == pytest.approx(0.5 / (2 + 1e-5), abs=1e-15)


# ---------------------------------------------------------------------------- the curve against re-scoring
CLASSES = ["car", "truck", "pedestrian", "bicycle", "bus", "barrier"]


def _random_world(seed: int) -> tuple[list[Box], list[Pred]]:
    """12 samples in 3 scenes; boxes of several classes with mostly full futures; 0-2 predictions
    per box (mostly its class, forecasts near its future) and some far false positives; scores
    rounded to the gate grid (ties with the gates and between predictions)."""
    rng = np.random.default_rng(seed)
    boxes, preds = [], []
    for s in range(12):
        for _ in range(rng.integers(0, 9)):
            c = str(rng.choice(CLASSES))
            x, y = rng.uniform(-30, 30, 2)
            v = rng.normal(0, 1, 2)
            n = 12 if rng.uniform() < 0.7 else int(rng.integers(0, 12))
            boxes.append(Box(s, c, (x, y), line(x, y, v[0], v[1], n=n), scene=s // 4))
            for _ in range(rng.integers(0, 3)):
                px, py = x + rng.normal(0, 0.8), y + rng.normal(0, 0.8)
                modes = [line(px, py, v[0] + rng.normal(0, 0.08), v[1] + rng.normal(0, 0.08)) for _ in range(3)]
                pc = c if rng.uniform() < 0.8 else str(rng.choice(CLASSES))
                preds.append(Pred(s, pc, (px, py), round(float(rng.uniform()), 2), modes,
                                  list(rng.dirichlet(np.ones(3)))))
        for _ in range(rng.integers(0, 3)):
            px, py = rng.uniform(-30, 30, 2)
            preds.append(Pred(s, str(rng.choice(CLASSES)), (px, py), round(float(rng.uniform()), 2),
                              [line(px, py, 1, 0)] * 3))
    return boxes, preds


def _with_gate(profile: Profile, gate: float, inclusive: bool | None = None) -> Profile:
    data = profile.to_json()
    data["forecast"]["score_gate"] = gate
    if inclusive is not None:
        data["forecast"]["score_gate_inclusive"] = inclusive
    return Profile.from_json(data)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize(("profile", "inclusive"), [("foresight", None), ("uniad", None), ("sparsedrive", None),
                                                    ("vip3d", None), ("foresight", False), ("uniad", False)])
def test_curve_equals_scoring_at_each_gate(seed: int, profile: str, inclusive: bool | None) -> None:
    boxes, preds = _random_world(seed)
    gt, fgt = world(boxes, 12)
    pred, trajs, prob = predictions(preds, 12)
    dist = pred_ego_dist(pred, pred.sample, gt)
    base = _with_gate(load_profile(profile), load_profile(profile).forecast.score_gate, inclusive)
    ranges = dict(base.detection.class_range_m)
    res = evaluate_forecast(pred, trajs, prob, pred.sample, dist, gt, fgt, base.forecast, ranges)
    curve = res.curve.to_pandas().set_index(["gate", "unit", "level"])
    epa_all = []
    for gate in [0.0, 0.05, 0.2, 0.33, 0.35, 0.5, 0.61, 0.8, 1.0]:
        cfg = _with_gate(base, gate).forecast
        again = evaluate_forecast(pred, trajs, prob, pred.sample, dist, gt, fgt, cfg, ranges)
        values = {(r["metric"], r["class"]): r["value"] for r in again.rows}
        epa = {(r["class"], r["level"]): r["value"] for r in again.rows if r["metric"] == "epa"}
        scenes = again.scene_stats.to_pandas().groupby("unit").sum(numeric_only=True)
        pairs = again.pairs.to_pandas()
        assert len(epa) == len(curve.loc[gate])
        for (unit, level), value in epa.items():
            row = curve.loc[(gate, unit, level)]
            assert row.epa == value or (np.isnan(row.epa) and np.isnan(value)), (gate, unit, level)
            assert (row.hits, row.false_positives, row["gt"], row.plain_matches) == tuple(
                scenes.loc[unit, ["epa_hits", "epa_fp", "epa_gt", "epa_tp"]]), (gate, unit)
        row = curve.loc[(gate, "all", "all")]
        assert row.matched == len(pairs)
        for m in ("min_ade", "min_fde", "miss_rate"):  # plain means over the pairs, whatever the aggregation
            ref = pairs[m].dropna()
            np.testing.assert_allclose(row[m], ref.mean() if len(ref) else np.nan, rtol=0, atol=1e-12)
            if base.forecast.aggregation.value == "mean":
                np.testing.assert_allclose(row[m], values[(m, "all")], rtol=0, atol=1e-12)
        epa_all.append(row.epa)
    assert len(set(np.round(epa_all, 12))) > 2  # the gate changes EPA in this world
    own = curve.loc[(base.forecast.score_gate, "all", "all")]
    assert own.epa == res.summary["epa/all"] == res.gate["profile_epa"]
