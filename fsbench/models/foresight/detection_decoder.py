"""The forecast-aware detection decoder (docs/foresight.md part C).

Shapes: B batch; N detection queries; K temporal queries; Q = N + K; n temporal tokens (K * T_h,
the keys of the temporal cross-attention); P scene tokens; D width; C classes; L layers.

Queries are [q_det ; q_prop]: N learnable reference points (U(0, 1) in the normalised range, zero
content) and the K temporal queries selected from memory (content = their features, reference =
their forecast-to-now centres). A temporal slot with no valid memory token (the first frame, a reset
slot, fewer than K candidates) takes one of K extra learnable queries instead (docs/foresight.md part B,
the first frame). Every layer is post-norm: self-attention -> LN, temporal cross-attention -> LN, scene
cross-attention -> LN, FFN -> LN. The classification and regression heads are one module each,
applied after every layer (StreamPETR shares them across layers); references are not refined
between layers.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import Tensor, nn

from fsbench.errors import DataError
from fsbench.models.foresight.config import BOX_CODE_SIZE, DetectionDecoderConfig
from fsbench.models.foresight.denoising import denoising_attention_mask
from fsbench.models.foresight.memory import TemporalTokens
from fsbench.models.foresight.pe import PositionMLP
from fsbench.models.foresight.scene_encoder import (
    SceneTokens,
    denormalise_points,
    normalise_points,
)

INVERSE_SIGMOID_EPS = 1e-5
"""Clamp of inverse_sigmoid (mmdet / StreamPETR ``inverse_sigmoid`` eps)."""


# ----------------------------------------------------------------------------------------------
# Pure box-code maths


def inverse_sigmoid(x: Tensor, eps: float = INVERSE_SIGMOID_EPS) -> Tensor:
    """logit(x) = log(x1 / x2) with x clamped to [0, 1], x1 = max(x, eps), x2 = max(1 - x, eps); same shape."""
    x = x.clamp(0, 1)
    return torch.log(x.clamp_min(eps) / (1 - x).clamp_min(eps))


def decode_box_code(delta: Tensor, reference: Tensor, pc_range: tuple[float, ...]) -> Tensor:
    """Box code (..., 10) in metres from the regression output delta (..., 10) and normalised reference
    points (..., 3): centre = lo + sigmoid(delta[:3] + inverse_sigmoid(ref)) (hi - lo); the other 7
    values (log w, log l, log h, sin, cos, vx, vy) are delta[3:] unchanged."""
    centre = denormalise_points(torch.sigmoid(delta[..., :3] + inverse_sigmoid(reference)), pc_range)
    return torch.cat([centre, delta[..., 3:]], -1)


def encode_centre_delta(code: Tensor, reference: Tensor, pc_range: tuple[float, ...]) -> Tensor:
    """Inverse of ``decode_box_code`` (..., 10): delta[:3] = inverse_sigmoid(x_bar) - inverse_sigmoid(ref)
    with x_bar the code's centre normalised to the range, delta[3:] = code[3:]. Exact for centres
    strictly inside the range (and references in (eps, 1 - eps))."""
    unit = normalise_points(code[..., :3], pc_range)
    return torch.cat([inverse_sigmoid(unit) - inverse_sigmoid(reference), code[..., 3:]], -1)


def _safe_padding(valid: Tensor) -> tuple[Tensor, Tensor]:
    """Key padding mask (B, n) bool (True: ignored) for keys valid (B, n), and any (B,) bool.

    A row without any valid key would give NaN attention (softmax over nothing); its mask is cleared
    and the caller zeroes that row's attention output with ``any``."""
    any_valid = valid.any(-1)
    return ~valid & any_valid[:, None], any_valid


# ----------------------------------------------------------------------------------------------
# Modules


