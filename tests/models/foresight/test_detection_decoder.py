"""Detection decoder: shapes, masking of padded scene tokens and invalid temporal tokens, first frame,
shared heads, box-code round trip, seeded init, gradients, config checks."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from fsbench.errors import ConfigError, DataError
from fsbench.models.foresight.config import DetectionDecoderConfig
from fsbench.models.foresight.detection_decoder import (
    DetectionDecoder,
    decode_box_code,
    encode_centre_delta,
    inverse_sigmoid,
)
from fsbench.models.foresight.memory import TemporalTokens, select_top_k
from fsbench.models.foresight.scene_encoder import SceneTokens
from fsbench.models.foresight.targets import encode_boxes

RANGE = (-40.0, -40.0, -3.0, 40.0, 40.0, 3.0)
CFG = DetectionDecoderConfig(width=16, heads=4, ffn=32, dropout=0.0, attn_dropout=0.0, layers=3, queries=5,
                             temporal_queries=4, classes=3, pc_range=RANGE, pe_freqs=4)
T_H = 2


def tokens(b: int, n: int, seed: int, valid: torch.Tensor | None = None) -> TemporalTokens:
    g = torch.Generator().manual_seed(seed)
    if valid is None:
        valid = torch.rand(b, n, generator=g) > 0.3
    return TemporalTokens(feat=torch.randn(b, n, CFG.width, generator=g), centre=torch.randn(b, n, 3, generator=g) * 10,
                          yaw=torch.randn(b, n, 2, generator=g), velocity=torch.randn(b, n, 2, generator=g),
                          size=torch.rand(b, n, 3, generator=g) + 1, cls=torch.randn(b, n, CFG.classes, generator=g),
                          score=torch.rand(b, n, generator=g), valid=valid,
                          age=torch.ones(b, n, dtype=torch.long), slot=torch.zeros(b, n, dtype=torch.long))


def scene(b: int, p: int, seed: int) -> SceneTokens:
    g = torch.Generator().manual_seed(seed)
    valid = torch.rand(b, p, generator=g) > 0.3
    valid[:, 0], valid[:, -1] = True, False
    return SceneTokens(torch.randn(b, p, CFG.width, generator=g), torch.randn(b, p, 3, generator=g), valid)


def inputs(b: int) -> tuple[SceneTokens, TemporalTokens, TemporalTokens]:
    temporal = tokens(b, CFG.temporal_queries * T_H, seed=1)
    index = select_top_k(temporal.score, temporal.valid, CFG.temporal_queries, CFG.temporal_queries, False)
    return scene(b, 6, seed=2), temporal, temporal.gather(index)


def decoder(seed: int = 0, cfg: DetectionDecoderConfig = CFG) -> DetectionDecoder:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return DetectionDecoder(cfg).eval()


@pytest.mark.parametrize("b", [1, 3])
def test_shapes(b: int) -> None:
    dec = decoder()
    out = dec(*inputs(b))
    q = CFG.queries + CFG.temporal_queries
    assert out.boxes.shape == (b, CFG.layers, q, 10)
    assert out.logits.shape == (b, CFG.layers, q, CFG.classes)
    assert out.features.shape == (b, q, CFG.width) and out.reference.shape == (b, q, 3)
    assert out.from_memory.shape == (b, q) and not out.from_memory[:, :CFG.queries].any()
    assert torch.isfinite(out.boxes).all() and torch.isfinite(out.logits).all()
    # centres stay inside the range
    lo, hi = torch.tensor(RANGE[:3]), torch.tensor(RANGE[3:])
    assert torch.all(out.boxes[..., :3] >= lo) and torch.all(out.boxes[..., :3] <= hi)


def test_padded_scene_token_and_invalid_temporal_token_change_nothing() -> None:
    dec = decoder()
    sc, temporal, selected = inputs(3)
    ref = dec(sc, temporal, selected)
    tok = sc.tokens.clone()
    tok[~sc.valid] = 100.0
    t = dict(temporal.__dict__)
    t["feat"] = torch.where(temporal.valid[..., None], temporal.feat, torch.full_like(temporal.feat, -50.0))
    t["centre"] = torch.where(temporal.valid[..., None], temporal.centre, torch.full_like(temporal.centre, 7.0))
    out = dec(SceneTokens(tok, sc.positions, sc.valid), TemporalTokens(**t), selected)
    torch.testing.assert_close(out.boxes, ref.boxes, rtol=0, atol=1e-6)
    torch.testing.assert_close(out.logits, ref.logits, rtol=0, atol=1e-6)
    # the test can fail: changing a valid scene token or a valid temporal key does change the outputs
    tok = sc.tokens.clone()
    tok[0, 0] += 1.0
    changed = dec(SceneTokens(tok, sc.positions, sc.valid), temporal, selected)
    assert not torch.allclose(changed.logits[0], ref.logits[0])
    t = dict(temporal.__dict__)
    k = int(temporal.valid[0].nonzero()[0])
    t["feat"] = temporal.feat.clone()
    t["feat"][0, k] += 1.0
    assert not torch.allclose(dec(sc, TemporalTokens(**t), selected).logits[0], ref.logits[0])


def test_first_frame_and_empty_memory_slots() -> None:
    dec = decoder()
    sc = scene(2, 5, seed=3)
    first = dec(sc)
    assert not first.from_memory.any()
    stand_in = dec.first_frame_points.weight
    torch.testing.assert_close(first.reference[:, CFG.queries:], stand_in[None].expand(2, -1, -1))
    # a memory whose every token is invalid (a reset slot) is the first frame, whatever its contents
    n = CFG.temporal_queries * T_H
    empty = tokens(2, n, seed=4, valid=torch.zeros(2, n, dtype=torch.bool))
    out = dec(sc, empty, empty.gather(torch.arange(CFG.temporal_queries).expand(2, -1)))
    torch.testing.assert_close(out.boxes, first.boxes, rtol=0, atol=1e-6)
    torch.testing.assert_close(out.logits, first.logits, rtol=0, atol=1e-6)
    # a valid selected query uses its feature and its normalised centre as reference
    sel = tokens(2, CFG.temporal_queries, seed=5, valid=torch.tensor([[True, False, True, False]] * 2))
    out = dec(sc, None, sel)
    k = CFG.queries
    assert out.from_memory[:, k:].tolist() == [[True, False, True, False]] * 2
    unit = ((sel.centre - torch.tensor(RANGE[:3])) / 80.0 * torch.tensor([1.0, 1.0, 80.0 / 6.0])).clamp(0, 1)
    torch.testing.assert_close(out.reference[:, k], unit[:, 0])
    torch.testing.assert_close(out.reference[:, k + 1], stand_in[1].expand(2, -1))


def test_no_scene_tokens_is_finite() -> None:
    dec = decoder()
    b = 2
    sc = SceneTokens(torch.zeros(b, 3, CFG.width), torch.zeros(b, 3, 3), torch.zeros(b, 3, dtype=torch.bool))
    out = dec(sc)
    assert torch.isfinite(out.boxes).all() and torch.isfinite(out.logits).all()
    empty = SceneTokens(torch.zeros(b, 0, CFG.width), torch.zeros(b, 0, 3), torch.zeros(b, 0, dtype=torch.bool))
    torch.testing.assert_close(dec(empty).logits, out.logits)


def dn_tokens(b: int, groups: int, pad: int, seed: int) -> SceneTokens:
    g = torch.Generator().manual_seed(seed)
    valid = torch.ones(b, groups * pad, dtype=torch.bool)
    valid[0, pad - 1::pad] = False                       # the last slot of every group of row 0 is padding
    return SceneTokens(torch.randn(b, groups * pad, CFG.width, generator=g),
                       torch.randn(b, groups * pad, 3, generator=g) * 10, valid)


@pytest.mark.parametrize("b", [1, 2])
@pytest.mark.parametrize("query_init", ["learned", "tokens"])
def test_denoising_queries_are_invisible_to_matching_queries(b: int, query_init: str) -> None:
    cfg = dataclasses.replace(CFG, query_init=query_init)
    dec = decoder(cfg=cfg)
    with torch.no_grad():                  # residual heads start at zero: give them weights to see the content
        for head in (dec.cls_head, dec.reg_head):
            head[-1].weight.normal_(generator=torch.Generator().manual_seed(3))
    sc, temporal, selected = inputs(b)
    if query_init == "tokens":
        g = torch.Generator().manual_seed(4)
        sc = dataclasses.replace(sc, boxes=torch.randn(b, 6, 10, generator=g), scores=torch.rand(b, 6, 3, generator=g))
    ref = dec(sc, temporal, selected)
    dn = dn_tokens(b, 3, 2, seed=5)
    if query_init == "tokens":
        g = torch.Generator().manual_seed(6)
        dn = dataclasses.replace(dn, boxes=torch.randn(b, 6, 10, generator=g), scores=torch.rand(b, 6, 3, generator=g))
    out = dec(sc, temporal, selected, dn, dn_groups=3)
    torch.testing.assert_close(out.boxes, ref.boxes)                       # matching queries see no DN query
    torch.testing.assert_close(out.logits, ref.logits)
    assert ref.dn_boxes is None and out.dn_boxes is not None and out.dn_logits is not None
    assert out.dn_boxes.shape == (b, CFG.layers, 6, 10) and out.dn_logits.shape == (b, CFG.layers, 6, 3)
    # group 0 (rows 0, 1) sees neither group 1 nor the padding of row 0's groups: change both, group 0 stays
    moved = dataclasses.replace(dn, tokens=dn.tokens.clone(), positions=dn.positions.clone())
    moved.tokens[:, 2:] += torch.randn(b, 4, CFG.width, generator=torch.Generator().manual_seed(7))
    moved.positions[:, 2:] += 3.0
    moved.tokens[0, 1] += torch.randn(CFG.width, generator=torch.Generator().manual_seed(8))                                            # row 0's padding of group 0
    other = dec(sc, temporal, selected, moved, dn_groups=3)
    torch.testing.assert_close(other.dn_logits[:, :, :1], out.dn_logits[:, :, :1])
    assert not torch.allclose(other.dn_logits[:, :, 2:], out.dn_logits[:, :, 2:])
    with pytest.raises(DataError, match="denoising tokens"):
        dec(sc, temporal, selected, dn, dn_groups=4)


def test_heads_shared_across_layers() -> None:
    dec = decoder()
    assert len(dec.cls_branches) == CFG.layers == len(dec.reg_branches)
    assert all(h is dec.cls_head for h in dec.cls_branches) and all(h is dec.reg_head for h in dec.reg_branches)
    names = [n for n, _ in dec.named_parameters()]
    assert sum(n.startswith("cls_head.") for n in names) == 10    # 4 linear (w, b) + 2 LN (w, b): one copy
    torch.testing.assert_close(dec.cls_head[-1].bias, torch.full((CFG.classes,), -math.log(99.0)))


def test_centre_decoding_round_trips_with_the_box_encoder() -> None:
    # a hand-made box: centre (10, -20, 1.5) m, 2 x 4.5 x 1.6 m, yaw 30 deg, velocity (3, -1) m/s
    code = encode_boxes(torch.tensor([[10.0, -20.0, 1.5]]), torch.tensor([[2.0, 4.5, 1.6]]),
                        torch.tensor([math.pi / 6]), torch.tensor([[3.0, -1.0]]))
    ref = torch.tensor([[0.5, 0.5, 0.5]])
    delta = encode_centre_delta(code, ref, RANGE)
    # hand values: x_bar = (0.625, 0.25, 0.75), logit(0.5) = 0
    expected = torch.tensor([[math.log(0.625 / 0.375), math.log(0.25 / 0.75), math.log(3.0)]])
    torch.testing.assert_close(delta[:, :3], expected)
    torch.testing.assert_close(decode_box_code(delta, ref, RANGE), code)
    other = torch.tensor([[0.1, 0.9, 0.3]])
    torch.testing.assert_close(decode_box_code(encode_centre_delta(code, other, RANGE), other, RANGE), code)
    torch.testing.assert_close(decode_box_code(torch.zeros(1, 10), ref, RANGE)[:, :3], torch.tensor([[0.0, 0.0, 0.0]]))
    eps = math.log(1e-5)
    torch.testing.assert_close(inverse_sigmoid(torch.tensor([0.0, 1.0])), torch.tensor([eps, -eps]))


def test_seeded_init_reproducible() -> None:
    a, b, c = decoder(0).state_dict(), decoder(0).state_dict(), decoder(1).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["reference_points.weight"], c["reference_points.weight"])
    w = a["reference_points.weight"]
    assert w.shape == (CFG.queries, 3) and torch.all((w >= 0) & (w <= 1))
    sc, temporal, selected = inputs(2)
    torch.testing.assert_close(decoder(0)(sc, temporal, selected).boxes, decoder(0)(sc, temporal, selected).boxes)


def test_backward_gives_finite_gradients() -> None:
    cfg = DetectionDecoderConfig(**{**CFG.to_json(), "dropout": 0.1})
    dec = decoder(0, cfg).train()
    sc, temporal, selected = inputs(3)
    sc = SceneTokens(sc.tokens.requires_grad_(True), sc.positions, sc.valid)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        out = dec(sc, temporal, selected)
    (out.boxes.square().mean() + out.logits.sigmoid().mean() + out.features.mean()).backward()
    grads = [p.grad for p in dec.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert dec.reference_points.weight.grad.abs().sum() > 0 and dec.cls_head[0].weight.grad.abs().sum() > 0
    assert torch.isfinite(sc.tokens.grad).all() and torch.all(sc.tokens.grad[~sc.valid] == 0)


def test_first_frame_backward_reaches_stand_ins() -> None:
    dec = decoder().train()
    dec(scene(1, 4, seed=6)).boxes.sum().backward()
    assert dec.first_frame_points.weight.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in dec.parameters() if p.grad is not None)


@pytest.mark.parametrize("field, value, match", [
    ("heads", 5, "multiple of heads"), ("dropout", 1.0, "dropout"), ("attn_dropout", -0.1, "attn_dropout"),
    ("layers", 0, "layers"),
    ("pc_range", (0, 0, 0, 1, 1), "6 finite"), ("pc_range", (1, 0, 0, 0, 1, 1), "x0 < x1"),
    ("temporal_queries", -1, "temporal_queries"), ("cls_prior", 0.0, "cls_prior"), ("width", True, "width"),
])
def test_config_checks(field: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        DetectionDecoderConfig(**{**CFG.to_json(), field: value})


def test_scene_width_checked() -> None:
    dec = decoder()
    sc = scene(1, 3, seed=0)
    with pytest.raises(DataError, match="scene tokens"):
        dec(SceneTokens(sc.tokens[..., :8], sc.positions, sc.valid))
    with pytest.raises(DataError, match="selected temporal queries"):
        dec(sc, None, tokens(1, 3, seed=0))


TOKEN_CFG = DetectionDecoderConfig(**{**CFG.to_json(), "query_init": "tokens"})


@pytest.mark.parametrize("b", [1, 2])
def test_token_queries_take_the_most_confident_valid_tokens(b: int) -> None:
    dec = decoder(cfg=TOKEN_CFG)
    # 7 tokens, 4 valid per row; N = 5 queries: the 4 valid tokens by confidence, then a stand-in.
    valid = torch.tensor([[True, False, True, True, False, True, False]] * b)
    scores = torch.zeros(b, 7, CFG.classes)
    scores[:, :, 1] = torch.tensor([0.2, 0.99, 0.7, 0.2, 0.9, 0.5, 0.0])
    positions = torch.zeros(b, 7, 3)
    positions[:, :, 0] = torch.arange(7.0) * 10 - 30          # x = -30, -20, ..., 30 m
    positions[:, 5, 0] = 55.0                                   # outside the +-40 m range: clamped to 1
    boxes = torch.cat([positions, torch.arange(7.0)[None, :, None].expand(b, 7, 7)], -1)
    g = torch.Generator().manual_seed(3)
    sc = SceneTokens(torch.randn(b, 7, CFG.width, generator=g), positions, valid, boxes, scores)
    qs = dec.queries(sc, None)
    # order: token 2 (0.7), token 5 (0.5), token 0 (0.2), token 3 (0.2, after 0: stable), then none
    order = [2, 5, 0, 3]
    x_unit = torch.tensor([(-10 + 40) / 80, 1.0, (-30 + 40) / 80, (0 + 40) / 80])
    torch.testing.assert_close(qs.reference[:, :4, 0], x_unit.expand(b, -1))
    torch.testing.assert_close(qs.reference[:, :4, 1:], torch.full((b, 4, 2), 0.5))  # y = z = 0: mid-range
    torch.testing.assert_close(qs.reference[:, 4], dec.reference_points.weight[4].expand(b, -1))
    torch.testing.assert_close(qs.content[:, :4], dec.token_proj(sc.tokens[:, order]))
    assert (qs.content[:, 4:] == 0).all() and not qs.from_memory.any()
    # anchors: the tokens' boxes (x = 55 m kept: only the reference is clamped) and logit(score)
    assert qs.anchor_box is not None and qs.anchor_logits is not None
    torch.testing.assert_close(qs.anchor_box[:, :4], boxes[:, order])
    torch.testing.assert_close(qs.anchor_logits[:, 0, 1], torch.full((b,), math.log(0.7 / 0.3)))
    torch.testing.assert_close(qs.anchor_logits[:, 0, 0], torch.full((b,), math.log(1e-4 / (1 - 1e-4))))
    # stand-ins (query 4 and the K first-frame slots): centre at the reference, logit(cls_prior)
    stand = qs.anchor_box[:, 4:]
    lo, span = torch.tensor([-40.0, -40.0, -3.0]), torch.tensor([80.0, 80.0, 6.0])
    torch.testing.assert_close(stand[..., :3], lo + qs.reference[:, 4:] * span)
    assert (stand[..., 3:] == 0).all()
    torch.testing.assert_close(qs.anchor_logits[:, 4:], torch.full((b, 1 + CFG.temporal_queries, CFG.classes),
                                                                   math.log(0.01 / 0.99)))
    # the residual heads start at zero: an untrained decoder returns its anchors on every layer
    out = dec(sc)
    assert out.boxes.shape == (b, CFG.layers, CFG.queries + CFG.temporal_queries, 10)
    torch.testing.assert_close(out.boxes, qs.anchor_box[:, None].expand_as(out.boxes))
    torch.testing.assert_close(out.logits, qs.anchor_logits[:, None].expand_as(out.logits))


def test_token_queries_anchor_memory_queries_on_their_stored_boxes() -> None:
    dec = decoder(cfg=TOKEN_CFG)
    sc, _, selected = inputs(2)
    sc = SceneTokens(sc.tokens, sc.positions, sc.valid, torch.zeros(2, 6, 10), torch.rand(2, 6, CFG.classes))
    qs = dec.queries(sc, selected)
    assert qs.anchor_box is not None and qs.anchor_logits is not None
    mem = qs.anchor_box[:, CFG.queries:]
    k = selected.valid
    torch.testing.assert_close(mem[k][:, :3], selected.centre[k])
    torch.testing.assert_close(mem[k][:, 3:6], selected.size[k].log())
    torch.testing.assert_close(mem[k][:, 6:8], selected.yaw[k])
    torch.testing.assert_close(mem[k][:, 8:], selected.velocity[k])
    torch.testing.assert_close(qs.anchor_logits[:, CFG.queries:][k], selected.cls[k])
    assert (mem[~k][:, 3:] == 0).all()                                # empty slots: stand-ins


def test_decayed_memory_logits_start_at_the_decayed_score() -> None:
    dec = decoder(cfg=dataclasses.replace(TOKEN_CFG, memory_logits="decayed"))
    sc, _, selected = inputs(2)
    sc = SceneTokens(sc.tokens, sc.positions, sc.valid, torch.zeros(2, 6, 10), torch.rand(2, 6, CFG.classes))
    # a token of stored logits (0, 1, -1) (max sigmoid 0.731) whose decayed score is 0.25: shifted by
    # logit(0.25) - logit(0.731) = -1.0986 - 1 per class, so the order of the classes is kept
    cls = selected.cls.clone()
    cls[0, 0] = torch.tensor([0.0, 1.0, -1.0])
    score = selected.score.clone()
    score[0, 0] = 0.25
    valid = selected.valid.clone()
    valid[0, 0] = True
    picked = dataclasses.replace(selected, cls=cls, score=score, valid=valid)
    qs = dec.queries(sc, picked)
    assert qs.anchor_logits is not None
    shift = math.log(0.25 / 0.75) - 1.0
    torch.testing.assert_close(qs.anchor_logits[0, CFG.queries], torch.tensor([shift, 1.0 + shift, -1.0 + shift]))
    k = picked.valid
    torch.testing.assert_close(qs.anchor_logits[:, CFG.queries:][k].sigmoid().amax(-1),
                               picked.score[k].clamp(1e-4, 1 - 1e-4))
    stored = decoder(cfg=TOKEN_CFG).queries(sc, picked).anchor_logits
    assert stored is not None and torch.equal(stored[:, :CFG.queries], qs.anchor_logits[:, :CFG.queries])
    with pytest.raises(ConfigError, match="memory_logits"):
        dataclasses.replace(TOKEN_CFG, memory_logits="fresh")


def test_token_queries_need_token_boxes_and_a_known_init() -> None:
    sc = scene(1, 3, seed=0)
    with pytest.raises(DataError, match="no token boxes and scores"):
        decoder(cfg=TOKEN_CFG)(sc)
    with pytest.raises(ConfigError, match="query_init must be one of learned, tokens"):
        DetectionDecoderConfig(**{**CFG.to_json(), "query_init": "anchors"})
