"""The ForeSight forecast decoder (docs/foresight.md part D, both query layouts).

Shapes: B batch, A = N + K agents, M modes, T_f steps, S tokens per (agent, mode) (1 per_mode, T_f
per_waypoint), D width, D_det detection width, n temporal tokens (K * T_h).

Tokens carry a content h and a position p = MLP(PE(w_bar)) of their current waypoints w, recomputed
every layer from the detached waypoints (DETR convention: attention queries and keys are h + p, values
h). The content starts as E_type[kmeans | temporal] (+ E_tau[tau] per_waypoint) + Linear(H_det_i), so
h_0 + p_0 is the query Q_f of docs/foresight.md D. Each layer, post-norm (x = LN(x + Dropout(op(x)))):
intra-agent self-attention over an agent's M * S tokens; temporal cross-attention to the temporal
tokens (key padding of invalid ones; a batch row without valid keys adds nothing); detection
cross-attention to H_det with the PE of the detection centres; FFN. Then, per layer, the waypoint
head w <- detach(w) + delta (per_mode: MLP -> T_f x 2 per token; per_waypoint: MLP -> 2 per token)
and the mode head (mean over a mode's S tokens -> MLP -> 1 logit). The last Linear of each waypoint
head starts at zero, so an untrained layer returns its anchors.
"""

from __future__ import annotations

import dataclasses
import itertools

import torch
from torch import Tensor, nn

from fsbench.errors import DataError
from fsbench.models.foresight.config import ForecastDecoderConfig
from fsbench.models.foresight.map_encoder import MapTokens, nearest_map_nodes
from fsbench.models.foresight.memory import TemporalTokens
from fsbench.models.foresight.pe import PositionMLP, normalise_xy