class DetectionDecoderLayer(nn.Module):
    """One post-norm decoder layer over queries x (B, Q, D) with positions pos (B, Q, D):

    x = LN(x + SA(q = k = x + pos, v = x; attn_mask));
    x = LN(x + TCA(q = x + pos, k = t + t_pos, v = t; key padding ~t_valid))   (0 without temporal keys);
    x = LN(x + CA(q = x + pos, k = v = s; key padding ~s_valid))                (0 without scene tokens);
    x = LN(x + W2 dropout(ReLU(W1 x))). Attention outputs pass dropout before the residual sum.
    """

    def __init__(self, width: int, heads: int, ffn: int, dropout: float, attn_dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(width, heads, dropout=attn_dropout, batch_first=True)
        self.temporal_attn = nn.MultiheadAttention(width, heads, dropout=attn_dropout, batch_first=True)
        self.scene_attn = nn.MultiheadAttention(width, heads, dropout=attn_dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(width, ffn), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn, width))
        self.norms = nn.ModuleList([nn.LayerNorm(width) for _ in range(4)])
        self.dropouts = nn.ModuleList([nn.Dropout(dropout) for _ in range(4)])

    @staticmethod
    def _cross(attn: nn.MultiheadAttention, query: Tensor, key: Tensor, value: Tensor, valid: Tensor) -> Tensor:
        """Cross-attention (B, Q, D) with key padding; rows without a valid key give 0."""
        if key.shape[1] == 0:
            return torch.zeros_like(query)
        padding, any_valid = _safe_padding(valid)
        out = attn(query, key, value, key_padding_mask=padding, need_weights=False)[0]
        return torch.where(any_valid[:, None, None], out, torch.zeros_like(out))

    def forward(self, x: Tensor, pos: Tensor, temporal: Tensor, temporal_pos: Tensor, temporal_valid: Tensor,
                scene: Tensor, scene_valid: Tensor, attn_mask: Tensor | None = None) -> Tensor:
        """x, pos (B, Q, D); temporal, temporal_pos (B, n, D), temporal_valid (B, n) bool; scene (B, P, D),
        scene_valid (B, P) bool; attn_mask (Q, Q) or (B * heads, Q, Q) bool, True = query i may not see key j.
        -> (B, Q, D)."""
        q = x + pos
        sa = self.self_attn(q, q, x, attn_mask=attn_mask, need_weights=False)[0]
        x = self.norms[0](x + self.dropouts[0](sa))
        tca = self._cross(self.temporal_attn, x + pos, temporal + temporal_pos, temporal, temporal_valid)
        x = self.norms[1](x + self.dropouts[1](tca))
        ca = self._cross(self.scene_attn, x + pos, scene, scene, scene_valid)
        x = self.norms[2](x + self.dropouts[2](ca))
        return self.norms[3](x + self.dropouts[3](self.ffn(x)))


def _cls_head(width: int, classes: int, prior: float) -> nn.Sequential:
    """2 x (Linear + LN + ReLU) + Linear(C), the last bias at logit(prior) (StreamPETR ``fc_cls``)."""
    head = nn.Sequential(nn.Linear(width, width), nn.LayerNorm(width), nn.ReLU(),
                         nn.Linear(width, width), nn.LayerNorm(width), nn.ReLU(), nn.Linear(width, classes))
    nn.init.constant_(head[-1].bias, -math.log((1 - prior) / prior))
    return head


def _reg_head(width: int) -> nn.Sequential:
    """2 x (Linear + ReLU) + Linear(10) (StreamPETR ``reg_branch``)."""
    return nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                         nn.Linear(width, BOX_CODE_SIZE))


def _zero_last(head: nn.Sequential) -> nn.Sequential:
    """``head`` with its last Linear zeroed: a residual head that starts at its anchor."""
    nn.init.zeros_(head[-1].weight)
    nn.init.zeros_(head[-1].bias)
    return head


def probability_logit(p: Tensor, eps: float = 1e-4) -> Tensor:
    """logit(clamp(p, eps, 1 - eps)) (...): detector scores in [0, 1] as finite logits."""
    p = p.clamp(eps, 1 - eps)
    return torch.log(p / (1 - p))


