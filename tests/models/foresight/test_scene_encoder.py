"""Perception-token scene encoder: shapes, padding, normalisation, input checks."""

from __future__ import annotations

import pytest
import torch

from fsbench.errors import DataError
from fsbench.models.foresight.scene_encoder import (
    PerceptionFrame,
    PerceptionTokenEncoder,
    SceneEncoder,
    denormalise_points,
    normalise_points,
)

RANGE = (-40.0, -40.0, -3.0, 40.0, 40.0, 3.0)
C = 3


def frame(b: int, p: int, seed: int = 0) -> PerceptionFrame:
    g = torch.Generator().manual_seed(seed)
    boxes = torch.randn(b, p, 10, generator=g) * 5
    scores = torch.rand(b, p, C, generator=g)
    valid = torch.rand(b, p, generator=g) > 0.3
    valid[:, 0] = True
    valid[:, -1] = False
    return PerceptionFrame(boxes, scores, valid)


def test_normalise_hand_values() -> None:
    pts = torch.tensor([[-40.0, 0.0, 3.0], [20.0, -20.0, -1.5]])
    unit = normalise_points(pts, RANGE)
    torch.testing.assert_close(unit, torch.tensor([[0.0, 0.5, 1.0], [0.75, 0.25, 0.25]]))
    torch.testing.assert_close(denormalise_points(unit, RANGE), pts)


@pytest.mark.parametrize("b", [1, 3])
def test_shapes_and_protocol(b: int) -> None:
    torch.manual_seed(0)
    enc = PerceptionTokenEncoder(16, C, RANGE, 4)
    assert isinstance(enc, SceneEncoder)
    f = frame(b, 7)
    out = enc(f)
    assert out.tokens.shape == (b, 7, 16) and out.positions.shape == (b, 7, 3) and out.valid.shape == (b, 7)
    assert torch.equal(out.valid, f.valid)
    torch.testing.assert_close(out.positions[f.valid], f.boxes[..., :3][f.valid])
    assert torch.all(out.tokens[~f.valid] == 0) and torch.all(out.positions[~f.valid] == 0)


def test_padded_token_changes_nothing() -> None:
    torch.manual_seed(0)
    enc = PerceptionTokenEncoder(16, C, RANGE, 4)
    f = frame(2, 6)
    boxes, scores = f.boxes.clone(), f.scores.clone()
    boxes[~f.valid] = float("nan")
    scores[~f.valid] = 7.0
    a, b = enc(f), enc(PerceptionFrame(boxes, scores, f.valid))
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.positions, b.positions)
    # ... while changing a valid token changes its own token only (tokens are per box)
    boxes = f.boxes.clone()
    boxes[0, 0, 0] += 1.0
    c = enc(PerceptionFrame(boxes, f.scores, f.valid))
    assert not torch.allclose(c.tokens[0, 0], a.tokens[0, 0])
    torch.testing.assert_close(c.tokens[:, 1:], a.tokens[:, 1:])


def test_bad_inputs() -> None:
    enc = PerceptionTokenEncoder(8, C, RANGE, 2)
    f = frame(1, 4)
    with pytest.raises(DataError, match="perception boxes"):
        enc(PerceptionFrame(f.boxes[..., :9], f.scores, f.valid))
    with pytest.raises(DataError, match="perception scores"):
        enc(PerceptionFrame(f.boxes, f.scores[..., :2], f.valid))
    with pytest.raises(DataError, match="perception valid"):
        enc(PerceptionFrame(f.boxes, f.scores, f.valid.float()))
    boxes = f.boxes.clone()
    boxes[0, 0, 8] = float("nan")
    with pytest.raises(DataError, match="non-finite"):
        enc(PerceptionFrame(boxes, f.scores, f.valid))
