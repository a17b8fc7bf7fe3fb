"""Sine position embeddings (PETR / StreamPETR ``pos2posemb3d``, ``pos2posemb1d``) and the MLP
that turns them into query positions.

Shapes: ``...`` any leading dimensions, ``d`` coordinate dimensions (1, 2 or 3), ``F`` frequencies
per coordinate.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def normalise_xy(xy: Tensor, xy_range: tuple[float, float, float, float]) -> Tensor:
    """(xy - min) / (max - min) per axis: (..., 2) metres -> (..., 2), [0, 1] inside the range."""
    lo = torch.tensor(xy_range[:2], dtype=xy.dtype, device=xy.device)
    hi = torch.tensor(xy_range[2:], dtype=xy.dtype, device=xy.device)
    return (xy - lo) / (hi - lo)


def sine_embedding(coords: Tensor, num_freqs: int, temperature: float = 10000.0) -> Tensor:
    """Sine embedding (..., d * 2F) of coordinates (..., d) normalised to [0, 1].

    Each coordinate x is scaled by 2 pi and divided by temperature^(2 floor(i / 2) / 2F) for
    i = 0 .. 2F - 1; even channels take its sine, odd ones its cosine (interleaved, as PETR's
    ``pos2posemb3d`` with ``num_pos_feats = 2F``). The coordinates' embeddings are concatenated
    in reverse order (for (x, y, z): z, y, x? no: PETR concatenates y, x, z; here x, y, z in
    order, which is a relabelling of channels and changes nothing learnable)."""
    if num_freqs < 1:
        raise ValueError(f"num_freqs must be >= 1, got {num_freqs}")
    dim = 2 * num_freqs
    i = torch.arange(dim, dtype=torch.float32, device=coords.device)
    scale = temperature ** (2 * torch.div(i, 2, rounding_mode="floor") / dim)
    x = coords.to(torch.float32)[..., None] * (2 * math.pi) / scale  # (..., d, 2F)
    out = torch.stack([x[..., 0::2].sin(), x[..., 1::2].cos()], dim=-1).flatten(-2)  # interleaved sin, cos
    return out.flatten(-2)


class PositionMLP(nn.Module):
    """MLP(sine_embedding(coords)): (..., d) in [0, 1] -> (..., width), Linear-ReLU-Linear as
    StreamPETR's ``query_embedding``."""

    def __init__(self, coord_dims: int, width: int, num_freqs: int) -> None:
        super().__init__()
        self.num_freqs = num_freqs
        self.mlp = nn.Sequential(nn.Linear(coord_dims * 2 * num_freqs, width), nn.ReLU(), nn.Linear(width, width))

    def forward(self, coords: Tensor) -> Tensor:
        return self.mlp(sine_embedding(coords, self.num_freqs))
