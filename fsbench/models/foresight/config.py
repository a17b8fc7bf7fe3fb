"""Frozen configuration of the ForeSight pieces (docs/foresight.md parts B, E).

Defaults are the paper's (StreamPETR 428-query config): K = 128 temporal queries, T_h = 4 history
frames, T_f = 12 future steps of 0.5 s at 2 Hz keyframes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from fsbench.errors import ConfigError

TEMPORAL_SELECT = ("all_frames", "last_frame")
"""``all_frames``: top-K over all K*T_h forecast-to-now candidates (paper); ``last_frame``: only the
newest entry's K queries (StreamPETR's ``memory[:, :K]``)."""

MEMORY_LOGITS = ("stored", "decayed")
"""How a memory query's anchor logits start (``query_init: tokens``): its stored logits, or shifted so that
their highest sigmoid is the token's decayed score (Sparse4D's confidence decay carried into the logits)."""

CLS_TARGETS = ("hard", "quality")
"""The classification target of a matched query: ``hard`` 1 at its GT class (focal loss, StreamPETR);
``quality`` the fraction of nuScenes' centre-distance thresholds its centre meets (quality focal loss, GFL)."""

QUALITY_THRESHOLDS_M = (0.5, 1.0, 2.0, 4.0)
"""The centre-distance thresholds of nuScenes detection AP; ``quality`` targets average their hits."""

BOX_CODE_SIZE = 10
"""(cx, cy, cz, log w, log l, log h, sin yaw, cos yaw, vx, vy), StreamPETR's ``normalize_bbox``."""


def _positive(name: str, value: float, hint: str) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a finite number > 0 ({hint}), got {value!r}")


def _non_negative(name: str, value: float, hint: str) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ConfigError(f"{name} must be a finite number >= 0 ({hint}), got {value!r}")