@dataclasses.dataclass(frozen=True)
class Queries:
    """The decoder's Q = N + K queries: content (B, Q, D), normalised references (B, Q, 3), from_memory
    (B, Q) bool; with ``query_init: tokens`` also each query's anchor: box code (B, Q, 10) and class
    logits (B, Q, C), which the heads refine (box = anchor + reg, logits = anchor + cls)."""

    content: Tensor
    reference: Tensor
    from_memory: Tensor
    anchor_box: Tensor | None = None
    anchor_logits: Tensor | None = None


@dataclasses.dataclass(frozen=True)
class DetectionOutput:
    """Decoder outputs for Q = N + K queries (detection queries first).

    boxes (B, L, Q, 10) box code in metres (``decode_box_code``), logits (B, L, Q, C) of every layer;
    features (B, Q, D) final-layer H_det; reference (B, Q, 3) normalised reference points;
    query_pos (B, Q, D); from_memory (B, Q) bool: the query is a temporal query taken from memory
    (False for detection queries and for learnable stand-ins of empty temporal slots); dn_boxes
    (B, L, n, 10), dn_logits (B, L, n, C) and dn_features (B, n, D) the outputs of the n denoising queries
    (training only, else None).
    """

    boxes: Tensor
    logits: Tensor
    features: Tensor
    reference: Tensor
    query_pos: Tensor
    from_memory: Tensor
    dn_boxes: Tensor | None = None
    dn_logits: Tensor | None = None
    dn_features: Tensor | None = None


