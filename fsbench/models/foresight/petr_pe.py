"""PETR's 3-D position embedding (Liu et al., ECCV 2022, "PETR"; StreamPETR's
``position_embeding``): every cell of a camera's stride-s feature map becomes the D_d points of
its camera frustum, lifted into the ego frame, normalised by a position range and embedded by an
MLP into the features' width.

Shapes: ``...`` leading dimensions (B batch, N cameras), h x w feature cells, D_d depth bins,
D width. Pixels follow :mod:`fsbench.cameras.geometry`: the pixel in column i covers [i, i + 1),
so the cell (r, c) of stride s is centred at pixel (u, v) = (s (c + 1/2), s (r + 1/2)), as
StreamPETR's ``locations`` (``arange(0, w s, s) + s // 2`` for an even stride).

The geometry (``frustum_points``) runs in float64: it costs h w D_d points per camera, and the
lifted points then project back to their pixels to far below 1e-4 px.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def lid_depths(bins: int, depth_min_m: float, depth_max_m: float, dtype: torch.dtype = torch.float64,
               device: torch.device | None = None) -> Tensor:
    """Linear-increasing depth bins (bins,) in metres (PETR's ``LID``):
    d_i = d_min + (d_max - d_min) / (D_d (1 + D_d)) * i (i + 1), i = 0 .. D_d - 1;
    the gaps d_{i+1} - d_i = 2 (i + 1) (d_max - d_min) / (D_d (1 + D_d)) grow linearly, and the
    last bin stops short of d_max (d_{D_d-1} = d_min + (d_max - d_min) (D_d - 1) / (D_d + 1))."""
    i = torch.arange(bins, dtype=dtype, device=device)
    return depth_min_m + (depth_max_m - depth_min_m) / (bins * (1 + bins)) * i * (i + 1)


def cell_centres(height: int, width: int, stride_px: float, dtype: torch.dtype = torch.float64,
                 device: torch.device | None = None) -> Tensor:
    """Pixel centres (h, w, 2) as (u, v) of the cells of an h x w feature map of stride
    ``stride_px``: u = s (c + 1/2), v = s (r + 1/2)."""
    v = (torch.arange(height, dtype=dtype, device=device) + 0.5) * stride_px
    u = (torch.arange(width, dtype=dtype, device=device) + 0.5) * stride_px
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], -1)


def frustum_points(img2frame: Tensor, centres: Tensor, depths: Tensor) -> Tensor:
    """Points (..., h, w, D_d, 3) of a frame: p = (img2frame @ (u d, v d, d, 1))[:3] for every
    cell centre (u, v) of ``centres`` (h, w, 2) and depth d of ``depths`` (D_d,);
    ``img2frame`` (..., 4, 4) is the inverse of a frame -> image matrix (``lidar2img``, or
    ``ego2img`` for points in the ego frame) whose last row is (0, 0, 0, 1).

    Computed as p = o + d r with the ray r = M[:3, :3] (u, v, 1) and origin o = M[:3, 3]: the same
    product, h w times cheaper than one 4 x 4 product per point."""
    m = img2frame.to(centres.dtype)
    pix = torch.cat([centres, torch.ones_like(centres[..., :1])], -1)  # (h, w, 3)
    ray = torch.einsum("...ij,hwj->...hwi", m[..., :3, :3], pix)  # (..., h, w, 3)
    origin = m[..., None, None, None, :3, 3]  # (..., 1, 1, 1, 3)
    return origin + depths.to(centres.dtype)[:, None] * ray[..., None, :]


def out_of_range_mask(unit: Tensor) -> Tensor:
    """Cells to mask (...) bool of normalised frustum points ``unit`` (..., D_d, 3): PETR's
    ``coords_mask``, True where the number of coordinates outside [0, 1], counted over the
    D_d points and their 3 axes, exceeds D_d / 2 (a point outside on two axes counts twice)."""
    outside = (unit > 1.0) | (unit < 0.0)
    return outside.flatten(-2).sum(-1) > unit.shape[-2] * 0.5


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    """log(x / (1 - x)) of x clamped to [0, 1], each side kept >= eps (PETR's ``inverse_sigmoid``)."""
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))


class PositionEmbedding3D(nn.Module):
    """PE = MLP(inverse_sigmoid(x_bar)) (..., D) of normalised frustum points x_bar (..., D_d, 3)
    (flattened to 3 D_d values, depth-major as PETR's ``permute(..., D, 3, ...)``);
    MLP = Linear(3 D_d, 4 D)-ReLU-Linear(4 D, D) (StreamPETR's ``position_encoder``).

    With ``featurized`` the embedding is gated by the features f (..., D) (StreamPETR's
    ``featurized_pe``, a squeeze-and-excitation layer): PE * sigmoid(Linear(ReLU(Linear(f))))."""

    def __init__(self, depth_bins: int, width: int, featurized: bool) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(3 * depth_bins, 4 * width), nn.ReLU(), nn.Linear(4 * width, width))
        self.gate = (nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width))
                     if featurized else None)

    def forward(self, unit: Tensor, features: Tensor | None = None) -> Tensor:
        """x_bar (..., D_d, 3), features (..., D) (used with ``featurized``) -> PE (..., D)."""
        w = self.mlp[0].weight
        pe = self.mlp(inverse_sigmoid(unit).flatten(-2).to(w.dtype))
        if self.gate is not None:
            if features is None:
                raise ValueError("featurized position embedding: features are required")
            pe = pe * torch.sigmoid(self.gate(features))
        return pe


__all__ = ["PositionEmbedding3D", "cell_centres", "frustum_points", "inverse_sigmoid", "lid_depths",
           "out_of_range_mask"]
