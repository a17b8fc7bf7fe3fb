"""Forecast targets: nearest GT centre within 2 m, shared GTs, none in range, the exact boundary."""

from __future__ import annotations

import math

import pytest
import torch

from fsbench.models.foresight.targets import encode_boxes, forecast_targets


@pytest.mark.parametrize("b", (1, 2, 4))
def test_forecast_targets_by_hand(b: int) -> None:
    # GT0 at (0, 0): future (1, 0), (2, 0) with only step 1 valid; GT1 at (4, 0): (4, 1), (4, 2);
    # GT2 at (0.1, 0) is padding and must never be taken.
    gt_centre = torch.tensor([[0.0, 0.0], [4.0, 0.0], [0.1, 0.0]]).expand(b, 3, 2)
    gt_future = torch.tensor([[[1.0, 0.0], [float("nan"), float("nan")]], [[4.0, 1.0], [4.0, 2.0]],
                              [[0.0, 0.0], [0.0, 0.0]]]).expand(b, 3, 2, 2)
    gt_valid = torch.tensor([[True, False], [True, True], [True, True]]).expand(b, 3, 2)
    gt_mask = torch.tensor([True, True, False]).expand(b, 3)
    # p0 on GT0; p1 0.5 m from GT0 (shares it); p2 far from all; p3 exactly 2 m from GT0 and GT1 (tie ->
    # GT0, boundary inclusive); p4 2.0001 m from GT1 (none); p5 exactly 2 m from GT1.
    pred = torch.tensor([[0.0, 0.0], [0.5, 0.0], [10.0, 10.0], [2.0, 0.0], [6.0001, 0.0], [6.0, 0.0]]).expand(b, 6, 2)
    t = forecast_targets(pred, gt_centre, gt_future, gt_valid, gt_mask, 2.0)
    assert t.gt_index.tolist() == [[0, 0, -1, 0, -1, 1]] * b
    assert t.assigned.tolist() == [[True, True, False, True, False, True]] * b
    assert t.valid[0].tolist() == [[True, False], [True, False], [False, False], [True, False], [False, False],
                                   [True, True]]
    # Displacement = future - GT centre; 0 where invalid (no NaN leaks).
    torch.testing.assert_close(t.displacement[:, 0], torch.tensor([[1.0, 0.0], [0.0, 0.0]]).expand(b, 2, 2))
    torch.testing.assert_close(t.displacement[:, 5], torch.tensor([[0.0, 1.0], [0.0, 2.0]]).expand(b, 2, 2))
    assert torch.isfinite(t.displacement).all() and not t.displacement[:, 2].any()


def test_forecast_targets_without_gt() -> None:
    t = forecast_targets(torch.zeros(2, 3, 2), torch.zeros(2, 0, 2), torch.zeros(2, 0, 4, 2),
                         torch.zeros(2, 0, 4, dtype=torch.bool), torch.zeros(2, 0, dtype=torch.bool), 2.0)
    assert t.displacement.shape == (2, 3, 4, 2) and not t.assigned.any() and (t.gt_index == -1).all()


def test_encode_boxes() -> None:
    code = encode_boxes(torch.tensor([[1.0, 2.0, 3.0]]), torch.tensor([[math.e, 1.0, math.e ** 2]]),
                        torch.tensor([math.pi / 2]), torch.tensor([[0.5, -0.5]]))
    torch.testing.assert_close(code, torch.tensor([[1.0, 2.0, 3.0, 1.0, 0.0, 2.0, 1.0, 0.0, 0.5, -0.5]]),
                               atol=1e-6, rtol=0)