class DetectionDecoder(nn.Module):
    """The detection decoder (docs/foresight.md C): queries -> per-layer boxes and logits, final features.

    Query positions are PositionMLP(sine_embedding(ref, F)) (StreamPETR ``query_embedding(pos2posemb3d)``),
    the same MLP for detection queries, temporal queries and the temporal keys' centres.
    """

    def __init__(self, config: DetectionDecoderConfig) -> None:
        super().__init__()
        c = self.config = config
        self.reference_points = nn.Embedding(c.queries, 3)
        self.first_frame_points = nn.Embedding(c.temporal_queries, 3)
        nn.init.uniform_(self.reference_points.weight, 0.0, 1.0)
        nn.init.uniform_(self.first_frame_points.weight, 0.0, 1.0)
        self.query_embedding = PositionMLP(3, c.width, c.pe_freqs)
        if c.query_init == "tokens":
            self.token_proj = nn.Sequential(nn.Linear(c.width, c.width), nn.LayerNorm(c.width))
        self.layers = nn.ModuleList([DetectionDecoderLayer(c.width, c.heads, c.ffn, c.dropout, c.attn_dropout)
                                     for _ in range(c.layers)])
        self.cls_head = _cls_head(c.width, c.classes, c.cls_prior)
        self.reg_head = _reg_head(c.width)
        if c.query_init == "tokens":  # residual heads: an untrained decoder returns its anchors
            _zero_last(self.cls_head)
            _zero_last(self.reg_head)

    @property
    def cls_branches(self) -> tuple[nn.Module, ...]:
        """The classification head of each layer: one shared module, L times."""
        return tuple(self.cls_head for _ in self.layers)

    @property
    def reg_branches(self) -> tuple[nn.Module, ...]:
        """The regression head of each layer: one shared module, L times."""
        return tuple(self.reg_head for _ in self.layers)

    def _check(self, scene: SceneTokens, temporal: TemporalTokens | None, selected: TemporalTokens | None) -> None:
        c, b = self.config, scene.tokens.shape[0]
        if scene.tokens.ndim != 3 or scene.tokens.shape[-1] != c.width or scene.valid.shape != scene.tokens.shape[:2]:
            raise DataError(f"scene tokens: expected (B, P, {c.width}) with valid (B, P), got "
                            f"{tuple(scene.tokens.shape)} and {tuple(scene.valid.shape)}")
        for name, tok, n in (("temporal tokens", temporal, None), ("selected temporal queries", selected,
                                                                   c.temporal_queries)):
            if tok is None:
                continue
            if tok.feat.ndim != 3 or tok.feat.shape[0] != b or tok.feat.shape[-1] != c.width:
                raise DataError(f"{name}: expected feat (B={b}, n, {c.width}), got {tuple(tok.feat.shape)}")
            if n is not None and tok.feat.shape[1] != n:
                raise DataError(f"{name}: expected K={n} queries, got {tok.feat.shape[1]}")

    def token_queries(self, scene: SceneTokens) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``query_init: tokens``: the N detection queries from the N most confident valid scene tokens
        (stable descending sort of the highest class score): content (B, N, D) = LN(Linear(token)),
        reference (B, N, 3) the token's normalised centre clamped to [0, 1], anchor box (B, N, 10) the
        token's box code, anchor logits (B, N, C) = ``probability_logit`` of its class scores. A query with
        no token left (fewer than N valid) is a stand-in: learnable point n, zero content, anchor
        ``_stand_in_anchors``."""
        c = self.config
        if scene.boxes is None or scene.scores is None:
            raise DataError("query_init tokens: the scene encoder gives no token boxes and scores (use "
                            "query_init learned with this encoder)")
        tokens, b = scene.tokens, scene.tokens.shape[0]
        dtype = tokens.dtype
        n = min(c.queries, tokens.shape[1])
        rank = torch.where(scene.valid, scene.scores.to(dtype).amax(-1), torch.full((), -1.0, dtype=dtype))
        top = torch.sort(rank, dim=1, descending=True, stable=True).indices[:, :n]

        def take(x: Tensor) -> Tensor:
            return torch.gather(x, 1, top[..., None].expand(-1, -1, x.shape[-1]))

        ok = torch.gather(scene.valid, 1, top)[..., None]
        learned = self.reference_points.weight.to(dtype)[None].expand(b, -1, -1)
        reference = learned.clone()
        reference[:, :n] = torch.where(ok, normalise_points(take(scene.positions), c.pc_range).clamp(0.0, 1.0),
                                       learned[:, :n])
        content = torch.zeros(b, c.queries, c.width, device=tokens.device, dtype=dtype)
        content[:, :n] = torch.where(ok, self.token_proj(take(tokens)), torch.zeros((), dtype=dtype))
        box, logits = self._stand_in_anchors(reference)
        box[:, :n] = torch.where(ok, take(scene.boxes.to(dtype)), box[:, :n])
        logits[:, :n] = torch.where(ok, probability_logit(take(scene.scores.to(dtype))), logits[:, :n])
        return content, reference, box, logits

    def _stand_in_anchors(self, reference: Tensor) -> tuple[Tensor, Tensor]:
        """Anchors (B, n, 10) and logits (B, n, C) of queries with no box behind them, at normalised
        references (B, n, 3): the centre at the reference, the other 7 code values 0, every class at
        logit(cls_prior)."""
        c = self.config
        box = torch.cat([denormalise_points(reference, c.pc_range),
                         reference.new_zeros(reference.shape[:2] + (BOX_CODE_SIZE - 3,))], -1)
        logits = reference.new_full(reference.shape[:2] + (c.classes,), math.log(c.cls_prior / (1 - c.cls_prior)))
        return box, logits

    def _memory_anchors(self, selected: TemporalTokens) -> tuple[Tensor, Tensor]:
        """Anchors (B, K, 10) of the selected temporal tokens (their forecast-to-now centre, stored size,
        yaw pair and velocity in the code of ``encode_boxes``) and class logits (B, K, C): the stored logits
        (``memory_logits: stored``), or (``decayed``) the stored logits shifted by one constant per token so
        that their highest sigmoid is the token's decayed score s gamma^(a-1):
        l' = l + logit(s gamma^(a-1)) - logit(max sigmoid(l)) (``probability_logit``)."""
        box = torch.cat([selected.centre, selected.size.clamp_min(1e-3).log(), selected.yaw, selected.velocity], -1)
        if self.config.memory_logits == "stored":
            return box, selected.cls
        shift = probability_logit(selected.score) - probability_logit(selected.cls.sigmoid().amax(-1))
        return box, selected.cls + shift[..., None]

    def queries(self, scene: SceneTokens, selected: TemporalTokens | None) -> Queries:
        """The Q = N + K queries [q_det ; q_prop] (``Queries``).

        q_det: N learnable reference points with zero content (``query_init: learned``) or the N most
        confident scene tokens (``tokens``, see ``token_queries``). A temporal slot k whose selected token
        is invalid (or with no memory at all) takes the learnable first-frame point k with zero content.
        With ``tokens`` every query has an anchor: its token's box and scores, a memory query's stored box
        and logits (``_memory_anchors``), a stand-in's ``_stand_in_anchors``."""
        c = self.config
        batch, device, dtype = scene.tokens.shape[0], scene.tokens.device, scene.tokens.dtype
        tokens_init = c.query_init == "tokens"
        if tokens_init:
            det_content, det_ref, det_box, det_logits = self.token_queries(scene)
        else:
            det_ref = self.reference_points.weight.to(dtype)[None].expand(batch, -1, -1)
            det_content = torch.zeros(batch, c.queries, c.width, device=device, dtype=dtype)
        stand_in = self.first_frame_points.weight.to(dtype)[None].expand(batch, -1, -1)
        if selected is None:
            from_memory = torch.zeros(batch, c.temporal_queries, dtype=torch.bool, device=device)
            temp_ref, temp_feat = stand_in, torch.zeros(batch, c.temporal_queries, c.width, device=device, dtype=dtype)
        else:
            from_memory = selected.valid
            unit = normalise_points(selected.centre.to(dtype), c.pc_range).clamp(0.0, 1.0)
            temp_ref = torch.where(from_memory[..., None], unit, stand_in)
            temp_feat = torch.where(from_memory[..., None], selected.feat.to(dtype), torch.zeros_like(selected.feat,
                                                                                                      dtype=dtype))
        content = torch.cat([det_content, temp_feat], 1)
        reference = torch.cat([det_ref, temp_ref], 1)
        det_mask = torch.zeros(batch, c.queries, dtype=torch.bool, device=device)
        from_memory_all = torch.cat([det_mask, from_memory], 1)
        if not tokens_init:
            return Queries(content, reference, from_memory_all)
        temp_box, temp_logits = self._stand_in_anchors(temp_ref)
        if selected is not None:
            mem_box, mem_logits = self._memory_anchors(selected)
            keep = from_memory[..., None]
            temp_box = torch.where(keep, mem_box.to(dtype), temp_box)
            temp_logits = torch.where(keep, mem_logits.to(dtype), temp_logits)
        return Queries(content, reference, from_memory_all, torch.cat([det_box, temp_box], 1),
                       torch.cat([det_logits, temp_logits], 1))

    def denoising_queries(self, dn: SceneTokens) -> Queries:
        """Queries of the n denoising tokens (B, n, ...) (``denoising.make_denoising`` through the scene
        encoder): built as detection queries are (``token_queries`` with every token taken, or zero content
        at the token's centre with ``learned``); not from memory."""
        c = self.config
        reference = normalise_points(dn.positions, c.pc_range).clamp(0.0, 1.0)
        from_memory = torch.zeros(dn.valid.shape, dtype=torch.bool, device=dn.valid.device)
        if c.query_init != "tokens" or dn.boxes is None or dn.scores is None:
            return Queries(torch.zeros_like(dn.tokens), reference, from_memory)
        keep = dn.valid[..., None]
        content = torch.where(keep, self.token_proj(dn.tokens), torch.zeros((), dtype=dn.tokens.dtype))
        return Queries(content, reference, from_memory, dn.boxes, probability_logit(dn.scores))

    def forward(self, scene: SceneTokens, temporal: TemporalTokens | None = None,
                selected: TemporalTokens | None = None, dn: SceneTokens | None = None,
                dn_groups: int = 0) -> DetectionOutput:
        """scene tokens (B, P, D); temporal: all n = K * T_h forecast-to-now tokens (the keys of the
        temporal cross-attention) or None; selected: the K temporal queries (``StreamingMemory.select``)
        or None (first frame: all K slots learnable); dn: the encoded tokens (B, n_dn, D) of ``dn_groups``
        equal groups of denoising queries, put before the Q = N + K matching queries under
        ``denoising_attention_mask`` (and padding tokens, dn.valid False, hidden from every query), or None.
        -> ``DetectionOutput`` (boxes (B, L, Q, 10), logits (B, L, Q, C), features (B, Q, D), ...)."""
        self._check(scene, temporal, selected)
        c = self.config
        tokens = scene.tokens
        b, device, dtype = tokens.shape[0], tokens.device, tokens.dtype
        qs = self.queries(scene, selected)
        n_dn, attn_mask = 0, None
        if dn is not None:
            n_dn = dn.tokens.shape[1]
            if dn_groups < 1 or n_dn % dn_groups or dn.tokens.shape[0] != b or dn.tokens.shape[-1] != c.width:
                raise DataError(f"denoising tokens: expected (B={b}, groups x pad, {c.width}) with {dn_groups} "
                                f"groups, got {tuple(dn.tokens.shape)}")
            dq = self.denoising_queries(dn)
            qs = Queries(*(None if getattr(dq, f.name) is None or getattr(qs, f.name) is None
                           else torch.cat([getattr(dq, f.name), getattr(qs, f.name)], 1)
                           for f in dataclasses.fields(Queries)))
            blocked = denoising_attention_mask(dn_groups, n_dn // dn_groups, qs.content.shape[1] - n_dn, device)
            hidden = torch.cat([~dn.valid, torch.zeros(b, qs.content.shape[1] - n_dn, dtype=torch.bool,
                                                        device=device)], 1)
            attn_mask = (blocked[None] | hidden[:, None, :]).repeat_interleave(c.heads, 0)
        x, reference, from_memory = qs.content, qs.reference, qs.from_memory
        pos = self.query_embedding(reference)
        if temporal is None:
            t_feat = tokens.new_zeros(b, 0, c.width)
            t_pos, t_valid = t_feat, torch.zeros(b, 0, dtype=torch.bool, device=device)
        else:
            t_valid = temporal.valid
            t_feat = torch.where(t_valid[..., None], temporal.feat.to(dtype), torch.zeros((), dtype=dtype))
            t_unit = normalise_points(temporal.centre.to(dtype), c.pc_range)
            t_unit = torch.where(t_valid[..., None], t_unit, torch.zeros_like(t_unit))
            t_pos = self.query_embedding(t_unit)
        boxes, logits = [], []
        for layer in self.layers:
            x = layer(x, pos, t_feat, t_pos, t_valid, tokens, scene.valid, attn_mask)
            if qs.anchor_box is None or qs.anchor_logits is None:
                logits.append(self.cls_head(x))
                boxes.append(decode_box_code(self.reg_head(x), reference, c.pc_range))
            else:
                logits.append(qs.anchor_logits + self.cls_head(x))
                boxes.append(qs.anchor_box + self.reg_head(x))
        box, logit = torch.stack(boxes, 1), torch.stack(logits, 1)
        return DetectionOutput(boxes=box[:, :, n_dn:], logits=logit[:, :, n_dn:], features=x[:, n_dn:],
                               reference=reference[:, n_dn:], query_pos=pos[:, n_dn:],
                               from_memory=from_memory[:, n_dn:], dn_boxes=box[:, :, :n_dn] if n_dn else None,
                               dn_logits=logit[:, :, :n_dn] if n_dn else None,
                               dn_features=x[:, :n_dn] if n_dn else None)
