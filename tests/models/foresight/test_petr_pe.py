"""PETR's position embedding pieces against hand-worked values."""

from __future__ import annotations

import math

import pytest
import torch

from fsbench.models.foresight.petr_pe import (
    PositionEmbedding3D,
    cell_centres,
    frustum_points,
    inverse_sigmoid,
    lid_depths,
    out_of_range_mask,
)


def test_lid_bins_by_hand() -> None:
    # D_d 4, 1 .. 61.2 m: bin 60.2 / (4 * 5) = 3.01 m, d_i = 1 + 3.01 i (i + 1)
    assert lid_depths(4, 1.0, 61.2).tolist() == pytest.approx([1.0, 7.02, 19.06, 37.12], abs=1e-12)
    d = lid_depths(64, 1.0, 61.2)
    assert d[0].item() == 1.0 and d[-1].item() == pytest.approx(1.0 + 60.2 * 63 / 65, abs=1e-12)
    gaps = d.diff()
    assert torch.allclose(gaps.diff(), torch.full((62,), 2 * 60.2 / (64 * 65), dtype=torch.float64))


def test_cell_centres_are_stride_times_half_integers() -> None:
    c = cell_centres(2, 3, 16)
    assert c.shape == (2, 3, 2)
    assert c[0, 0].tolist() == [8.0, 8.0] and c[1, 2].tolist() == [40.0, 24.0]


def test_frustum_of_an_identity_camera() -> None:
    # img2frame = K^-1 padded: the point of pixel (u, v) at depth d is d K^-1 (u, v, 1)
    k = torch.tensor([[100.0, 0.0, 50.0, 0.0], [0.0, 200.0, 20.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
                     dtype=torch.float64)
    pts = frustum_points(torch.linalg.inv(k), cell_centres(1, 1, 16), torch.tensor([2.0, 10.0], dtype=torch.float64))
    assert pts.shape == (1, 1, 2, 3)
    assert pts[0, 0, 0].tolist() == pytest.approx([2 * (8 - 50) / 100, 2 * (8 - 20) / 200, 2.0], abs=1e-14)
    assert pts[0, 0, 1].tolist() == pytest.approx([10 * (8 - 50) / 100, 10 * (8 - 20) / 200, 10.0], abs=1e-14)


def test_the_position_range_mask_by_hand() -> None:
    # D_d 4: a cell is masked when more than 2 of its 4 x 3 coordinates lie outside [0, 1]
    inside = [0.5, 0.5, 0.5]
    cells = torch.tensor([
        [inside, inside, inside, inside],                      # 0 out
        [[0.0, 1.0, 0.5], inside, inside, [1.5, -0.1, 0.5]],   # the bounds are inside; 2 out
        [[1.5, 1.5, 1.5], inside, inside, inside],             # one point out on 3 axes: 3 out
        [[1.2, 0.5, 0.5], [0.5, -0.2, 0.5], [0.5, 0.5, 2.0], inside],  # three points out once: 3 out
    ])
    assert out_of_range_mask(cells).tolist() == [False, False, True, True]


def test_inverse_sigmoid_clamps_like_petr() -> None:
    x = torch.tensor([-1.0, 0.0, 0.25, 0.5, 1.0, 2.0])
    out = inverse_sigmoid(x)
    big = math.log(1 / 1e-5)
    assert out.tolist() == pytest.approx([-big, -big, math.log(1 / 3), 0.0, big, big], rel=1e-5)


def test_embedding_shapes_and_gate() -> None:
    torch.manual_seed(0)
    pe = PositionEmbedding3D(depth_bins=5, width=8, featurized=True)
    assert pe.mlp[0].in_features == 15 and pe.mlp[0].out_features == 32 and pe.mlp[2].out_features == 8
    unit = torch.rand(2, 3, 5, 3)
    feat = torch.randn(2, 3, 8)
    out = pe(unit, feat)
    assert out.shape == (2, 3, 8)
    gate = torch.sigmoid(pe.gate(feat))
    assert torch.allclose(out, pe.mlp(inverse_sigmoid(unit).flatten(-2)) * gate)
    with pytest.raises(ValueError, match="features are required"):
        pe(unit)
