"""The forecast decoder and its anchors: hand-worked rotation and temporal anchor, shapes for both
query layouts, key padding, every layer's outputs, gradients through forecast_loss, seeded init."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fsbench.errors import ConfigError, DataError
from fsbench.models.foresight.anchors import (
    class_anchor_table,
    class_group_index,
    constant_velocity,
    forecast_anchors,
    kmeans_anchors,
    shifted_forecast,
    source_forecasts,
    temporal_anchor_mode,
)
from fsbench.models.foresight.config import ForecastDecoderConfig, LossConfig
from fsbench.models.foresight.forecast_decoder import ForecastDecoder, masked_attention
from fsbench.models.foresight.losses import forecast_loss
from fsbench.models.foresight.memory import TemporalTokens
from fsbench.nuscenes.categories import DETECTION_CLASSES

T_F = 4


def tiny(layout: str, **kw: object) -> ForecastDecoderConfig:
    values: dict[str, object] = {"width": 16, "heads": 2, "ffn": 32, "dropout": 0.0, "attn_dropout": 0.0, "layers": 2,
                                 "modes": 3,
                                 "kmeans_modes": 2, "future_steps": T_F, "det_width": 16, "query_layout": layout,
                                 "waypoint_pe_freqs": 4, "mode_pe_freqs": 2, "xy_range": (-20.0, -20.0, 20.0, 20.0)}
    values.update(kw)
    return ForecastDecoderConfig(**values)  # type: ignore[arg-type]


def tokens(b: int, n: int, d: int, gen: torch.Generator, valid: torch.Tensor | None = None) -> TemporalTokens:
    z = torch.zeros(b, n, dtype=torch.long)
    return TemporalTokens(feat=torch.randn(b, n, d, generator=gen), centre=torch.randn(b, n, 3, generator=gen) * 5,
                          yaw=torch.zeros(b, n, 2), velocity=torch.zeros(b, n, 2), size=torch.ones(b, n, 3),
                          cls=torch.zeros(b, n, 10), score=torch.ones(b, n),
                          valid=torch.ones(b, n, dtype=torch.bool) if valid is None else valid, age=z + 1, slot=z)


def inputs(b: int, a: int, config: ForecastDecoderConfig, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    det = torch.randn(b, a, config.det_width, generator=gen)
    centre = torch.randn(b, a, 2, generator=gen) * 5
    anchors = centre[:, :, None, None] + torch.randn(b, a, config.modes, config.future_steps, 2, generator=gen)
    return det, centre, anchors, tokens(b, 6, config.width, gen)


# ---- anchors


def test_kmeans_anchor_rotated_by_90_degrees_and_shifted() -> None:
    table = torch.zeros(2, 1, 2, 2)
    table[1, 0] = torch.tensor([[1.0, 0.0], [2.0, 1.0]])       # class 1: (1, 0) then (2, 1), agent frame
    centre = torch.tensor([[[10.0, 5.0]]])
    out = kmeans_anchors(centre, torch.tensor([[math.pi / 2]]), torch.tensor([[1]]), table)
    # R(90 deg) (x, y) = (-y, x): (1, 0) -> (0, 1); (2, 1) -> (-1, 2); plus the centre
    torch.testing.assert_close(out, torch.tensor([[[[[10.0, 6.0], [9.0, 7.0]]]]]))
    # class 0 (all-zero row) stays at the centre
    still = kmeans_anchors(centre, torch.tensor([[0.3]]), torch.tensor([[0]]), table)
    torch.testing.assert_close(still, centre[:, :, None, None].expand(1, 1, 1, 2, 2))


def test_class_table_from_groups() -> None:
    anchors = np.arange(2 * 1 * 1 * 2, dtype=float).reshape(2, 1, 1, 2)   # group rows 0 and 1
    groups = {"vehicle": ["car", "truck"], "pedestrian": ["pedestrian"], "absent": ["bus"]}
    cg = class_group_index(groups, {"vehicle": 1, "pedestrian": 0})
    assert cg[DETECTION_CLASSES.index("car")] == 1 and cg[DETECTION_CLASSES.index("pedestrian")] == 0
    assert cg[DETECTION_CLASSES.index("bus")] == -1 and cg[DETECTION_CLASSES.index("barrier")] == -1
    table = class_anchor_table(anchors, cg)
    assert table.shape == (len(DETECTION_CLASSES), 1, 1, 2)
    torch.testing.assert_close(table[DETECTION_CLASSES.index("truck"), 0, 0], torch.tensor([2.0, 3.0]))
    torch.testing.assert_close(table[DETECTION_CLASSES.index("barrier")], torch.zeros(1, 1, 2))
    with pytest.raises(DataError, match="not a detection class"):
        class_group_index({"vehicle": ["spaceship"]}, {"vehicle": 0})


def test_temporal_anchor_shift_and_constant_velocity_extension() -> None:
    # old forecast (tau = 0 .. 4): (0,0) (1,0) (2,0) (3,1) (4,2); tau_a = 1 (one frame old)
    old = torch.tensor([[[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 1.0], [4.0, 2.0]]]])
    d = shifted_forecast(old, torch.tensor([[1.0]]))
    # p(2)-p(1), p(3)-p(1), p(4)-p(1), and p(5) = p(4) + (p(4) - p(3)) = (5, 3): minus p(1) -> (4, 3)
    torch.testing.assert_close(d, torch.tensor([[[[1.0, 0.0], [2.0, 1.0], [3.0, 2.0], [4.0, 3.0]]]]))
    centre = torch.tensor([[[10.0, -1.0], [0.0, 0.0]]])                     # agent 0 propagated, 1 fresh
    vel = torch.tensor([[[9.0, 9.0], [2.0, -4.0]]])
    old2 = torch.cat([old, torch.zeros_like(old)], 1)
    mode = temporal_anchor_mode(centre, vel, T_F, 0.5, old2, torch.tensor([[1.0, 1.0]]),
                                torch.tensor([[True, False]]))
    torch.testing.assert_close(mode[0, 0], torch.tensor([10.0, -1.0]) + d[0, 0])
    # fresh: tau dt v = (1, -2) tau
    torch.testing.assert_close(mode[0, 1], torch.tensor([[1.0, -2.0], [2.0, -4.0], [3.0, -6.0], [4.0, -8.0]]))
    torch.testing.assert_close(constant_velocity(vel[0, 1], 2, 0.5), torch.tensor([[1.0, -2.0], [2.0, -4.0]]))
    # fractional tau_a = 0.5: p(1.5) - p(0.5) = (1.5, 0) - (0.5, 0)
    torch.testing.assert_close(shifted_forecast(old, torch.tensor([[0.5]]))[0, 0, 0], torch.tensor([1.0, 0.0]))


def test_source_forecasts_and_full_anchor_stack() -> None:
    mem = torch.arange(2 * 3 * 2 * (T_F + 1) * 3, dtype=torch.float32).reshape(2, 3, 2, T_F + 1, 3)
    traj, tau = source_forecasts(mem, torch.tensor([1.0, 2.0, 3.0]), torch.tensor([[3, 1]] * 2),
                                 torch.tensor([[1, 0]] * 2))
    torch.testing.assert_close(traj[1, 0], mem[1, 2, 1])
    torch.testing.assert_close(tau, torch.tensor([[3.0, 1.0]] * 2))
    table = torch.ones(10, 2, T_F, 2)
    out = forecast_anchors(torch.zeros(2, 2, 2), torch.zeros(2, 2), torch.zeros(2, 2, dtype=torch.long),
                           torch.ones(2, 2, 2), table, T_F, 0.5)
    assert out.shape == (2, 2, 3, T_F, 2)
    torch.testing.assert_close(out[:, :, 2, 0], torch.full((2, 2, 2), 0.5))   # the temporal mode is last
    with pytest.raises(DataError, match="steps"):
        forecast_anchors(torch.zeros(2, 2, 2), torch.zeros(2, 2), torch.zeros(2, 2, dtype=torch.long),
                         torch.ones(2, 2, 2), table, T_F + 1, 0.5)


# ---- config


def test_config_validation() -> None:
    assert ForecastDecoderConfig().modes == 6
    with pytest.raises(ConfigError, match="attn_dropout"):
        ForecastDecoderConfig(attn_dropout=1.0)
    with pytest.raises(ConfigError, match="kmeans_modes"):
        ForecastDecoderConfig(modes=5)
    with pytest.raises(ConfigError, match="query_layout"):
        ForecastDecoderConfig(query_layout="per_agent")
    with pytest.raises(ConfigError, match="multiple of heads"):
        ForecastDecoderConfig(width=100, heads=8)
    with pytest.raises(ConfigError, match="xy_range"):
        ForecastDecoderConfig(xy_range=(1.0, 0.0, 0.0, 1.0))
    assert ForecastDecoderConfig(temporal_anchor=False, modes=5).to_json()["modes"] == 5


# ---- decoder


@pytest.mark.parametrize("layout", ["per_mode", "per_waypoint"])
@pytest.mark.parametrize("b", [1, 3])
def test_shapes_and_every_layer(layout: str, b: int) -> None:
    config = tiny(layout, layers=3)
    torch.manual_seed(0)
    dec = ForecastDecoder(config)
    det, centre, anchors, tem = inputs(b, 5, config)
    out = dec(det, centre, anchors, tem)
    assert out.waypoints.shape == (b, 3, 5, 3, T_F, 2)
    assert out.logits.shape == (b, 3, 5, 3)
    assert out.features.shape == (b, 5, 3, T_F, 16)
    assert out.displacements().shape == (b, 3, 5, 3, T_F, 2)
    # zero-initialised waypoint heads: every layer returns the anchors
    for layer in range(3):
        torch.testing.assert_close(out.waypoints[:, layer], anchors)
    # perturb the heads: every layer refines the previous layer's waypoints
    with torch.no_grad():
        for head in dec.waypoint_heads:
            head[-1].bias.fill_(0.1)
    out = dec(det, centre, anchors, tem)
    for layer in range(3):
        torch.testing.assert_close(out.waypoints[:, layer], anchors + 0.1 * (layer + 1))
    assert not torch.allclose(out.logits[:, 0], out.logits[:, 1])
    m_star, feat, wp = out.best()
    assert m_star.shape == (b, 5) and feat.shape == (b, 5, T_F, 16) and wp.shape == (b, 5, T_F, 2)
    torch.testing.assert_close(wp[0, 0], out.waypoints[0, -1, 0, m_star[0, 0]])
    assert dec(det, centre, anchors, None).waypoints.shape == (b, 3, 5, 3, T_F, 2)


@pytest.mark.parametrize("layout", ["per_mode", "per_waypoint"])
def test_key_padding_masks(layout: str) -> None:
    config = tiny(layout)
    torch.manual_seed(1)
    dec = ForecastDecoder(config).eval()
    det, centre, anchors, _ = inputs(2, 4, config)
    valid = torch.tensor([[True, True, False, False, True, False]] * 2)
    masked = tokens(2, 6, 16, torch.Generator().manual_seed(3), valid)
    ref = dec(det, centre, anchors, masked).logits
    # changing invalid tokens changes nothing; changing a valid one does
    moved = TemporalTokens(**{**masked.__dict__, "feat": torch.where(valid[..., None], masked.feat, masked.feat + 50)})
    torch.testing.assert_close(dec(det, centre, anchors, moved).logits, ref)
    moved = TemporalTokens(**{**masked.__dict__, "feat": masked.feat + 50})
    assert not torch.allclose(dec(det, centre, anchors, moved).logits, ref)
    # a batch row without a valid key: no NaN, and the same as no temporal attention for that row
    none_valid = TemporalTokens(**{**masked.__dict__, "valid": torch.zeros(2, 6, dtype=torch.bool)})
    out = dec(det, centre, anchors, none_valid)
    assert torch.isfinite(out.logits).all()
    attn = dec.layers[0].temporal_attn
    zeros = masked_attention(attn, torch.randn(2, 3, 16), torch.randn(2, 6, 16), torch.randn(2, 6, 16),
                             torch.tensor([[True] * 6, [False] * 6]))
    torch.testing.assert_close(zeros[0], torch.zeros(3, 16))
    assert zeros[1].abs().sum() > 0
    # detection key padding: an invalid detection's feature does not reach other agents' tokens
    det_valid = torch.tensor([[True, True, True, False]] * 2)
    base = dec(det, centre, anchors, masked, det_valid).logits
    det2 = det.clone()
    det2[:, 3] += 10
    torch.testing.assert_close(dec(det2, centre, anchors, masked, det_valid).logits[:, :, :3], base[:, :, :3])


@pytest.mark.parametrize("layout", ["per_mode", "per_waypoint"])
def test_forecast_loss_backpropagates(layout: str) -> None:
    config = tiny(layout, dropout=0.1)
    torch.manual_seed(2)
    dec = ForecastDecoder(config)
    det, centre, anchors, tem = inputs(2, 5, config)
    det.requires_grad_(True)
    with torch.no_grad():
        for head in dec.waypoint_heads:
            head[-1].weight.normal_(0, 0.1)
    out = dec(det, centre, anchors, tem)
    gen = torch.Generator().manual_seed(4)
    target = torch.randn(2, 5, T_F, 2, generator=gen)
    valid = torch.ones(2, 5, T_F, dtype=torch.bool)
    assigned = torch.tensor([[True, False, True, True, False]] * 2)
    disp = out.displacements()
    loss = sum(forecast_loss(disp[:, layer], out.logits[:, layer], target, valid, assigned, LossConfig())["loss"]
               for layer in range(config.layers))
    loss.backward()
    grads = [p.grad for p in dec.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert det.grad is not None and torch.isfinite(det.grad).all() and det.grad.abs().sum() > 0
    assert dec.layers[0].self_attn.in_proj_weight.grad.abs().sum() > 0


def test_seeded_init_reproducible() -> None:
    config = tiny("per_waypoint")
    torch.manual_seed(7)
    a = ForecastDecoder(config).state_dict()
    torch.manual_seed(7)
    b = ForecastDecoder(config).state_dict()
    torch.manual_seed(8)
    c = ForecastDecoder(config).state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_input_errors() -> None:
    config = tiny("per_mode")
    dec = ForecastDecoder(config)
    det, centre, anchors, tem = inputs(1, 3, config)
    with pytest.raises(DataError, match="anchors"):
        dec(det, centre, anchors[:, :, :2], tem)
    with pytest.raises(DataError, match="det_width"):
        dec(det[..., :8], centre, anchors, tem)
