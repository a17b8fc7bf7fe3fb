"""The bootstrap's vectorised pieces against their one-row numpy references."""

from __future__ import annotations

import numpy as np
import pytest

from fsbench.eval import bootstrap as bs
from fsbench.eval.detection import algo as det


@pytest.mark.parametrize("seed", range(20))
def test_interp_rows_and_shared_equal_np_interp(seed: int) -> None:
    rng = np.random.default_rng(seed)
    b, p = int(rng.integers(1, 6)), int(rng.integers(1, 40))
    xp = np.sort(np.round(rng.uniform(0, 1, (b, p)), 1), axis=1)  # ties on purpose
    x = np.linspace(0, 1, 101)
    for fp in (rng.normal(size=(b, p)), rng.normal(size=p)):
        ref = np.stack([np.interp(x, xp[i], fp[i] if fp.ndim == 2 else fp, right=0) for i in range(b)])
        np.testing.assert_allclose(bs.interp_rows(x, xp, fp, right=0), ref, rtol=0, atol=1e-14)
    shared = np.unique(rng.uniform(0, 1, p))
    vals, q = rng.normal(size=(b, len(shared))), rng.uniform(-0.2, 1.2, (b, 17))
    ref = np.stack([np.interp(q[i], shared, vals[i]) for i in range(b)])
    np.testing.assert_allclose(bs.interp_shared(q, shared, vals), ref, rtol=0, atol=1e-15)


def test_unit_weights_give_the_devkit_curves() -> None:
    # every scene weighted 1: the weighted curves are the devkit's accumulate, AP and TP error
    rng = np.random.default_rng(4)
    n = 300
    is_tp = rng.random(n) < 0.4
    score = np.sort(rng.random(n))[::-1]
    scene = rng.integers(0, 7, n)
    errs = rng.random(int(is_tp.sum()))
    md = det.accumulate(is_tp, score, 150, {"x": errs})
    prec, conf, curves = bs.weighted_curves(is_tp, score, np.ones((2, 7)), scene, np.full(2, 150.0), {"x": errs})
    np.testing.assert_allclose(prec[0], md.precision, atol=1e-12)
    np.testing.assert_allclose(conf[1], md.confidence, atol=1e-12)
    assert det.average_precision(prec, 0.1, 0.1)[0] == pytest.approx(det.calc_ap(md, 0.1, 0.1), abs=1e-12)
    assert det.mean_tp_error(conf, curves["x"], 0.1)[0] == pytest.approx(det.calc_tp(md, 0.1, "x"), abs=1e-12)


def test_scene_weights_are_seeded() -> None:
    a, b = bs.scene_weights(10, 50, 3), bs.scene_weights(10, 50, 3)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (50, 10) and (a.sum(axis=1) == 10).all()
    assert not np.array_equal(a, bs.scene_weights(10, 50, 4))
