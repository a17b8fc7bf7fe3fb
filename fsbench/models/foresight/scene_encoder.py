"""Scene tokens of one frame (docs/foresight.md parts A.1, H): the ``SceneEncoder`` interface
and the default ``PerceptionTokenEncoder`` over the boxes of an upstream per-frame detector.

Shapes: B batch, P tokens (boxes, padded per frame), D width, C classes. The padding mask is
``valid`` (B, P) bool, True for a real token (as ``TemporalTokens.valid``); padded tokens are zeros
and are never attended to.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor, nn

from fsbench.errors import DataError
from fsbench.models.foresight.config import BOX_CODE_SIZE
from fsbench.models.foresight.pe import PositionMLP


def normalise_points(points: Tensor, pc_range: tuple[float, ...]) -> Tensor:
    """x_bar = (p - lo) / (hi - lo) (..., 3) of points (..., 3) in metres, range (x0, y0, z0, x1, y1, z1);
    not clamped (points outside the range map outside [0, 1])."""
    lo = torch.tensor(pc_range[:3], dtype=points.dtype, device=points.device)
    hi = torch.tensor(pc_range[3:], dtype=points.dtype, device=points.device)
    return (points - lo) / (hi - lo)


def denormalise_points(unit: Tensor, pc_range: tuple[float, ...]) -> Tensor:
    """p = lo + x_bar (hi - lo) (..., 3) in metres of normalised points (..., 3); inverse of
    ``normalise_points``."""
    lo = torch.tensor(pc_range[:3], dtype=unit.dtype, device=unit.device)
    hi = torch.tensor(pc_range[3:], dtype=unit.dtype, device=unit.device)
    return lo + unit * (hi - lo)


@dataclasses.dataclass(frozen=True)
class SceneTokens:
    """What a scene encoder gives the decoder: tokens (B, P, D) with their position embedding already
    added (keys and values of the scene cross-attention), positions (B, P, 3) metres in the current ego
    frame, valid (B, P) bool (False: padding; padded tokens and positions are 0). ``query_init: tokens``
    also reads boxes (B, P, 10) the tokens' box codes and scores (B, P, C) their class scores (a perception
    token's box and detector scores; None for an encoder whose tokens are no boxes)."""

    tokens: Tensor
    positions: Tensor
    valid: Tensor
    boxes: Tensor | None = None
    scores: Tensor | None = None


@runtime_checkable
class SceneEncoder(Protocol):
    """Frame -> ``SceneTokens`` of width ``width``. ``PerceptionTokenEncoder`` reads upstream boxes
    (``PerceptionFrame``); an image encoder would read camera images and build PETR 3-D position-aware
    features (StreamPETR ``position_embeding``, docs/foresight.md A.1), none is shipped."""

    width: int

    def __call__(self, frame: Any) -> SceneTokens: ...


@dataclasses.dataclass(frozen=True)
class PerceptionFrame:
    """Upstream detections of one frame, padded: boxes (B, P, 10) in the box code of ``targets.encode_boxes``
    (x, y, z m, log w, log l, log h, sin yaw, cos yaw, vx, vy m/s, current ego frame), scores (B, P, C)
    class scores in [0, 1], valid (B, P) bool. Values of padded rows are ignored (may be NaN)."""

    boxes: Tensor
    scores: Tensor
    valid: Tensor

    def check(self, classes: int) -> None:
        """Raise ``DataError`` on inconsistent shapes or non-finite values in valid rows."""
        b, s, v = self.boxes, self.scores, self.valid
        if b.ndim != 3 or b.shape[-1] != BOX_CODE_SIZE:
            raise DataError(f"perception boxes: expected (B, P, {BOX_CODE_SIZE}), got {tuple(b.shape)}")
        if s.shape != b.shape[:2] + (classes,):
            raise DataError(f"perception scores: expected {tuple(b.shape[:2]) + (classes,)}, got {tuple(s.shape)}")
        if v.shape != b.shape[:2] or v.dtype != torch.bool:
            raise DataError(f"perception valid: expected bool {tuple(b.shape[:2])}, got {v.dtype} {tuple(v.shape)}")
        finite = torch.isfinite(b).all(-1) & torch.isfinite(s).all(-1)
        if bool((v & ~finite).any()):
            raise DataError("perception boxes/scores: a valid token has a non-finite value (NaN velocity? "
                            "fill it with 0 or mark the token invalid)")


class PerceptionTokenEncoder(nn.Module):
    """Perception tokens (docs/foresight.md A.1): F_P = MLP_tok([b', s]) + PositionMLP(x_bar) (B, P, D).

    b' is the box code with its centre normalised to the range (x_bar = (x - lo) / (hi - lo); the
    other 7 values as coded), s the class scores; MLP_tok = Linear(10 + C, D)-ReLU-Linear(D, D);
    PositionMLP = Linear(6F, D)-ReLU-Linear(D, D) over the sine embedding of x_bar (``pe.py``).
    Padded tokens come out as zeros with position 0.
    """

    def __init__(self, width: int, classes: int, pc_range: tuple[float, ...], pe_freqs: int) -> None:
        super().__init__()
        self.width, self.classes, self.pc_range = width, classes, tuple(pc_range)
        self.token_mlp = nn.Sequential(nn.Linear(BOX_CODE_SIZE + classes, width), nn.ReLU(), nn.Linear(width, width))
        self.position_mlp = PositionMLP(3, width, pe_freqs)

    def forward(self, frame: PerceptionFrame) -> SceneTokens:
        """``PerceptionFrame`` (B, P, 10), (B, P, C), (B, P) -> ``SceneTokens`` (B, P, D), (B, P, 3), (B, P)."""
        frame.check(self.classes)
        keep = frame.valid[..., None]
        boxes = torch.where(keep, frame.boxes, torch.zeros_like(frame.boxes))
        scores = torch.where(keep, frame.scores, torch.zeros_like(frame.scores))
        unit = normalise_points(boxes[..., :3], self.pc_range)
        tokens = self.token_mlp(torch.cat([unit, boxes[..., 3:], scores], -1)) + self.position_mlp(unit)
        tokens = torch.where(keep, tokens, torch.zeros_like(tokens))
        return SceneTokens(tokens=tokens, positions=boxes[..., :3], valid=frame.valid, boxes=boxes, scores=scores)
