"""Focal and L1 losses, the Hungarian assignment and the forecast loss on hand-made tensors."""

from __future__ import annotations

import math

import pytest
import torch

from fsbench.errors import ConfigError
from fsbench.models.foresight.config import LossConfig
from fsbench.models.foresight.losses import (
    box_l1_loss,
    centre_quality,
    detection_loss,
    detection_targets,
    forecast_loss,
    hungarian_assign,
    match_cost,
    quality_focal_loss,
    sigmoid_focal_loss,
    total_loss,
)

LN2 = math.log(2.0)
CFG = LossConfig()


@pytest.mark.parametrize("b", (1, 2, 3))
def test_focal_loss_by_hand(b: int) -> None:
    # Logits 0 -> p = 0.5, BCE = ln 2, (1 - p_t)^2 = 0.25. Query 0 is class 0: positive 0.25 * 0.25 ln2, its
    # class 1 negative 0.75 * 0.25 ln2; query 1 is background: two negatives 2 * 0.1875 ln2.
    # Sum 0.625 ln2 per batch element, divided by b positives -> 0.625 ln2.
    logits = torch.zeros(b, 2, 2)
    labels = torch.tensor([0, 2]).expand(b, 2)
    torch.testing.assert_close(sigmoid_focal_loss(logits, labels, 0.25, 2.0), torch.tensor(0.625 * LN2))
    # Masking query 1 out leaves 0.25 ln2.
    mask = torch.tensor([True, False]).expand(b, 2)
    torch.testing.assert_close(sigmoid_focal_loss(logits, labels, 0.25, 2.0, mask), torch.tensor(0.25 * LN2))
    # No positives: divided by 1.
    torch.testing.assert_close(sigmoid_focal_loss(torch.zeros(1, 1, 2), torch.tensor([[2]]), 0.25, 2.0),
                               torch.tensor(0.375 * LN2))


def test_centre_quality_by_hand() -> None:
    # Distances 0, 0.5, 0.7, 1.5, 3, 4, 10 m: thresholds met (< 0.5, 1, 2, 4) 4, 3, 3, 2, 1, 0, 0.
    d = torch.tensor([0.0, 0.5, 0.7, 1.5, 3.0, 4.0, 10.0])
    pred = torch.stack([torch.ones(7), d], -1) + torch.tensor([0.0, -2.0])  # exact distances along y
    target = torch.tensor([1.0, -2.0]).expand(7, 2)
    torch.testing.assert_close(centre_quality(pred, target), torch.tensor([1.0, 0.75, 0.75, 0.5, 0.25, 0.0, 0.0]))
    # A non-finite target counts as quality 1; batch dims carry through.
    assert centre_quality(torch.zeros(2, 3, 2), torch.full((2, 3, 2), float("nan"))).tolist() == [[1.0] * 3] * 2


@pytest.mark.parametrize("b", (1, 2, 3))
def test_quality_focal_loss_by_hand(b: int) -> None:
    # Logits 0 -> p = 0.5. Query 0 is class 0 with quality 0.5: target 0.5 at class 0 -> |0.5 - 0.5|^2 = 0,
    # class 1 target 0 -> 0.25 ln2. Query 1 is class 1 with quality 1: class 1 -> 0.25 ln2, class 0 ->
    # 0.25 ln2. Query 2 is background: 2 * 0.25 ln2. Sum 1.25 ln2 over 2 positives -> 0.625 ln2.
    logits = torch.zeros(b, 3, 2)
    labels = torch.tensor([0, 1, 2]).expand(b, 3)
    quality = torch.tensor([0.5, 1.0, 0.3]).expand(b, 3)  # the background's quality is not read
    torch.testing.assert_close(quality_focal_loss(logits, labels, quality, 2.0), torch.tensor(0.625 * LN2))
    # A confident, perfectly calibrated positive (p = quality) costs only its BCE-weighted zero.
    x = math.log(0.75 / 0.25)
    one = quality_focal_loss(torch.tensor([[[x, -30.0]]]), torch.tensor([[0]]), torch.tensor([[0.75]]), 2.0)
    assert float(one) < 1e-12
    # Masking query 2 out leaves 0.75 ln2 over 2 positives.
    mask = torch.tensor([True, True, False]).expand(b, 3)
    torch.testing.assert_close(quality_focal_loss(logits, labels, quality, 2.0, mask), torch.tensor(0.375 * LN2))