def mlp(dims: list[int]) -> nn.Sequential:
    """Linear-ReLU-...-Linear through dims (no activation after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(dims)):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def masked_attention(attn: nn.MultiheadAttention, query: Tensor, key: Tensor, value: Tensor,
                     key_invalid: Tensor | None) -> Tensor:
    """attn(query (B, Q, D), key / value (B, n, D)) with key padding key_invalid (B, n) bool (True: ignored);
    rows whose keys are all invalid (or n = 0) return zeros (B, Q, D) instead of NaN."""
    if key.shape[1] == 0:
        return torch.zeros_like(query)
    if key_invalid is None:
        return attn(query, key, value, need_weights=False)[0]
    empty = key_invalid.all(-1)                                         # (B,)
    mask = key_invalid & ~empty[:, None]
    out = attn(query, key, value, key_padding_mask=mask, need_weights=False)[0]
    return out * (~empty).to(out.dtype)[:, None, None]


class ForecastLayer(nn.Module):
    """One post-norm decoder layer on tokens (B, A, M * S, D) (see the module docstring)."""

    def __init__(self, config: ForecastDecoderConfig, use_map: bool = False) -> None:
        super().__init__()
        d, h, p, pa = config.width, config.heads, config.dropout, config.attn_dropout
        self.self_attn = nn.MultiheadAttention(d, h, dropout=pa, batch_first=True)
        self.temporal_attn = nn.MultiheadAttention(d, h, dropout=pa, batch_first=True)
        self.map_attn = nn.MultiheadAttention(d, h, dropout=pa, batch_first=True) if use_map else None
        self.map_norm = nn.LayerNorm(d) if use_map else None
        self.map_drop = nn.Dropout(p) if use_map else None
        self.det_attn = nn.MultiheadAttention(d, h, dropout=pa, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(d, config.ffn), nn.ReLU(), nn.Dropout(p), nn.Linear(config.ffn, d))
        self.norms = nn.ModuleList([nn.LayerNorm(d) for _ in range(4)])
        self.drops = nn.ModuleList([nn.Dropout(p) for _ in range(4)])

    def forward(self, h: Tensor, pos: Tensor, temporal: tuple[Tensor, Tensor, Tensor] | None,
                det: tuple[Tensor, Tensor, Tensor | None],
                lanes: tuple[Tensor, Tensor, Tensor] | None = None) -> Tensor:
        """h, pos (B, A, T, D) with T = M * S; temporal (keys + PE (B, n, D), values (B, n, D), invalid (B, n));
        det (keys + PE (B, A, D), values (B, A, D), invalid (B, A) or None); lanes: each agent's own map keys
        + PE (B, A, n_map, D), values (B, A, n_map, D), invalid (B, A, n_map), or None (no map CA).
        Returns (B, A, T, D)."""
        b, a, t, d = h.shape
        x = (h + pos).reshape(b * a, t, d)
        out = self.self_attn(x, x, h.reshape(b * a, t, d), need_weights=False)[0].reshape(b, a, t, d)
        h = self.norms[0](h + self.drops[0](out))
        if temporal is not None:
            q = (h + pos).reshape(b, a * t, d)
            out = masked_attention(self.temporal_attn, q, temporal[0], temporal[1], temporal[2])
            h = self.norms[1](h + self.drops[1](out.reshape(b, a, t, d)))
        if lanes is not None and self.map_attn is not None and self.map_norm is not None and self.map_drop is not None:
            n_map = lanes[0].shape[2]
            q = (h + pos).reshape(b * a, t, d)
            out = masked_attention(self.map_attn, q, lanes[0].reshape(b * a, n_map, d),
                                   lanes[1].reshape(b * a, n_map, d), lanes[2].reshape(b * a, n_map))
            h = self.map_norm(h + self.map_drop(out.reshape(b, a, t, d)))
        q = (h + pos).reshape(b, a * t, d)
        out = masked_attention(self.det_attn, q, det[0], det[1], det[2])
        h = self.norms[2](h + self.drops[2](out.reshape(b, a, t, d)))
        return self.norms[3](h + self.drops[3](self.ffn(h)))


@dataclasses.dataclass(frozen=True)
class ForecastOutput:
    """What the forecast decoder returns (L layers).

    waypoints (B, L, A, M, T_f, 2) absolute, ego frame; logits (B, L, A, M); features (B, A, M, T_f, D)
    of the last layer (per_mode: each mode's one token broadcast over T_f); anchors (B, A, M, T_f, 2)
    (detached); centre (B, A, 2) the detection centres (detached).
    """

    waypoints: Tensor
    logits: Tensor
    features: Tensor
    anchors: Tensor
    centre: Tensor

    def displacements(self) -> Tensor:
        """waypoints - centre (B, L, A, M, T_f, 2), what ``losses.forecast_loss`` takes per layer."""
        return self.waypoints - self.centre[:, None, :, None, None, :]

    def best(self) -> tuple[Tensor, Tensor, Tensor]:
        """Last-layer best mode m* = argmax logit (B, A) long, its features (B, A, T_f, D) and waypoints
        (B, A, T_f, 2): what the memory push and the next frame's temporal anchor take."""
        m_star = self.logits[:, -1].argmax(-1)
        b, a = m_star.shape
        dev = m_star.device
        rows, cols = torch.arange(b, device=dev)[:, None], torch.arange(a, device=dev)[None, :]
        return m_star, self.features[rows, cols, m_star], self.waypoints[:, -1][rows, cols, m_star]


class ForecastDecoder(nn.Module):
    """The forecast decoder of docs/foresight.md D (see the module docstring), for either query layout."""

    def __init__(self, config: ForecastDecoderConfig, use_map: bool = False) -> None:
        super().__init__()
        self.config = c = config
        self.use_map = use_map
        d, t_f = c.width, c.future_steps
        per_mode = c.query_layout == "per_mode"
        self.query_pos = (PositionMLP(2 * t_f, d, c.mode_pe_freqs) if per_mode
                          else PositionMLP(2, d, c.waypoint_pe_freqs))
        self.type_embed = nn.Embedding(2, d)                          # 0 k-means, 1 temporal anchor
        self.step_embed = None if per_mode else nn.Embedding(t_f, d)
        self.det_proj = nn.Linear(c.det_width, d)                      # keys / values of the detection CA
        self.det_query = nn.Linear(c.det_width, d) if c.add_det_feature else None
        self.det_pos = PositionMLP(2, d, c.waypoint_pe_freqs)
        self.temporal_proj = nn.Linear(d, d)                          # temporal tokens hold forecast features
        self.temporal_pos = PositionMLP(2, d, c.waypoint_pe_freqs)
        self.layers = nn.ModuleList([ForecastLayer(c, use_map) for _ in range(c.layers)])
        self.map_proj = nn.Linear(c.width, c.width) if use_map else None      # keys / values of the map CA
        self.map_pos = PositionMLP(2, c.width, c.waypoint_pe_freqs) if use_map else None
        out = 2 * t_f if per_mode else 2
        self.waypoint_heads = nn.ModuleList([mlp([d, d, d, out]) for _ in range(c.layers)])
        self.mode_heads = nn.ModuleList([mlp([d, d, 1]) for _ in range(c.layers)])
        for head in self.waypoint_heads:
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)
        types = [0] * c.kmeans_modes + [1] * int(c.temporal_anchor)
        self.register_buffer("mode_type", torch.tensor(types, dtype=torch.long), persistent=False)

    def _positions(self, w: Tensor) -> Tensor:
        """Token positions (B, A, M * S, D) of waypoints w (B, A, M, T_f, 2) (detached)."""
        b, a, m, t_f, _ = w.shape
        wn = normalise_xy(w.detach(), self.config.xy_range)
        if self.step_embed is None:
            return self.query_pos(wn.reshape(b, a, m, 2 * t_f))
        return self.query_pos(wn).reshape(b, a, m * t_f, -1)

    def forward(self, det_feat: Tensor, det_centre: Tensor, anchors: Tensor,
                temporal: TemporalTokens | None = None, det_valid: Tensor | None = None,
                mode_types: Tensor | None = None, lanes: MapTokens | None = None, n_nearest: int = 16
                ) -> ForecastOutput:
        """det_feat H_det (B, A, D_det); det_centre (B, A, 2+) metres (x, y used, detached); anchors
        (B, A, M, T_f, 2) (``anchors.forecast_anchors``, detached); temporal: the K * T_h temporal tokens
        (feat (B, n, D) forecast features, centre (B, n, 3), valid (B, n)) or None (no memory: no temporal CA);
        det_valid (B, A) bool or None (False: not a key of the detection CA); mode_types (M',) long, 0 k-means
        / 1 temporal anchor, the modes' types when they are not the config's M (forecast denoising decodes one
        temporal-type mode per agent); lanes: the encoded lane nodes (``map_encoder.MapTokens``, B x V) when the
        decoder was built with ``use_map``: each agent attends to its ``n_nearest`` nodes of nearest centroid
        (keys Linear(F_M) + PE(centroid), values Linear(F_M)). Returns ``ForecastOutput``."""
        c = self.config
        b, a = det_feat.shape[:2]
        types = self.mode_type if mode_types is None else mode_types.to(self.mode_type.device)
        m, t_f, s = types.shape[0], c.future_steps, c.steps_per_query
        if det_feat.shape[-1] != c.det_width:
            raise DataError(f"forecast decoder: H_det has width {det_feat.shape[-1]}, the config det_width "
                            f"{c.det_width}")
        if tuple(anchors.shape) != (b, a, m, t_f, 2):
            raise DataError(f"forecast decoder: anchors must be {(b, a, m, t_f, 2)}, got {tuple(anchors.shape)}")
        centre = det_centre[..., :2].detach()
        content = self.type_embed(types)[:, None, :]                                    # (M, 1, D)
        if self.step_embed is not None:
            content = content + self.step_embed.weight[None]                             # (M, T_f, D)
        h = content.reshape(1, 1, m * s, -1).expand(b, a, m * s, -1)
        if self.det_query is not None:
            h = h + self.det_query(det_feat)[:, :, None]
        det_values = self.det_proj(det_feat)
        det = (det_values + self.det_pos(normalise_xy(centre, c.xy_range)), det_values,
               None if det_valid is None else ~det_valid)
        tem = None
        if temporal is not None:
            values = self.temporal_proj(temporal.feat)
            keys = values + self.temporal_pos(normalise_xy(temporal.centre[..., :2], c.xy_range))
            tem = (keys, values, ~temporal.valid)
        lane_kv = None
        if self.use_map and lanes is not None and self.map_proj is not None and self.map_pos is not None:
            index, ok = nearest_map_nodes(centre, lanes, n_nearest)                       # (B, A, n)
            values = self.map_proj(lanes.features)                                        # (B, V, D)
            keys = values + self.map_pos(normalise_xy(lanes.centroid, c.xy_range))

            def take(x: Tensor) -> Tensor:
                flat = index.reshape(b, -1)
                return torch.gather(x, 1, flat[..., None].expand(-1, -1, x.shape[-1])).reshape(*index.shape, -1)

            lane_kv = (take(keys), take(values), ~ok)
        w = anchors.detach()
        all_w, all_logits = [], []
        for layer, wp_head, mode_head in zip(self.layers, self.waypoint_heads, self.mode_heads):
            h = layer(h, self._positions(w), tem, det, lane_kv)
            tokens = h.reshape(b, a, m, s, -1)
            delta = wp_head(tokens).reshape(b, a, m, t_f, 2)
            w = w.detach() + delta
            all_w.append(w)
            all_logits.append(mode_head(tokens.mean(3)).squeeze(-1))
        features = tokens.expand(b, a, m, t_f, tokens.shape[-1]) if s == 1 else tokens
        return ForecastOutput(waypoints=torch.stack(all_w, 1), logits=torch.stack(all_logits, 1), features=features,
                              anchors=anchors.detach(), centre=centre)
