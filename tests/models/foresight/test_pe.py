"""Sine position embeddings: hand-worked values, shapes for several leading dimensions."""

from __future__ import annotations

import math

import pytest
import torch

from fsbench.models.foresight.pe import PositionMLP, sine_embedding


def test_sine_embedding_values() -> None:
    # F = 2: channel scales 1, 1, 100, 100 (temperature 10000, dim 4); x = 0.25 -> angle pi/2 / scale
    out = sine_embedding(torch.tensor([[0.25]]), num_freqs=2)
    a = 2 * math.pi * 0.25
    expected = torch.tensor([[math.sin(a), math.cos(a), math.sin(a / 100), math.cos(a / 100)]])
    torch.testing.assert_close(out, expected)


@pytest.mark.parametrize("lead", [(1,), (2, 3), (4, 5, 6)])
def test_shapes(lead: tuple[int, ...]) -> None:
    coords = torch.rand(*lead, 3)
    assert sine_embedding(coords, 8).shape == (*lead, 48)
    torch.manual_seed(0)
    assert PositionMLP(3, 16, 8)(coords).shape == (*lead, 16)
    # the embedding of each coordinate sits in its own block: changing z leaves the x and y blocks alone
    moved = coords.clone()
    moved[..., 2] += 0.1
    torch.testing.assert_close(sine_embedding(moved, 8)[..., :32], sine_embedding(coords, 8)[..., :32])


def test_bad_freqs() -> None:
    with pytest.raises(ValueError, match="num_freqs"):
        sine_embedding(torch.zeros(1, 2), 0)
