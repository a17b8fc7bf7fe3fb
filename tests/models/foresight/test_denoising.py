"""Detection denoising: the group count rule, the noised copies and their labels, the attention mask,
and the denoising term of the frame loss."""

from __future__ import annotations

import math

import pytest
import torch

from fsbench.errors import ConfigError
from fsbench.models.foresight.config import DenoisingConfig
from fsbench.models.foresight.denoising import (
    denoising_attention_mask,
    group_count,
    make_denoising,
)
from fsbench.models.foresight.targets import encode_boxes

C = 4


def gt(b: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Row 0: GT in slots 1 and 3 (slots 0, 2 padding); row 1: only slot 2 (when b > 1)."""
    g = 4
    centre = torch.arange(b * g * 3, dtype=torch.float64).reshape(b, g, 3)
    size = torch.tensor([2.0, 4.0, 1.0], dtype=torch.float64).expand(b, g, 3)
    yaw = torch.full((b, g), 0.3, dtype=torch.float64)
    vel = torch.ones(b, g, 2, dtype=torch.float64)
    vel[0, 3] = float("nan")
    code = encode_boxes(centre, size, yaw, vel)
    labels = torch.arange(b * g).reshape(b, g) % C
    mask = torch.zeros(b, g, dtype=torch.bool)
    mask[0, 1] = mask[0, 3] = True
    if b > 1:
        mask[1, 2] = True
    return labels, code, mask


@pytest.mark.parametrize(("groups", "max_q", "most", "want"), [
    (10, 300, 30, 10), (10, 300, 40, 7), (3, 96, 35, 2), (3, 96, 200, 1), (0, 300, 5, 0), (3, 96, 0, 0)])
def test_group_count_is_streampetrs_rule(groups: int, max_q: int, most: int, want: int) -> None:
    assert group_count(DenoisingConfig(det_groups=groups, max_queries=max_q), most) == want


@pytest.mark.parametrize("b", [1, 2])
def test_copies_keep_the_gt_and_move_the_centre_within_half_the_size(b: int) -> None:
    labels, code, mask = gt(b)
    cfg = DenoisingConfig(det_groups=3, max_queries=300, noise=1.0, split=0.75)
    dn = make_denoising(labels, code, mask, C, cfg, torch.Generator().manual_seed(0))
    assert dn is not None and dn.groups == 3 and dn.pad == 2
    assert dn.boxes.shape == (b, 6, 10) and dn.scores.shape == (b, 6, C) and dn.labels.shape == (b, 6)
    # row 0's valid GT (slots 1, 3) come first, in order, in every group; row 1 has one GT and one padding
    want_valid = torch.tensor([[True, True] * 3, [True, False] * 3][:b])
    assert torch.equal(dn.valid, want_valid)
    torch.testing.assert_close(dn.target[0, :2], code[0, [1, 3]], equal_nan=True)
    torch.testing.assert_close(dn.target[0, 2:4], code[0, [1, 3]], equal_nan=True)
    if b > 1:
        torch.testing.assert_close(dn.target[1, 0], code[1, 2])
    v = dn.valid
    u = (dn.boxes[..., :3] - dn.target[..., :3]) / (dn.target[..., 3:6].exp() / 2)     # (w, l, h) / 2 per axis
    assert bool((u[v].abs() <= 1).all()) and float(u[v].abs().max()) > 0.1
    background = dn.labels == C
    assert torch.equal(background[v], u[v].norm(dim=-1) > 0.75)
    gt_label = torch.tensor([[1, 3] * 3, [2, C] * 3][:b])            # labels[0, [1, 3]], labels[1, 2], padding
    assert torch.equal(dn.labels[v & ~background], gt_label[v & ~background])
    torch.testing.assert_close(dn.boxes[v][:, 3:8], dn.target[v][:, 3:8])            # size and yaw untouched
    assert float(dn.boxes[0, 1, 8]) == 0.0 and float(dn.boxes[0, 0, 8]) == 1.0         # NaN velocity -> 0
    assert torch.equal(dn.positive, v & ~background)
    # scores: s in [0, 1) at the GT class, 0 elsewhere; padding all zero
    s = dn.scores[v]
    assert torch.equal((s > 0).sum(-1) <= 1, torch.ones(len(s), dtype=torch.bool))
    assert torch.equal(s.argmax(-1)[s.amax(-1) > 0], gt_label[v][s.amax(-1) > 0])
    assert float(dn.scores[~v].abs().sum()) == 0.0 and float(dn.boxes[~v].abs().sum()) == 0.0


def test_seeded_copies_repeat_and_no_gt_gives_none() -> None:
    labels, code, mask = gt()
    cfg = DenoisingConfig(det_groups=2)
    a = make_denoising(labels, code, mask, C, cfg, torch.Generator().manual_seed(5))
    b = make_denoising(labels, code, mask, C, cfg, torch.Generator().manual_seed(5))
    assert a is not None and b is not None and torch.equal(a.boxes, b.boxes) and torch.equal(a.labels, b.labels)
    assert make_denoising(labels, code, torch.zeros_like(mask), C, cfg) is None
    assert make_denoising(labels, code, mask, C, DenoisingConfig(det_groups=0)) is None


def test_zero_noise_copies_sit_on_their_gt() -> None:
    labels, code, mask = gt()
    dn = make_denoising(labels, code, mask, C, DenoisingConfig(det_groups=2, noise=0.0))
    assert dn is not None
    torch.testing.assert_close(dn.boxes[dn.valid][:, :3], dn.target[dn.valid][:, :3])


def test_attention_mask_by_hand() -> None:
    # 2 groups of 2 denoising queries, then 2 matching queries; True = blocked
    x, o = True, False
    want = torch.tensor([
        [o, o, x, x, o, o],
        [o, o, x, x, o, o],
        [x, x, o, o, o, o],
        [x, x, o, o, o, o],
        [x, x, x, x, o, o],
        [x, x, x, x, o, o]])
    assert torch.equal(denoising_attention_mask(2, 2, 2), want)
    assert torch.equal(denoising_attention_mask(1, 3, 0), torch.zeros(3, 3, dtype=torch.bool))


@pytest.mark.parametrize(("field", "value", "match"), [
    ("det_groups", -1, "det_groups"), ("det_groups", 1.5, "det_groups"), ("max_queries", 0, "max_queries"),
    ("split", 0.0, "split"), ("noise", -1.0, "noise"), ("weight", math.nan, "weight")])
def test_config_checks(field: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        DenoisingConfig(**{field: value})


def test_forecast_targets_are_the_gt_displacements_with_bounded_noise() -> None:
    labels, code, mask = gt()
    t_f = 3
    future = code[..., None, :2] + torch.arange(1, t_f + 1, dtype=torch.float64)[:, None] * torch.tensor([1.0, -2.0],
                                                                                                      dtype=torch.float64)
    future_valid = torch.ones(2, 4, t_f, dtype=torch.bool)
    future_valid[0, 3, 2] = False
    cfg = DenoisingConfig(det_groups=2, forecast_noise_m=0.5)
    dn = make_denoising(labels, code, mask, C, cfg, torch.Generator().manual_seed(2), future, future_valid)
    assert dn is not None and dn.future is not None and dn.future_valid is not None and dn.traj_noise is not None
    step = torch.tensor([[1.0, -2.0], [2.0, -4.0], [3.0, -6.0]], dtype=torch.float64)
    torch.testing.assert_close(dn.future[0, 0], step)                                   # GT slot 1
    torch.testing.assert_close(dn.future[0, 1, :2], step[:2])                           # GT slot 3, step 3 invalid
    assert dn.future_valid[0, 1].tolist() == [True, True, False] and float(dn.future[0, 1, 2].abs().sum()) == 0
    assert not dn.future_valid[1, 1].any()                                              # padding
    assert float(dn.traj_noise.abs().max()) <= 0.5 and float(dn.traj_noise.abs().max()) > 0.1
    torch.testing.assert_close(dn.future[:, 2:], dn.future[:, :2])                      # every group the same GT
    assert torch.equal(dn.forecast_rows, dn.positive & dn.future_valid.any(-1))
    # the box draws come first: the same seed gives the same boxes with or without futures
    plain = make_denoising(labels, code, mask, C, cfg, torch.Generator().manual_seed(2))
    assert plain is not None and plain.future is None and torch.equal(plain.boxes, dn.boxes)
    off = make_denoising(labels, code, mask, C, DenoisingConfig(det_groups=2, forecast=False), None, future,
                         future_valid)
    assert off is not None and off.future is None and not off.forecast_rows.any()
