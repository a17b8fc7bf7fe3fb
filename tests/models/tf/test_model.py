"""The GRU history encoder (masking: padding changes nothing) and the TrackingForecaster's shapes and
untrained anchors."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from fsbench.models.foresight.config import ForecastDecoderConfig
from fsbench.models.tf.config import TFConfig
from fsbench.models.tf.model import HistoryEncoder, TFInputs, TrackingForecaster

T_H, D, HID = 4, 8, 6


def _history(rng: torch.Generator, b: int, a: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    offsets = torch.randn(b, a, T_H, 2, generator=rng) * 5
    time_s = -torch.rand(b, a, T_H, generator=rng)
    counts = torch.randint(1, T_H + 1, (b, a), generator=rng)          # 1 .. T_H valid, right-aligned
    valid = torch.arange(T_H)[None, None] >= (T_H - counts)[..., None]
    cls = torch.randint(0, 10, (b, a), generator=rng)
    return offsets, time_s, valid, cls


@pytest.mark.parametrize("b, a", [(1, 1), (2, 5), (3, 7)])
def test_padding_changes_nothing(b: int, a: int) -> None:
    rng = torch.Generator().manual_seed(b * 10 + a)
    torch.manual_seed(0)
    enc = HistoryEncoder(D, HID, 10.0)
    offsets, time_s, valid, cls = _history(rng, b, a)
    ref = enc(offsets, time_s, valid, cls)
    noise = ~valid
    garbage_off = torch.where(noise[..., None], torch.randn(b, a, T_H, 2, generator=rng) * 1e3, offsets)
    garbage_t = torch.where(noise, torch.randn(b, a, T_H, generator=rng) * 1e3, time_s)
    torch.testing.assert_close(enc(garbage_off, garbage_t, valid, cls), ref, rtol=0, atol=0)
    # a batch of one agent at a time gives the same features (no leak between agents or rows)
    for i in range(b):
        for j in range(a):
            one = enc(offsets[i:i + 1, j:j + 1], time_s[i:i + 1, j:j + 1], valid[i:i + 1, j:j + 1], cls[i:i + 1, j:j + 1])
            torch.testing.assert_close(one[0, 0], ref[i, j], rtol=1e-5, atol=1e-6)


def test_equals_a_gru_over_the_valid_steps_only() -> None:
    rng = torch.Generator().manual_seed(3)
    torch.manual_seed(1)
    enc = HistoryEncoder(D, HID, 10.0)
    gru = nn.GRU(4, HID, batch_first=True)
    gru.weight_ih_l0.data, gru.weight_hh_l0.data = enc.cell.weight_ih.data, enc.cell.weight_hh.data
    gru.bias_ih_l0.data, gru.bias_hh_l0.data = enc.cell.bias_ih.data, enc.cell.bias_hh.data
    offsets, time_s, valid, cls = _history(rng, 2, 4)
    out = enc(offsets, time_s, valid, cls)
    for i in range(2):
        for j in range(4):
            v = valid[i, j]
            x = torch.cat([offsets[i, j][v] / 10.0, time_s[i, j][v][:, None], torch.ones(int(v.sum()), 1)], -1)
            _, h = gru(x[None])
            want = enc.out(h[0, 0]) + enc.cls_embed.weight[cls[i, j]]
            torch.testing.assert_close(out[i, j], want, rtol=1e-5, atol=1e-6)


def test_current_position_only_gets_a_feature() -> None:
    torch.manual_seed(2)
    enc = HistoryEncoder(D, HID, 10.0)
    valid = torch.tensor([[[False, False, False, True]]])
    out = enc(torch.zeros(1, 1, T_H, 2), torch.zeros(1, 1, T_H), valid, torch.tensor([[0]]))
    x = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
    want = enc.out(enc.cell(x, torch.zeros(1, HID)))[0] + enc.cls_embed.weight[0]
    torch.testing.assert_close(out[0, 0], want)
    assert not torch.allclose(out[0, 0], enc.out.bias + enc.cls_embed.weight[0])  # the step ran


def tiny(frame: str = "agent") -> TFConfig:
    f = ForecastDecoderConfig(width=16, heads=2, ffn=32, dropout=0.0, attn_dropout=0.0, layers=2, modes=2,
                              kmeans_modes=2, future_steps=3, query_layout="per_mode", temporal_anchor=False,
                              det_width=8, waypoint_pe_freqs=4, mode_pe_freqs=2)
    return TFConfig(history_frames=T_H, width=8, gru_hidden=HID, forecast=f, frame=frame)


@pytest.mark.parametrize("frame", ["agent", "ego"])
@pytest.mark.parametrize("b, a", [(1, 1), (2, 3), (4, 2)])
def test_untrained_model_returns_its_rotated_anchors(b: int, a: int, frame: str) -> None:
    table = torch.zeros(10, 2, 3, 2)
    table[:, 0] = torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])      # straight ahead
    table[:, 1] = torch.tensor([[0.0, 1.0], [0.0, 2.0], [0.0, 3.0]])      # to the left
    torch.manual_seed(0)
    model = TrackingForecaster(tiny(frame), table).eval()
    rng = torch.Generator().manual_seed(b + a)
    offsets, time_s, valid, cls = _history(rng, b, a)
    centre = torch.randn(b, a, 2, generator=rng) * 10
    yaw = torch.full((b, a), math.pi / 2)                                   # heading +y
    agent_valid = torch.ones(b, a, dtype=torch.bool)
    agent_valid[0, -1] = a == 1 or False
    out = model(TFInputs(offsets, time_s, valid, cls, centre, yaw, agent_valid))
    assert out.waypoints.shape == (b, 2, a, 2, 3, 2) and out.logits.shape == (b, 2, a, 2)
    ahead = centre[..., None, :] + torch.tensor([[0.0, 1.0], [0.0, 2.0], [0.0, 3.0]])
    left = centre[..., None, :] + torch.tensor([[-1.0, 0.0], [-2.0, 0.0], [-3.0, 0.0]])
    torch.testing.assert_close(out.waypoints[:, -1, :, 0], ahead, atol=1e-5, rtol=0)
    torch.testing.assert_close(out.waypoints[:, -1, :, 1], left, atol=1e-5, rtol=0)
    assert torch.isfinite(out.logits).all()


def test_anchor_table_shape_is_checked() -> None:
    from fsbench.errors import DataError

    with pytest.raises(DataError, match=r"expected a table \(10, 2, 3, 2\)"):
        TrackingForecaster(tiny(), torch.zeros(10, 5, 3, 2))


def _trained_like(frame: str) -> TrackingForecaster:
    """A tiny TF whose waypoint heads do not start at zero (so the outputs move off the anchors)."""
    torch.manual_seed(1)
    model = TrackingForecaster(tiny(frame), torch.randn(10, 2, 3, 2, generator=torch.Generator().manual_seed(2)))
    for head in model.decoder.waypoint_heads:
        last = [m for m in head.modules() if isinstance(m, nn.Linear)][-1]
        nn.init.normal_(last.weight, std=0.5)
    return model.eval()


def _scene(seed: int, b: int = 2, a: int = 3) -> TFInputs:
    rng = torch.Generator().manual_seed(seed)
    offsets, time_s, valid, cls = _history(rng, b, a)
    return TFInputs(offsets, time_s, valid, cls, torch.randn(b, a, 2, generator=rng) * 10,
                    (torch.rand(b, a, generator=rng) - 0.5) * 2 * math.pi, torch.ones(b, a, dtype=torch.bool))


def _moved(x: TFInputs, theta: float, shift: tuple[float, float]) -> TFInputs:
    c, s = math.cos(theta), math.sin(theta)
    rot = torch.tensor([[c, -s], [s, c]])
    return TFInputs(x.offsets @ rot.T, x.time_s, x.valid, x.cls, x.centre @ rot.T + torch.tensor(shift),
                    x.yaw + theta, x.agent_valid)


def test_agent_frame_is_equivariant_to_moving_the_scene() -> None:
    """frame agent: rotating the scene by theta and shifting it moves every waypoint the same way and keeps the
    mode logits (the ego frame does not promise this: its decoder sees ego-frame positions)."""
    model, x = _trained_like("agent"), _scene(3)
    theta, shift = 0.7, (5.0, -2.0)
    with torch.no_grad():
        out, moved = model(x), model(_moved(x, theta, shift))
    c, s = math.cos(theta), math.sin(theta)
    want = out.waypoints @ torch.tensor([[c, -s], [s, c]]).T + torch.tensor(shift)
    assert (out.waypoints[:, -1] - out.anchors).abs().max() > 0.1  # the heads do move the waypoints
    torch.testing.assert_close(moved.waypoints, want, atol=1e-4, rtol=0)
    torch.testing.assert_close(moved.logits, out.logits, atol=1e-5, rtol=0)


def test_agent_frame_decodes_each_agent_alone() -> None:
    model, x = _trained_like("agent"), _scene(4)
    other = TFInputs(x.offsets.clone(), x.time_s, x.valid, x.cls.clone(), x.centre.clone(), x.yaw.clone(),
                     x.agent_valid)
    other.offsets[:, 1:] += 3.0
    other.centre[:, 1:] -= 7.0
    other.cls[:, 1:] = (other.cls[:, 1:] + 1) % 10
    with torch.no_grad():
        a, b = model(x), model(other)
    torch.testing.assert_close(a.waypoints[:, :, 0], b.waypoints[:, :, 0], atol=1e-5, rtol=0)
    torch.testing.assert_close(a.logits[:, :, 0], b.logits[:, :, 0], atol=1e-5, rtol=0)
    assert (a.waypoints[:, :, 1] - b.waypoints[:, :, 1]).abs().max() > 1.0


def test_frame_must_be_known() -> None:
    from fsbench.errors import ConfigError

    with pytest.raises(ConfigError, match="frame must be one of agent, ego"):
        tiny("world")