def test_detection_loss_with_quality_target() -> None:
    # One positive query 3 m from its GT (quality 0.25, class 1 of 2), one background query; logits 0.
    # QFL: positive class 1 |0.25 - 0.5|^2 * BCE(0, 0.25) = 0.0625 ln2, its class 0 0.25 ln2, background
    # 2 * 0.25 ln2 -> 0.8125 ln2 over 1 positive. L1 = 3 * 2 = 6.
    cfg = LossConfig(cls_target="quality")
    pred = torch.zeros(1, 2, 10)
    pred[0, 0, 0] = 3.0
    codes = torch.zeros(1, 2, 10)
    labels = torch.tensor([[1, 2]])
    out = detection_loss(torch.zeros(1, 2, 2), pred, labels, codes, cfg)
    torch.testing.assert_close(out["cls"], torch.tensor(0.8125 * LN2))
    torch.testing.assert_close(out["loss"], torch.tensor(2 * 0.8125 * LN2 + 0.25 * 6.0))
    with pytest.raises(ConfigError, match="cls_target must be one of hard, quality"):
        LossConfig(cls_target="soft")


def test_box_l1_by_hand() -> None:
    w = torch.tensor(CFG.code_weights)
    # |0 - 1| summed with weights 2,2,1*8 = 12, one positive -> 12.
    pred, target = torch.zeros(2, 10), torch.ones(2, 10)
    torch.testing.assert_close(box_l1_loss(pred, target, torch.tensor([True, False]), w), torch.tensor(12.0))
    # A NaN velocity drops the row but still counts as a positive: 12 / 2.
    target[1, 8] = float("nan")
    torch.testing.assert_close(box_l1_loss(pred, target, torch.tensor([True, True]), w), torch.tensor(6.0))


def test_match_cost_and_hungarian_by_box() -> None:
    # Equal logits (p = 0.5): class cost 2 * (0.0625 - 0.1875) ln2 = -0.25 ln2 everywhere.
    # Boxes differ in x only: pred x = 0, 10; GT x = 9, 1 -> L1 costs [[9, 1], [1, 9]] * 0.25.
    logits = torch.zeros(2, 3)
    pred = torch.zeros(2, 10)
    pred[1, 0] = 10.0
    gt = torch.zeros(2, 10)
    gt[0, 0], gt[1, 0] = 9.0, 1.0
    labels = torch.tensor([0, 2])
    cost = match_cost(logits, pred, labels, gt, CFG)
    torch.testing.assert_close(cost, torch.tensor([[2.25, 0.25], [0.25, 2.25]]) - 0.25 * LN2)
    rows, cols = hungarian_assign(logits, pred, labels, gt, CFG)
    assert rows.tolist() == [0, 1] and cols.tolist() == [1, 0]
    # Velocities (code 8, 9) are not in the cost.
    pred[0, 8] = 100.0
    torch.testing.assert_close(match_cost(logits, pred, labels, gt, CFG)[0, 1], torch.tensor(0.25 - 0.25 * LN2))


def test_hungarian_by_class() -> None:
    # Same boxes; pred 0 is confident in class 1, pred 1 in class 0; GT 0 is class 0, GT 1 class 1.
    logits = torch.tensor([[-4.0, 4.0], [4.0, -4.0]])
    rows, cols = hungarian_assign(logits, torch.zeros(2, 10), torch.tensor([0, 1]), torch.zeros(2, 10), CFG)
    assert cols.tolist() == [1, 0]
    rows, cols = hungarian_assign(logits, torch.zeros(2, 10), torch.zeros(0, dtype=torch.long), torch.zeros(0, 10), CFG)
    assert rows.numel() == 0 and cols.numel() == 0


@pytest.mark.parametrize("b", (1, 2, 3))
def test_detection_targets_and_loss(b: int) -> None:
    # Three queries at x = 0, 5, 10; GT 0 (class 1) at x = 9.5, GT 1 padding; query 2 takes GT 0.
    pred = torch.zeros(b, 3, 10)
    pred[:, :, 0] = torch.tensor([0.0, 5.0, 10.0])
    gt = torch.zeros(b, 2, 10)
    gt[:, 0, 0] = 9.5
    logits = torch.zeros(b, 3, 2)
    gt_labels = torch.tensor([1, 0]).expand(b, 2)
    gt_mask = torch.tensor([True, False]).expand(b, 2)
    labels, codes, positive = detection_targets(logits, pred, gt_labels, gt, gt_mask, CFG)
    assert labels.tolist() == [[2, 2, 1]] * b and positive.tolist() == [[False, False, True]] * b
    torch.testing.assert_close(codes[:, 2, 0], torch.full((b,), 9.5))
    out = detection_loss(logits, pred, labels, codes, CFG)
    # focal: 1 positive (0.0625 ln2) + 5 negatives (0.1875 ln2) per element = 1.0 ln2 per positive;
    # L1: |10 - 9.5| * 2 = 1 per positive. loss = 2 * ln2 + 0.25 * 1.
    torch.testing.assert_close(out["cls"], torch.tensor(LN2))
    torch.testing.assert_close(out["l1"], torch.tensor(1.0))
    torch.testing.assert_close(out["loss"], torch.tensor(2 * LN2 + 0.25))


