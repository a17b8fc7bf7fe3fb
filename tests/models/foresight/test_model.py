"""The assembled ForeSight model: a 3-frame stream (batch 1 and 2, one slot reset on frame 2), memory
filling, a reset slot equal to a fresh model, the frame loss (finite gradients to every parameter that
should get one, a few optimiser steps lower it), seeded determinism, presets and config checks."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from fsbench.errors import ConfigError, DataError
from fsbench.models.foresight.config import (
    DenoisingConfig,
    DetectionDecoderConfig,
    ForecastDecoderConfig,
    LossConfig,
    MemoryConfig,
)
from fsbench.models.foresight.denoising import make_denoising
from fsbench.models.foresight.loss import FrameTargets, frame_loss
from fsbench.models.foresight.losses import detection_loss, trajectory_ade
from fsbench.models.foresight.model import (
    ForeSight,
    ForeSightConfig,
    box_geometry,
    load_preset,
    memory_entry,
    preset_names,
)
from fsbench.models.foresight.scene_encoder import PerceptionFrame
from fsbench.models.foresight.targets import encode_boxes

C, N, K, T_H, T_F, D, P, G = 3, 5, 4, 2, 4, 16, 6, 3
RANGE = (-20.0, -20.0, -3.0, 20.0, 20.0, 3.0)


def tiny_config(**kw: object) -> ForeSightConfig:
    values: dict[str, object] = {
        "memory": MemoryConfig(history_frames=T_H, temporal_queries=K, future_steps=T_F),
        "detection": DetectionDecoderConfig(width=D, heads=2, ffn=32, dropout=0.0, attn_dropout=0.0, layers=2,
                                            queries=N, temporal_queries=K, classes=C, pc_range=RANGE, pe_freqs=4),
        "forecast": ForecastDecoderConfig(width=D, heads=2, ffn=32, dropout=0.0, attn_dropout=0.0, layers=2,
                                          modes=3, kmeans_modes=2, future_steps=T_F, det_width=D, query_layout="per_mode",
                                          xy_range=(-20.0, -20.0, 20.0, 20.0), waypoint_pe_freqs=4, mode_pe_freqs=2),
        "loss": LossConfig()}
    values.update(kw)
    return ForeSightConfig(**values)  # type: ignore[arg-type]


def anchor_table() -> torch.Tensor:
    steps = torch.arange(1, T_F + 1, dtype=torch.float32)
    straight = torch.stack([steps, torch.zeros(T_F)], -1)                 # 1 m per step along the heading
    left = torch.stack([steps, 0.2 * steps], -1)
    return torch.stack([straight, left])[None].expand(C, -1, -1, -1).clone()


def build(config: ForeSightConfig | None = None, seed: int = 0) -> ForeSight:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return ForeSight(config or tiny_config(), anchor_table())


def frames(b: int, count: int, seed: int) -> list[PerceptionFrame]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(count):
        centre = torch.rand(b, P, 3, generator=gen) * torch.tensor([30.0, 30.0, 2.0]) - torch.tensor([15.0, 15.0, 1.0])
        yaw = torch.rand(b, P, generator=gen) * 2 * math.pi
        code = encode_boxes(centre, torch.rand(b, P, 3, generator=gen) + 1.0, yaw, torch.randn(b, P, 2, generator=gen))
        valid = torch.rand(b, P, generator=gen) > 0.2
        out.append(PerceptionFrame(code, torch.rand(b, P, C, generator=gen), valid))
    return out


def poses(b: int, t: int) -> torch.Tensor:
    pose = torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
    pose[:, 0, 3] = 2.0 * t
    angle = 0.1 * t
    pose[:, 0, 0], pose[:, 0, 1], pose[:, 1, 0], pose[:, 1, 1] = (math.cos(angle), -math.sin(angle),
                                                                  math.sin(angle), math.cos(angle))
    return pose


def targets(b: int, seed: int) -> FrameTargets:
    gen = torch.Generator().manual_seed(seed)
    centre = torch.rand(b, G, 3, generator=gen) * 20 - 10
    code = encode_boxes(centre, torch.rand(b, G, 3, generator=gen) + 1.0, torch.rand(b, G, generator=gen) * 3,
                        torch.randn(b, G, 2, generator=gen))
    steps = torch.arange(1, T_F + 1, dtype=torch.float32)[:, None]
    future = centre[:, :, None, :2] + steps * torch.tensor([1.0, 0.5])
    return FrameTargets(labels=torch.randint(0, C, (b, G), generator=gen), code=code, future=future,
                        future_valid=torch.ones(b, G, T_F, dtype=torch.bool), mask=torch.ones(b, G, dtype=torch.bool))


def step(model: ForeSight, frame: PerceptionFrame, t: int, new_scene: list[bool]):
    b = frame.boxes.shape[0]
    return model(frame, poses(b, t), torch.full((b,), 0.5 * t, dtype=torch.float64), torch.tensor(new_scene))


def select(frame: PerceptionFrame, i: int) -> PerceptionFrame:
    return PerceptionFrame(frame.boxes[i:i + 1], frame.scores[i:i + 1], frame.valid[i:i + 1])


# ---- streaming


@pytest.mark.parametrize("b", [1, 2])
def test_three_frame_stream_shapes_and_memory(b: int) -> None:
    model = build().eval()
    stream = frames(b, 3, seed=1)
    q, m = N + K, 3
    with torch.no_grad():
        for t, frame in enumerate(stream):
            out = step(model, frame, t, [t == 0] * b)
            assert out.boxes.shape == (b, 2, q, 10) and out.logits.shape == (b, 2, q, C)
            assert out.waypoints is not None and out.waypoints.shape == (b, 2, q, m, T_F, 2)
            assert out.mode_logits is not None and out.mode_logits.shape == (b, 2, q, m)
            assert out.final_boxes.shape == (b, q, 10) and out.scores.shape == (b, q)
            assert out.reset.tolist() == [t == 0] * b
            assert torch.isfinite(out.waypoints).all() and torch.isfinite(out.boxes).all()
            memory = model.memory
            assert memory is not None
            filled = memory.data["valid"].all(-1)                             # (B, T_h)
            assert filled.tolist() == [[a <= t for a in range(T_H)]] * b       # newest first, FIFO of T_h
            # frame 1 on: temporal queries come from memory
            assert bool(out.detection.from_memory[:, N:].all()) == (t > 0)
    assert memory.data["feat"].shape == (b, T_H, K, T_F, D)


def test_reset_slot_equals_fresh_model() -> None:
    model = build().eval()
    stream = frames(2, 3, seed=2)
    with torch.no_grad():
        step(model, stream[0], 0, [True, True])
        step(model, stream[1], 1, [False, False])
        out = step(model, stream[2], 2, [False, True])                         # slot 1 starts a new scene
        assert out.reset.tolist() == [False, True]
        fresh = build().eval()
        alone = step(fresh, select(stream[2], 1), 2, [True])
        kept = build().eval()                                                  # slot 0 kept its memory
        step(kept, select(stream[0], 0), 0, [True])
        step(kept, select(stream[1], 0), 1, [False])
        kept_out = step(kept, select(stream[2], 0), 2, [False])
    assert out.waypoints is not None and alone.waypoints is not None and kept_out.waypoints is not None
    torch.testing.assert_close(out.boxes[1:], alone.boxes, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.logits[1:], alone.logits, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.waypoints[1:], alone.waypoints, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.boxes[:1], kept_out.boxes, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out.boxes[:1], alone.boxes, atol=1e-3)           # memory changes the outputs
    assert model.memory is not None and model.memory.data["valid"][1, 1:].sum() == 0


def test_memory_entry_keeps_top_k_by_score_detached() -> None:
    code = torch.zeros(1, 3, 10)
    code[0, :, 0] = torch.tensor([1.0, 2.0, 3.0])
    code[0, :, 6], code[0, :, 7] = 1.0, 0.0                                   # yaw pi / 2
    code[0, :, 3:6] = math.log(2.0)
    logits = torch.tensor([[[0.0, -1.0], [3.0, 0.0], [-2.0, 1.0]]], requires_grad=True)
    feat = torch.arange(3.0).view(1, 3, 1, 1).expand(1, 3, 2, 4)
    wp = torch.ones(1, 3, 2, 2)
    entry = memory_entry(code, logits, feat, wp, k=2)
    assert entry.feat[0, :, 0, 0].tolist() == [1.0, 2.0]                       # scores sig(3) > sig(1) > sig(0)
    assert entry.traj.shape == (1, 2, 3, 3) and entry.traj[0, 0, 0].tolist() == [2.0, 0.0, 0.0]
    torch.testing.assert_close(entry.box[0, 0], torch.tensor([2.0, 2.0, 2.0, 1.0, 0.0, 0.0, 0.0]),
                               atol=1e-6, rtol=0)
    assert not entry.cls.requires_grad and entry.valid.all()
    _, yaw, cls, _, _ = box_geometry(code, logits)
    assert cls.tolist() == [[0, 0, 1]] and yaw[0, 0].item() == pytest.approx(math.pi / 2)


# ---- loss and training


def test_loss_backpropagates_to_every_parameter() -> None:
    model = build()
    model.train()
    stream = frames(2, 2, seed=3)
    step(model, stream[0], 0, [True, True])
    out = step(model, stream[1], 1, [False, False])
    total, terms = frame_loss(out, targets(2, seed=4), model.config.loss)
    assert torch.isfinite(total) and total.item() > 0
    assert terms["total"].item() == pytest.approx(total.item())
    assert terms["total"].item() == pytest.approx(terms["det"].item() + 2 * terms["forecast"].item(), rel=1e-6)
    assert {"det.l0.cls", "det.l1.l1", "forecast.l1.ade", "forecast.l0.ce"} <= set(terms)
    total.backward()
    missing = {name for name, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)}
    # the only parameters without a gradient, each for a structural reason: every temporal slot came from
    # memory (first-frame stand-ins idle); the waypoint heads' last Linear starts at zero (no gradient
    # reaches their hidden layers before the first step); a mode head's last bias shifts every mode's
    # logit alike (softmax cross-entropy is invariant to it).
    hidden = {f"forecast.waypoint_heads.{i}.{j}.{w}" for i in range(2) for j in (0, 2) for w in ("weight", "bias")}
    expected = {"detection.first_frame_points.weight", "forecast.mode_heads.0.2.bias",
                "forecast.mode_heads.1.2.bias"} | hidden
    assert missing <= expected and "detection.first_frame_points.weight" in missing
    assert len(missing) >= len(expected) - 1                       # a mode bias may keep a rounding-level gradient
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


@pytest.mark.parametrize("b", [1, 2])
def test_denoising_adds_its_loss_and_changes_nothing_else(b: int) -> None:
    model = build(seed=3).eval()                                   # dropout off: outputs comparable
    stream, gt = frames(b, 2, seed=3), targets(b, seed=4)
    dn = make_denoising(gt.labels, gt.code, gt.mask, C, DenoisingConfig(det_groups=2),
                        torch.Generator().manual_seed(1))
    assert dn is not None
    plain = [step(model, f, t, [t == 0] * b) for t, f in enumerate(stream)]
    model.reset_memory()
    noised = [model(f, poses(b, t), torch.full((b,), 0.5 * t, dtype=torch.float64), torch.tensor([t == 0] * b), dn)
              for t, f in enumerate(stream)]
    for a, z in zip(plain, noised, strict=True):                   # the run and memory see no DN query
        torch.testing.assert_close(z.boxes, a.boxes)
        torch.testing.assert_close(z.waypoints, a.waypoints)
        assert a.detection.dn_boxes is None and z.detection.dn_boxes is not None
    out = noised[-1]
    total, terms = frame_loss(out, gt, model.config.loss, dn, DenoisingConfig(det_groups=2, weight=0.5,
                                                                              forecast=False))
    ref, _ = frame_loss(out, gt, model.config.loss)
    want = sum(detection_loss(out.detection.dn_logits[:, l], out.detection.dn_boxes[:, l], dn.labels, dn.target,
                              model.config.loss, query_mask=dn.valid)["loss"] for l in range(out.boxes.shape[1]))
    torch.testing.assert_close(terms["dn"], want.detach())
    torch.testing.assert_close(total, ref + 0.5 * want)            # lambda_det = 1
    assert {"dn.l0.cls", "dn.l1.l1"} <= set(terms)
    _, quiet = frame_loss(plain[-1], gt, model.config.loss, None, DenoisingConfig(det_groups=2, forecast=False))
    assert list(quiet) == list(terms) and float(quiet["dn"]) == 0.0
    with pytest.raises(DataError, match="denoising"):
        frame_loss(plain[-1], gt, model.config.loss, dn)


@pytest.mark.parametrize("b", [1, 2])
def test_forecast_denoising_decodes_each_group_apart(b: int) -> None:
    model = build(seed=3).eval()
    with torch.no_grad():                                          # waypoint heads start at zero: wake them
        for head in model.forecast.waypoint_heads:
            head[-1].weight.normal_(std=0.05, generator=torch.Generator().manual_seed(2))
    frame, gt = frames(b, 1, seed=3)[0], targets(b, seed=4)
    cfg = DenoisingConfig(det_groups=2)
    dn = make_denoising(gt.labels, gt.code, gt.mask, C, cfg, torch.Generator().manual_seed(1), gt.future,
                        gt.future_valid)
    assert dn is not None and dn.traj_noise is not None and dn.future is not None
    out = model(frame, poses(b, 0), torch.zeros(b, dtype=torch.float64), torch.ones(b, dtype=torch.bool), dn)
    n, t_f = dn.valid.shape[1], dn.future.shape[2]
    assert out.dn_waypoints is not None and out.dn_centre is not None
    assert out.dn_waypoints.shape == (b, 2, n, t_f, 2) and out.dn_centre.shape == (b, n, 2)
    # group 1's anchors moved: group 0's waypoints stay (each group is a batch row of its own)
    noise = dn.traj_noise.clone()
    noise[:, dn.pad:] += 3.0
    model.reset_memory()
    moved = model(frame, poses(b, 0), torch.zeros(b, dtype=torch.float64), torch.ones(b, dtype=torch.bool),
                  dataclasses.replace(dn, traj_noise=noise))
    torch.testing.assert_close(moved.dn_waypoints[:, :, :dn.pad], out.dn_waypoints[:, :, :dn.pad])
    assert not torch.allclose(moved.dn_waypoints[:, :, dn.pad:], out.dn_waypoints[:, :, dn.pad:])
    torch.testing.assert_close(moved.waypoints, out.waypoints)    # and the matching agents see none of it
    total, terms = frame_loss(out, gt, model.config.loss, dn, dataclasses.replace(cfg, forecast_weight=0.5))
    want = [trajectory_ade(out.dn_waypoints[:, l] - out.dn_centre[:, :, None], dn.future, dn.future_valid,
                           dn.forecast_rows) for l in range(2)]
    torch.testing.assert_close(terms["dn.forecast.l1.ade"], want[1].detach())
    ref, _ = frame_loss(out, gt, model.config.loss, dn, dataclasses.replace(cfg, forecast_weight=0.0))
    torch.testing.assert_close(total, ref + 2 * 0.5 * (want[0] + want[1]))   # lambda_forecast 2


def test_first_frame_stand_ins_and_waypoint_heads_get_gradients() -> None:
    model = build()
    model.train()
    for head in model.forecast.waypoint_heads:                     # as after a first optimiser step
        torch.nn.init.normal_(head[-1].weight, std=0.01)
    out = step(model, frames(1, 1, seed=3)[0], 0, [True])
    total, _ = frame_loss(out, targets(1, seed=4), model.config.loss)
    total.backward()
    grads = dict(model.named_parameters())
    for name in ("detection.first_frame_points.weight", "forecast.waypoint_heads.0.0.weight",
                 "forecast.waypoint_heads.1.2.weight", "encoder.token_mlp.0.weight", "detection.reg_head.0.weight"):
        g = grads[name].grad
        assert g is not None and bool(torch.isfinite(g).all()) and bool(g.abs().sum() > 0), name


def test_optimiser_steps_lower_the_loss(record_property) -> None:
    # a radius covering the range, so every agent has a forecast target from the first step (with 2 m the
    # forecast term appears only once detections come near a GT box, and the total first rises)
    config = tiny_config(loss=LossConfig(assign_radius_m=100.0))
    model = build(config, seed=5)
    frame, gt = frames(1, 1, seed=6)[0], targets(1, seed=7)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    history = []
    for _ in range(25):
        model.reset_memory()
        out = step(model, frame, 0, [True])
        total, terms = frame_loss(out, gt, config.loss)
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append((total.item(), terms["det"].item(), terms["forecast"].item()))
    first, last = history[0], history[-1]
    record_property("loss_ratio", last[0] / first[0])
    assert last[0] < 0.8 * first[0] and last[1] < first[1] and last[2] < first[2]


def test_detection_only_config() -> None:
    config = tiny_config(propagation="none", forecast_enabled=False)
    model = ForeSight(config, None).eval()
    out = step(model, frames(1, 1, seed=8)[0], 0, [True])
    assert out.waypoints is None and model.memory is None
    total, terms = frame_loss(out, targets(1, seed=9), config.loss)
    assert terms["forecast"].item() == 0 and torch.isfinite(total)


def test_same_seed_same_weights_and_outputs() -> None:
    a, b, other = build(seed=11).eval(), build(seed=11).eval(), build(seed=12)
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(pa, pb), name
    assert not all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), other.state_dict().values()))
    stream = frames(2, 2, seed=13)
    with torch.no_grad():
        outs = [[step(m, f, t, [t == 0] * 2) for t, f in enumerate(stream)] for m in (a, b)]
    for x, y in zip(*outs):
        assert torch.equal(x.boxes, y.boxes) and torch.equal(x.waypoints, y.waypoints)


# ---- config and presets


@pytest.mark.parametrize("name", ["foresight-small", "foresight-paper"])
def test_presets_load_and_round_trip(name: str) -> None:
    config = load_preset(name)
    assert name in preset_names() and config.name == name
    assert ForeSightConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    assert config.propagation == "forecast" and config.forecast_enabled and config.temporal_select == "all_frames"


def test_small_preset_builds_and_runs() -> None:
    config = load_preset("foresight-small")
    assert (config.detection.width, config.forecast.query_layout, config.detection.queries) == (64, "per_mode", 64)
    paper = load_preset("foresight-paper")
    assert (paper.detection.width, paper.detection.queries, paper.memory.temporal_queries) == (256, 300, 128)
    assert paper.forecast.query_layout == "per_waypoint" and paper.detection.layers == 6
    assert (config.detection.query_init, paper.detection.query_init) == ("tokens", "learned")
    table = torch.zeros(10, 5, 12, 2)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = ForeSight(config, table).eval()
    gen = torch.Generator().manual_seed(0)
    code = encode_boxes(torch.randn(1, 7, 3, generator=gen), torch.ones(1, 7, 3), torch.zeros(1, 7),
                        torch.zeros(1, 7, 2))
    frame = PerceptionFrame(code, torch.rand(1, 7, 10, generator=gen), torch.ones(1, 7, dtype=torch.bool))
    with torch.no_grad():
        out = step(model, frame, 0, [True])
    assert out.waypoints is not None and out.waypoints.shape == (1, 2, 96, 6, 12, 2)


def test_load_preset_from_path_and_refusals(tmp_path) -> None:
    raw = load_preset("foresight-small").to_json()
    path = tmp_path / "m.json"
    path.write_text(json.dumps(raw))
    assert load_preset(path) == load_preset("foresight-small")
    with pytest.raises(ConfigError, match="unknown ForeSight preset"):
        load_preset("foresight-huge")
    bad = dict(raw, extra=1)
    with pytest.raises(ConfigError, match="unknown key 'extra'"):
        ForeSightConfig.from_json(bad)
    bad = dict(raw, forecast=dict(raw["forecast"], heads_x=2))
    with pytest.raises(ConfigError, match=r"forecast\.heads_x"):
        ForeSightConfig.from_json(bad)
    path.write_text("{")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_preset(path)


def test_config_consistency_checks() -> None:
    base = tiny_config()
    with pytest.raises(ConfigError, match="propagation must be"):
        dataclasses.replace(base, propagation="direct")
    with pytest.raises(ConfigError, match="needs forecast.enabled"):
        dataclasses.replace(base, forecast_enabled=False)
    with pytest.raises(ConfigError, match="temporal_queries"):
        dataclasses.replace(base, memory=MemoryConfig(history_frames=T_H, temporal_queries=K + 1, future_steps=T_F))
    with pytest.raises(ConfigError, match="history_frames >= 1"):
        dataclasses.replace(base, memory=MemoryConfig(history_frames=0, temporal_queries=K, future_steps=T_F))
    with pytest.raises(ConfigError, match="future_steps"):
        dataclasses.replace(base, memory=MemoryConfig(history_frames=T_H, temporal_queries=K, future_steps=T_F + 1))
    with pytest.raises(ConfigError, match="det_width"):
        dataclasses.replace(base, forecast=dataclasses.replace(base.forecast, det_width=8))
    with pytest.raises(DataError, match="anchors"):
        ForeSight(base, torch.zeros(C, 3, T_F, 2))


def test_targets_within_the_range_mask_gt_outside_it() -> None:
    code = torch.zeros(1, 5, 10)
    code[0, :, 0] = torch.tensor([0.0, 40.0, 40.01, -40.0, float("nan")])   # x m; range +-40
    code[0, :, 1] = torch.tensor([0.0, -40.0, 0.0, 41.0, 0.0])             # y m
    gt = FrameTargets(torch.zeros(1, 5, dtype=torch.long), code, torch.zeros(1, 5, 12, 2),
                      torch.ones(1, 5, 12, dtype=torch.bool), torch.tensor([[True, True, True, True, False]]))
    inside = gt.within((-40.0, -40.0, -3.0, 40.0, 40.0, 3.0))
    assert inside.mask.tolist() == [[True, True, False, False, False]]   # the edges count as inside
    assert inside.code is gt.code and gt.mask.tolist() == [[True, True, True, True, False]]