@dataclasses.dataclass(frozen=True)
class MemoryConfig:
    """The joint streaming memory queue (docs/foresight.md B).

    An entry of age a (1 = previous frame) serves the current frame with its forecast step
    tau_a = a * frame_dt_s / step_dt_s, invalid when tau_a > future_steps; its score decays to
    score * conf_decay ** (a - 1). The queue resets when the gap to the previous frame exceeds
    max_gap_s.
    """

    history_frames: int = 4          # T_h (0: no memory, the 1-frame ablation)
    temporal_queries: int = 128      # K, queries pushed per frame and selected per frame
    future_steps: int = 12           # T_f
    step_dt_s: float = 0.5           # seconds between forecast steps
    frame_dt_s: float = 0.5          # seconds between model frames (2 Hz keyframes)
    conf_decay: float = 0.6          # gamma (Sparse4D confidence_decay); 1 disables the decay
    max_gap_s: float = 2.0           # Sparse4D max_time_interval
    temporal_select: str = "all_frames"
    static_min_disp_m: float = 0.1   # below this tangent length the stored yaw is kept

    def __post_init__(self) -> None:
        for name, lo in (("history_frames", 0), ("temporal_queries", 1), ("future_steps", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < lo:
                raise ConfigError(f"{name} must be an integer >= {lo}, got {value!r}")
        _positive("step_dt_s", self.step_dt_s, "0.5 for nuScenes forecasts")
        _positive("frame_dt_s", self.frame_dt_s, "0.5 for 2 Hz keyframes")
        _positive("max_gap_s", self.max_gap_s, "the paper's code uses 2")
        _non_negative("static_min_disp_m", self.static_min_disp_m, "0.1 by default")
        if not (isinstance(self.conf_decay, (int, float)) and 0 < self.conf_decay <= 1):
            raise ConfigError(f"conf_decay must be in (0, 1] (0.6 as Sparse4D; 1 disables the decay), "
                              f"got {self.conf_decay!r}")
        if self.temporal_select not in TEMPORAL_SELECT:
            raise ConfigError(f"temporal_select must be one of {', '.join(TEMPORAL_SELECT)}, "
                              f"got {self.temporal_select!r}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Training losses and targets (docs/foresight.md E; StreamPETR 428q config and UniAD TrajLoss weights).

    L = lambda_det * L_det + lambda_forecast * L_forecast, with
    L_det = cls_weight * focal + l1_weight * L1(code_weights) and
    (``cls_target`` ``quality``: quality focal loss with exponent focal_gamma in place of the focal term)
    L_forecast = forecast_ce_weight * CE + forecast_ade_weight * ADE + forecast_fde_weight * FDE.
    The Hungarian cost is match_cls_cost * FocalLossCost + match_l1_cost * L1 over the first 8 code
    values (StreamPETR HungarianAssigner3D).
    """

    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    cls_weight: float = 2.0
    l1_weight: float = 0.25
    code_weights: tuple[float, ...] = (2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    match_cls_cost: float = 2.0
    match_l1_cost: float = 0.25
    lambda_det: float = 1.0
    lambda_forecast: float = 2.0
    assign_radius_m: float = 2.0
    forecast_ce_weight: float = 0.5
    forecast_ade_weight: float = 0.5
    forecast_fde_weight: float = 0.25
    cls_target: str = "hard"

    def __post_init__(self) -> None:
        if self.cls_target not in CLS_TARGETS:
            raise ConfigError(f"cls_target must be one of {', '.join(CLS_TARGETS)} (hard: StreamPETR's focal loss; "
                              f"quality: GFL's quality focal loss on the centre-distance quality), "
                              f"got {self.cls_target!r}")
        if not (isinstance(self.focal_alpha, (int, float)) and 0 <= self.focal_alpha <= 1):
            raise ConfigError(f"focal_alpha must be in [0, 1] (0.25 by default), got {self.focal_alpha!r}")
        _non_negative("focal_gamma", self.focal_gamma, "2 by default")
        codes = tuple(self.code_weights)
        if len(codes) != BOX_CODE_SIZE:
            raise ConfigError(f"code_weights must hold {BOX_CODE_SIZE} values (x y z log-w log-l log-h sin cos "
                              f"vx vy), got {len(codes)}")
        for i, w in enumerate(codes):
            _non_negative(f"code_weights[{i}]", w, "a weight of the box code")
        object.__setattr__(self, "code_weights", tuple(float(w) for w in codes))
        for name in ("cls_weight", "l1_weight", "match_cls_cost", "match_l1_cost", "lambda_det",
                     "lambda_forecast", "forecast_ce_weight", "forecast_ade_weight", "forecast_fde_weight"):
            _non_negative(name, getattr(self, name), "a loss weight; 0 switches the term off")
        _positive("assign_radius_m", self.assign_radius_m, "the paper's forecast targets use 2 m")

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["code_weights"] = list(self.code_weights)
        return out


# ---- detection decoder


QUERY_INITS = ("learned", "tokens")


@dataclasses.dataclass(frozen=True)
class DetectionDecoderConfig:
    """The forecast-aware detection decoder and the perception-token scene encoder (docs/foresight.md A.1, C).

    Defaults are the paper's: D = 256, 8 heads, FFN 2048, dropout 0.1, 6 layers, N = 300 detection
    queries, K = 128 temporal queries, 10 classes, nuScenes range [-51.2, -51.2, -5, 51.2, 51.2, 3] m.
    ``pe_freqs`` F frequencies per axis give 2F sine channels per axis (F = D / 4: 3 x 128 = 384 at
    D = 256, StreamPETR ``pos2posemb3d``). The CPU preset of docs/foresight.md G is D = 128, 4 heads, FFN 512,
    3 layers, N = 64, K = 32, range [-40, -40, -3, 40, 40, 3].
    """

    width: int = 256                 # D
    heads: int = 8
    ffn: int = 2048
    dropout: float = 0.1             # on every residual branch and inside the FFN
    attn_dropout: float = 0.1        # on the attention weights (mmcv attn_drop); 0 halves a CPU step's attention
    layers: int = 6                  # L
    queries: int = 300               # N
    temporal_queries: int = 128      # K (0: all queries spatial)
    classes: int = 10                # C
    pc_range: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    pe_freqs: int = 64               # F
    cls_prior: float = 0.01          # initial sigmoid of the classification bias (mmdet bias_init_with_prob)
    query_init: str = "learned"      # learned (N learnable reference points) | tokens (top-N scene tokens)
    memory_logits: str = "stored"    # tokens: a memory query's anchor logits, stored | decayed (by its age)

    def __post_init__(self) -> None:
        if self.query_init not in QUERY_INITS:
            raise ConfigError(f"query_init must be one of {', '.join(QUERY_INITS)} (learned: the paper's N "
                              f"learnable reference points; tokens: the N most confident scene tokens), got "
                              f"{self.query_init!r}")
        if self.memory_logits not in MEMORY_LOGITS:
            raise ConfigError(f"memory_logits must be one of {', '.join(MEMORY_LOGITS)} (stored: a memory query "
                              f"starts at its stored logits; decayed: shifted to its decayed score), got "
                              f"{self.memory_logits!r}")
        for name, lo in (("width", 1), ("heads", 1), ("ffn", 1), ("layers", 1), ("queries", 1),
                         ("temporal_queries", 0), ("classes", 1), ("pe_freqs", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < lo:
                raise ConfigError(f"{name} must be an integer >= {lo}, got {value!r}")
        if self.width % self.heads:
            raise ConfigError(f"width must be a multiple of heads (256 / 8 in the paper), got {self.width} / "
                              f"{self.heads}")
        for name in ("dropout", "attn_dropout"):
            if not (isinstance(getattr(self, name), (int, float)) and 0 <= getattr(self, name) < 1):
                raise ConfigError(f"{name} must be in [0, 1) (0.1 by default), got {getattr(self, name)!r}")
        if not (isinstance(self.cls_prior, (int, float)) and 0 < self.cls_prior < 1):
            raise ConfigError(f"cls_prior must be in (0, 1) (0.01 by default), got {self.cls_prior!r}")
        rng = tuple(self.pc_range)
        if len(rng) != 6 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in rng):
            raise ConfigError(f"pc_range must be 6 finite numbers [x0, y0, z0, x1, y1, z1] in metres, got {rng!r}")
        if not all(rng[i] < rng[i + 3] for i in range(3)):
            raise ConfigError(f"pc_range must have x0 < x1, y0 < y1, z0 < z1, got {rng!r}")
        object.__setattr__(self, "pc_range", tuple(float(v) for v in rng))

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["pc_range"] = list(self.pc_range)
        return out


# ---- forecast decoder

FORECAST_QUERY = ("per_mode", "per_waypoint")
"""``per_mode``: one query per (agent, mode), the waypoint head outputs all T_f steps (JDMP layout,
the CPU preset); ``per_waypoint``: one query per (agent, mode, step) (the paper)."""


@dataclasses.dataclass(frozen=True)
class ForecastDecoderConfig:
    """The forecast decoder (docs/foresight.md D, G). Defaults are the paper's sizes (D = 256, 8 heads, FFN 2048,
    3 layers, M = 5 k-means modes + 1 temporal-anchor mode, T_f = 12, per-waypoint queries);
    ``small()`` is the CPU preset of docs/foresight.md G (D = 128, 4 heads, FFN 512, 2 layers, per-mode).

    Query positions are MLP(sine PE(w_bar)) of the waypoints normalised to ``xy_range`` (x_min, y_min,
    x_max, y_max): per waypoint with ``waypoint_pe_freqs`` per coordinate, or (per_mode) of the T_f
    waypoints flattened with ``mode_pe_freqs`` per coordinate.
    """

    width: int = 256                 # D
    heads: int = 8
    ffn: int = 2048
    dropout: float = 0.1             # on every residual branch and inside the FFN
    attn_dropout: float = 0.1        # on the attention weights
    layers: int = 3
    modes: int = 6                   # M = kmeans_modes + temporal_anchor
    kmeans_modes: int = 5            # M_km
    future_steps: int = 12           # T_f
    step_dt_s: float = 0.5
    query_layout: str = "per_waypoint"
    temporal_anchor: bool = True
    det_width: int = 256             # width of H_det
    add_det_feature: bool = True     # fq_add_det_feature: + Linear(H_det)
    xy_range: tuple[float, float, float, float] = (-51.2, -51.2, 51.2, 51.2)
    waypoint_pe_freqs: int = 64
    mode_pe_freqs: int = 8

    def __post_init__(self) -> None:
        for name, lo in (("width", 1), ("heads", 1), ("ffn", 1), ("layers", 1), ("modes", 1), ("kmeans_modes", 0),
                         ("future_steps", 1), ("det_width", 1), ("waypoint_pe_freqs", 1), ("mode_pe_freqs", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < lo:
                raise ConfigError(f"forecast decoder {name} must be an integer >= {lo}, got {value!r}")
        if self.width % self.heads:
            raise ConfigError(f"forecast decoder width ({self.width}) must be a multiple of heads ({self.heads})")
        for name in ("dropout", "attn_dropout"):
            if not (isinstance(getattr(self, name), (int, float)) and 0 <= getattr(self, name) < 1):
                raise ConfigError(f"forecast decoder {name} must be in [0, 1), got {getattr(self, name)!r}")
        _positive("step_dt_s", self.step_dt_s, "0.5 for nuScenes forecasts")
        if self.query_layout not in FORECAST_QUERY:
            raise ConfigError(f"forecast decoder query_layout must be one of {', '.join(FORECAST_QUERY)}, "
                              f"got {self.query_layout!r}")
        for name in ("temporal_anchor", "add_det_feature"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"forecast decoder {name} must be true or false, got {getattr(self, name)!r}")
        expected = self.kmeans_modes + int(self.temporal_anchor)
        if self.modes != expected:
            raise ConfigError(f"forecast decoder modes ({self.modes}) must equal kmeans_modes ({self.kmeans_modes}) "
                              f"+ {int(self.temporal_anchor)} (temporal_anchor={self.temporal_anchor})")
        box = tuple(self.xy_range)
        if len(box) != 4 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in box) \
                or not (box[0] < box[2] and box[1] < box[3]):
            raise ConfigError(f"forecast decoder xy_range must be (x_min, y_min, x_max, y_max) with min < max, "
                              f"got {self.xy_range!r}")
        object.__setattr__(self, "xy_range", tuple(float(v) for v in box))

    @property
    def steps_per_query(self) -> int:
        """Tokens per (agent, mode): 1 (per_mode) or T_f (per_waypoint)."""
        return 1 if self.query_layout == "per_mode" else self.future_steps

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["xy_range"] = list(self.xy_range)
        return out


# ---- denoising


@dataclasses.dataclass(frozen=True)
class DenoisingConfig:
    """Detection denoising groups in training (docs/foresight.md E "Detection DN", StreamPETR ``prepare_for_dn``).

    Each group holds one noised copy of every GT box of the frame: its centre moves by
    u * (w, l, h) / 2 * ``noise`` with u ~ U(-1, 1)^3 (box axes taken along x, y, z of the ego frame as
    StreamPETR does), and a copy with |u|_2 > ``split`` is labelled background. The number of groups of a
    batch is min(``det_groups``, max(1, ``max_queries`` // G)) for G the most GT boxes of one frame
    (StreamPETR's min(scalar, num_query // max(known_num))); ``det_groups`` 0 turns denoising off. DN
    queries are used in training only and never reach memory or the run; their loss is the detection
    loss (focal + L1) against their own GT, times ``weight``.

    ``forecast`` (docs/foresight.md E "Forecast DN"): every positive copy also decodes one temporal-type forecast mode
    whose anchor is its GT's future displacement plus U(-forecast_noise_m, forecast_noise_m) per step and
    coordinate, placed at the copy's final-layer centre; its loss is the ADE to that displacement, times
    ``forecast_weight``, inside L_forecast. Each group decodes apart (a batch row of its own).
    """

    det_groups: int = 10
    noise: float = 1.0
    split: float = 0.75
    max_queries: int = 300
    weight: float = 1.0
    forecast: bool = True
    forecast_noise_m: float = 0.5
    forecast_weight: float = 1.0

    def __post_init__(self) -> None:
        for name, lo in (("det_groups", 0), ("max_queries", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < lo:
                raise ConfigError(f"dn.{name} must be an integer >= {lo} (det_groups 0 turns denoising off), "
                                  f"got {value!r}")
        _non_negative("dn.noise", self.noise, "1.0: a centre moves up to half the box size")
        _positive("dn.split", self.split, "0.75: copies with |u| above it are background")
        _non_negative("dn.weight", self.weight, "1.0 in StreamPETR")
        if not isinstance(self.forecast, bool):
            raise ConfigError(f"dn.forecast must be true or false, got {self.forecast!r}")
        _non_negative("dn.forecast_noise_m", self.forecast_noise_m, "0.5 m per step, as SparseDrive's dn_pred_noise")
        _non_negative("dn.forecast_weight", self.forecast_weight, "1.0")

    @property
    def enabled(self) -> bool:
        return self.det_groups > 0

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ---- map


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """The HD-map branch of the forecast decoder (docs/foresight.md part D; ablation row "full"
    of part G). ``enabled`` false: no map input, no map cross-attention. ``nodes`` V lane
    nodes nearest the ego per frame (``fsbench.map.query.nearest_nodes``), each cut to its first
    ``poses_per_node`` poses; every agent's tokens attend to the ``n_nearest`` nodes of nearest centroid;
    ``gru_hidden`` the pose GRU's width; ``gat_layers`` graph-attention layers over successor and proximal
    edges. Needs WORK/gt/map (``fsbench build-gt`` writes it where the dataroot has maps/expansion)."""

    enabled: bool = False
    nodes: int = 64
    poses_per_node: int = 20
    n_nearest: int = 16
    gru_hidden: int = 64
    gat_layers: int = 2

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"map.enabled must be true or false, got {self.enabled!r}")
        for name in ("nodes", "poses_per_node", "n_nearest", "gru_hidden"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"map.{name} must be an integer >= 1, got {value!r}")
        if isinstance(self.gat_layers, bool) or not isinstance(self.gat_layers, int) or self.gat_layers < 0:
            raise ConfigError(f"map.gat_layers must be an integer >= 0, got {self.gat_layers!r}")
        if self.n_nearest > self.nodes:
            raise ConfigError(f"map.n_nearest ({self.n_nearest}) must be at most map.nodes ({self.nodes})")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