@pytest.mark.parametrize("b", (1, 2, 3))
def test_forecast_loss_by_hand(b: int) -> None:
    # Agent 0: target (1,0), (2,0); mode 0 exact (ADE 0), mode 1 at the origin (ADE 1.5) -> m^ = 0,
    #   CE with equal logits = ln 2, FDE 0.
    # Agent 1: only step 0 valid, target (3, 4); mode 0 (0, 0) -> 5, mode 1 (3, 0) -> 4: m^ = 1, ADE = FDE = 4,
    #   logits (0, ln 3): CE = -log(3/4) = ln(4/3).
    # Agent 2 unassigned, agent 3 assigned without a valid step: both ignored.
    pred = torch.zeros(b, 4, 2, 2, 2)
    pred[:, 0, 0] = torch.tensor([[1.0, 0.0], [2.0, 0.0]])
    pred[:, 1, 1, 0] = torch.tensor([3.0, 0.0])
    pred[:, 1, 0, 1] = torch.tensor([100.0, 100.0])
    logits = torch.zeros(b, 4, 2)
    logits[:, 1, 1] = math.log(3.0)
    target = torch.zeros(b, 4, 2, 2)
    target[:, 0] = torch.tensor([[1.0, 0.0], [2.0, 0.0]])
    target[:, 1, 0] = torch.tensor([3.0, 4.0])
    target[:, 1, 1] = float("nan")
    valid = torch.tensor([[True, True], [True, False], [True, True], [False, False]]).expand(b, 4, 2)
    assigned = torch.tensor([True, True, False, True]).expand(b, 4)
    pred.requires_grad_(True)
    out = forecast_loss(pred, logits, target, valid, assigned, CFG)
    ce = (LN2 + math.log(4 / 3)) / 2
    torch.testing.assert_close(out["ce"], torch.tensor(ce))
    torch.testing.assert_close(out["ade"], torch.tensor(2.0))
    torch.testing.assert_close(out["fde"], torch.tensor(2.0))
    torch.testing.assert_close(out["loss"], torch.tensor(0.5 * ce + 0.5 * 2.0 + 0.25 * 2.0))
    assert int(out["agents"]) == 2 * b
    out["loss"].backward()
    assert torch.isfinite(pred.grad).all()


def test_forecast_loss_without_agents_and_total() -> None:
    pred = torch.zeros(3, 2, 4, 2, requires_grad=True)
    out = forecast_loss(pred, torch.zeros(3, 2), torch.zeros(3, 4, 2), torch.zeros(3, 4, dtype=torch.bool),
                        torch.ones(3, dtype=torch.bool), CFG)
    assert float(out["loss"].detach()) == 0.0 and int(out["agents"]) == 0
    out["loss"].backward()
    torch.testing.assert_close(total_loss(torch.tensor(1.5), torch.tensor(0.25), CFG), torch.tensor(2.0))


def test_trajectory_ade_by_hand() -> None:
    from fsbench.models.foresight.losses import trajectory_ade
    pred = torch.zeros(1, 3, 2, 2)
    target = torch.tensor([[[[3.0, 4.0], [0.0, 1.0]], [[1.0, 0.0], [9.0, 9.0]], [[5.0, 5.0], [5.0, 5.0]]]])
    valid = torch.tensor([[[True, True], [True, False], [True, True]]])
    rows = torch.tensor([[True, True, False]])
    # agent 0: (5 + 1) / 2 = 3; agent 1: 1 (step 2 invalid); agent 2 not counted -> mean 2
    assert trajectory_ade(pred, target, valid, rows).item() == pytest.approx(2.0)
    none = trajectory_ade(pred.requires_grad_(), target, valid, torch.zeros_like(rows))
    assert none.item() == 0.0 and none.requires_grad
