"""The ForeSight model assembled from its modules (docs/foresight.md parts A, B, G, H).

One ``forward`` call is one frame of B streams: memory pre-update (resets, Eq. 1) -> the K*T_h
forecast-to-now tokens and their top-K -> detection decoder -> forecast anchors from the final-layer
boxes (argmax class, yaw = atan2(sin, cos), velocity) -> forecast decoder -> push of the top-K outputs
by detection score (best mode's features and waypoints, detached; the DP ablation ``propagation: direct_*``
pushes the detection features and the box extrapolation instead, with the forecast decoder on or off).
Shapes: B batch, L / L_f detection / forecast layers, Q = A = N + K queries (agents), C classes, M modes,
T_f steps, D width.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

import fsbench.presets as presets
from fsbench.errors import ConfigError, DataError
from fsbench.models.foresight.anchors import (
    constant_velocity,
    forecast_anchors,
    source_forecasts,
)
from fsbench.models.foresight.augment import ImageAugConfig
from fsbench.models.foresight.config import (
    DenoisingConfig,
    DetectionDecoderConfig,
    ForecastDecoderConfig,
    LossConfig,
    MapConfig,
    MemoryConfig,
)
from fsbench.models.foresight.denoising import DenoisingQueries
from fsbench.models.foresight.detection_decoder import DetectionDecoder, DetectionOutput
from fsbench.models.foresight.forecast_decoder import ForecastDecoder, ForecastOutput
from fsbench.models.foresight.image_encoder import CameraFrame, ImageEncoderConfig, ImageSceneEncoder
from fsbench.models.foresight.map_encoder import MapEncoder, MapInput, MapTokens
from fsbench.models.foresight.memory import MemoryEntry, StreamingMemory, TemporalTokens
from fsbench.models.foresight.scene_encoder import (
    PerceptionFrame,
    PerceptionTokenEncoder,
    SceneTokens,
)

PROPAGATION = ("none", "direct_static", "direct_velocity", "forecast")
"""``none``: no memory (every temporal slot takes its learnable first-frame query, no temporal CA);
``forecast``: the joint streaming memory of docs/foresight.md B (best-mode forecast features and waypoints);
``direct_static`` / ``direct_velocity``: the DP ablation (StreamPETR-like direct propagation, docs/foresight.md B
"DP ablation", G): the entry holds the final detection-layer feature of each kept query (the same at every
step) and its box extrapolated at constant position / constant velocity (``direct_waypoints``), and a
temporal token's yaw and velocity are the stored box's (``forecast_to_now(box_motion=True)``). Works with
the forecast decoder off (Table 3 "4-frame DP") or on (Table 6 "Constant Pos."; the temporal-anchor mode
then shifts the extrapolation, i.e. stationary / constant stored velocity)."""

DIRECT = ("direct_static", "direct_velocity")
"""The direct-propagation (DP) values of ``propagation``."""

SCENE_ENCODERS = ("boxes", "images")
"""``boxes``: perception tokens of an upstream detector (``PerceptionTokenEncoder``); ``images``: the six camera
images through ``ImageSceneEncoder`` (PETR position-aware features), with ``query_init: learned``."""

SECTIONS = {"memory": MemoryConfig, "detection": DetectionDecoderConfig, "forecast": ForecastDecoderConfig,
            "loss": LossConfig, "dn": DenoisingConfig, "map": MapConfig}


@dataclasses.dataclass(frozen=True)
class ForeSightConfig:
    """The whole model: the six sub-configs (``dn``: training-time denoising; ``map``: the HD-map branch)
    plus the ablation switches of docs/foresight.md G.

    ``propagation`` none | direct_static | direct_velocity | forecast (``PROPAGATION``); ``forecast_enabled``
    (JSON ``forecast.enabled``; false: detection only, with propagation none or direct_*; propagation
    forecast needs it true); ``temporal_select`` is ``memory.temporal_select``. Every propagation but none
    uses the memory and needs memory.history_frames >= 1. The shared sizes must agree: K
    (detection.temporal_queries = memory.temporal_queries with memory), T_f and the step (forecast = memory,
    with forecast enabled), D (forecast.width = forecast.det_width = detection.width, since the stored
    forecast features become detection query content; the memory width is detection.width).
    """

    memory: MemoryConfig = dataclasses.field(default_factory=MemoryConfig)
    detection: DetectionDecoderConfig = dataclasses.field(default_factory=DetectionDecoderConfig)
    forecast: ForecastDecoderConfig = dataclasses.field(default_factory=ForecastDecoderConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    dn: DenoisingConfig = dataclasses.field(default_factory=DenoisingConfig)
    map: MapConfig = dataclasses.field(default_factory=MapConfig)
    propagation: str = "forecast"
    forecast_enabled: bool = True
    name: str = "custom"
    scene_encoder: str = "boxes"
    image: ImageEncoderConfig | None = None
    augment: ImageAugConfig | None = None

    def __post_init__(self) -> None:
        m, d, f = self.memory, self.detection, self.forecast
        if self.scene_encoder not in SCENE_ENCODERS:
            raise ConfigError(f"scene_encoder must be one of {', '.join(SCENE_ENCODERS)}, got {self.scene_encoder!r}")
        if self.scene_encoder == "boxes" and (self.image is not None or self.augment is not None):
            raise ConfigError("image / augment sections need scene_encoder images (or drop them for the box path)")
        if self.scene_encoder == "images":
            if self.image is None:
                object.__setattr__(self, "image", ImageEncoderConfig(width=d.width))
            if self.augment is None:
                object.__setattr__(self, "augment", ImageAugConfig())
            if d.query_init != "learned":
                raise ConfigError("scene_encoder images needs detection.query_init learned (image tokens are no "
                                  "boxes to start queries from)")
            if self.image is not None and self.image.width != d.width:
                raise ConfigError(f"image.width ({self.image.width}) must equal detection.width ({d.width})")
        if self.propagation not in PROPAGATION:
            raise ConfigError(f"propagation must be one of {', '.join(PROPAGATION)}, got {self.propagation!r}")
        if not isinstance(self.forecast_enabled, bool):
            raise ConfigError(f"forecast.enabled must be true or false, got {self.forecast_enabled!r}")
        if self.map.enabled and not self.forecast_enabled:
            raise ConfigError("map.enabled needs forecast.enabled true (the map feeds the forecast decoder)")
        if self.propagation == "forecast" and not self.forecast_enabled:
            raise ConfigError("propagation forecast needs forecast.enabled true (or set propagation none, "
                              "direct_static or direct_velocity)")
        if self.propagation != "none":
            if m.history_frames == 0:
                raise ConfigError(f"propagation {self.propagation} needs memory.history_frames >= 1 "
                                  "(or set propagation none)")
            if d.temporal_queries != m.temporal_queries:
                raise ConfigError(f"detection.temporal_queries ({d.temporal_queries}) must equal "
                                  f"memory.temporal_queries ({m.temporal_queries}) with propagation "
                                  f"{self.propagation}: set both to the same K")
        if self.forecast_enabled:
            if f.future_steps != m.future_steps or f.step_dt_s != m.step_dt_s:
                raise ConfigError(f"forecast.future_steps / step_dt_s ({f.future_steps}, {f.step_dt_s}) must equal "
                                  f"memory's ({m.future_steps}, {m.step_dt_s})")
            if not (f.width == f.det_width == d.width):
                raise ConfigError(f"forecast.width ({f.width}) and forecast.det_width ({f.det_width}) must equal "
                                  f"detection.width ({d.width})")

    @property
    def temporal_select(self) -> str:
        return self.memory.temporal_select

    @property
    def uses_memory(self) -> bool:
        """True for every propagation but none."""
        return self.propagation != "none"

    @property
    def direct(self) -> bool:
        """The DP ablation (``propagation`` direct_static | direct_velocity)."""
        return self.propagation in DIRECT

    def to_json(self) -> dict[str, Any]:
        forecast = {"enabled": self.forecast_enabled} | self.forecast.to_json()
        out = {"name": self.name, "propagation": self.propagation, "memory": self.memory.to_json(),
               "detection": self.detection.to_json(), "forecast": forecast, "loss": self.loss.to_json(),
               "dn": self.dn.to_json(), "map": self.map.to_json()}
        if self.scene_encoder == "images" and self.image is not None and self.augment is not None:
            # the box path's JSON stays as it was: the image keys appear only for an image model
            out |= {"scene_encoder": self.scene_encoder, "image": self.image.to_json(),
                    "augment": dataclasses.asdict(self.augment)}
        return out

    @classmethod
    def from_json(cls, raw: Any, source: str = "config") -> ForeSightConfig:
        """From a dict as ``to_json`` writes it; missing keys take the defaults, unknown keys are refused."""
        if not isinstance(raw, dict):
            raise ConfigError(f"{source}: expected a JSON object, got {type(raw).__name__}")
        known = {"name", "propagation", "scene_encoder", "image", "augment", *SECTIONS}
        unknown = sorted(set(raw) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
        values: dict[str, Any] = {k: raw[k] for k in ("name", "propagation", "scene_encoder") if k in raw}
        if "image" in raw:
            if not isinstance(raw["image"], dict):
                raise ConfigError(f"{source}: image must be a JSON object, got {type(raw['image']).__name__}")
            values["image"] = ImageEncoderConfig.from_json(raw["image"])
        if "augment" in raw:
            values["augment"] = presets.section("augment", ImageAugConfig, raw["augment"], source)
        for name, section in SECTIONS.items():
            part = dict(raw.get(name, {})) if isinstance(raw.get(name, {}), dict) else raw[name]
            if name == "forecast" and isinstance(part, dict) and "enabled" in part:
                values["forecast_enabled"] = part.pop("enabled")
            values[name] = presets.section(name, section, part, source)
        return cls(**values)


def preset_names() -> list[str]:
    """Names of the shipped presets (``fsbench/models/foresight/presets/<name>.json``)."""
    return presets.preset_names("fsbench.models.foresight")


def load_preset(name_or_path: str | Path) -> ForeSightConfig:
    """A shipped preset by name (``foresight-small``, ``foresight-paper``) or a JSON file by path."""
    raw, source = presets.read_preset("fsbench.models.foresight", name_or_path, "ForeSight")
    return ForeSightConfig.from_json(raw, source)


# ----------------------------------------------------------------------------------------------
# Pure glue


def box_geometry(code: Tensor, logits: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Detached agent geometry from final-layer box codes (B, A, 10) and logits (B, A, C):
    centre (B, A, 3), yaw = atan2(sin, cos) (B, A), class = argmax logit (B, A) long, velocity (B, A, 2),
    score = max sigmoid (B, A)."""
    code, logits = code.detach(), logits.detach()
    return (code[..., :3], torch.atan2(code[..., 6], code[..., 7]), logits.argmax(-1), code[..., 8:10],
            logits.sigmoid().amax(-1))


def memory_entry(code: Tensor, logits: Tensor, feat: Tensor, waypoints: Tensor, k: int) -> MemoryEntry:
    """The K outputs with the highest score (max sigmoid of logits; stable on ties) as a memory entry.

    code (B, A, 10) final boxes, logits (B, A, C), feat (B, A, T_f, D) best-mode features, waypoints
    (B, A, T_f, 2) best-mode waypoints. traj = [centre; (waypoint, z)] (B, K, T_f+1, 3); box =
    (exp log-size, sin yaw, cos yaw, v) (B, K, 7) with yaw = atan2(sin, cos). Detached."""
    centre, yaw, _, velocity, score = box_geometry(code, logits)
    index = torch.sort(score, dim=1, descending=True, stable=True).indices[:, :k]        # (B, K)

    def take(x: Tensor) -> Tensor:
        idx = index.view(index.shape + (1,) * (x.ndim - 2)).expand(index.shape + x.shape[2:])
        return torch.gather(x.detach(), 1, idx)

    z = centre[..., None, 2:3].expand(-1, -1, waypoints.shape[2], 1)
    traj = torch.cat([centre[:, :, None], torch.cat([waypoints.detach(), z], -1)], 2)
    box = torch.cat([code.detach()[..., 3:6].exp(), yaw.sin()[..., None], yaw.cos()[..., None], velocity], -1)
    kept_score = take(score)
    return MemoryEntry(feat=take(feat), traj=take(traj), box=take(box), cls=take(logits.detach()), score=kept_score,
                       valid=torch.ones_like(kept_score, dtype=torch.bool))


def direct_waypoints(centre: Tensor, velocity: Tensor, steps: int, step_dt_s: float, moving: bool) -> Tensor:
    """The DP ablation's stored trajectory (B, A, T_f, 2) for tau = 1 .. T_f: the box extrapolated from its
    centre (B, A, 2) at constant position (``moving`` False, direct_static: every step = centre) or constant
    velocity (``moving`` True, direct_velocity: centre + v tau step_dt_s, velocity (B, A, 2) m/s). Detached."""
    centre, velocity = centre.detach(), velocity.detach()
    disp = (constant_velocity(velocity, steps, step_dt_s) if moving
            else centre.new_zeros(centre.shape[:-1] + (steps, 2)))
    return centre[..., None, :] + disp


def direct_entry(code: Tensor, logits: Tensor, features: Tensor, k: int, steps: int, step_dt_s: float,
                 moving: bool) -> MemoryEntry:
    """The DP ablation's memory entry: ``memory_entry`` of the top-K by score with feat = the final
    detection-layer features (B, A, D) broadcast to every step (B, A, T_f, D) and waypoints =
    ``direct_waypoints`` of the decoded centre and velocity (z stays the centre's). code (B, A, 10),
    logits (B, A, C). Detached."""
    centre, _, _, velocity, _ = box_geometry(code, logits)
    feat = features.detach()[:, :, None].expand(-1, -1, steps, -1)
    return memory_entry(code, logits, feat, direct_waypoints(centre[..., :2], velocity, steps, step_dt_s, moving), k)


def forecast_denoising(decoder: ForecastDecoder, feat: Tensor, boxes: Tensor, valid: Tensor, anchor_disp: Tensor,
                       groups: int, temporal: TemporalTokens | None, lanes: MapTokens | None = None,
                       n_nearest: int = 16) -> tuple[Tensor, Tensor]:
    """Forecast denoising (docs/foresight.md E): the n = R * P denoising queries' features (B, n, D), final boxes
    (B, n, 10), valid (B, n) and anchor displacements (B, n, T_f, 2) (GT displacement + noise) -> waypoints
    (B, L_f, n, T_f, 2) of one temporal-type mode anchored at centre + anchor_disp, and the centres (B, n, 2)
    (detached). Group r of batch row i decodes as batch row i * R + r, so groups see neither each other nor
    the matching agents; the temporal tokens are every group's."""
    b, n, t_f = valid.shape[0], valid.shape[1], anchor_disp.shape[2]
    r, p = groups, n // groups
    centre = boxes[..., :2].detach()
    anchors = (centre[:, :, None] + anchor_disp)[:, :, None]                              # (B, n, 1, T_f, 2)
    rep = None if temporal is None else TemporalTokens(
        *(getattr(temporal, f.name).repeat_interleave(r, 0) for f in dataclasses.fields(TemporalTokens)))
    lanes_rep = None if lanes is None else MapTokens(
        *(getattr(lanes, f.name).repeat_interleave(r, 0) for f in dataclasses.fields(MapTokens)))
    fc = decoder(feat.reshape(b * r, p, -1), centre.reshape(b * r, p, 2), anchors.reshape(b * r, p, 1, t_f, 2), rep,
                 valid.reshape(b * r, p), mode_types=torch.ones(1, dtype=torch.long, device=feat.device),
                 lanes=lanes_rep, n_nearest=n_nearest)
    layers = fc.waypoints.shape[1]
    wp = fc.waypoints[:, :, :, 0].reshape(b, r, layers, p, t_f, 2).transpose(1, 2).reshape(b, layers, n, t_f, 2)
    return wp, centre


def box_denoising_tokens(dn: DenoisingQueries, width: int, dtype: torch.dtype) -> SceneTokens:
    """The denoising queries of an image model as ``SceneTokens``: zero content (B, n, D), positions (B, n, 3)
    the noised GT centres (0 where padding), valid (B, n). As StreamPETR builds its denoising queries from noised
    GT boxes: the decoder's query position encoder embeds their reference points (``query_init: learned``); the
    image encoder never sees them."""
    keep = dn.valid[..., None]
    centre = torch.where(keep, dn.boxes[..., :3], torch.zeros((), dtype=dn.boxes.dtype, device=dn.boxes.device))
    tokens = torch.zeros(dn.valid.shape + (width,), dtype=dtype, device=dn.valid.device)
    return SceneTokens(tokens=tokens, positions=centre.to(dtype), valid=dn.valid)


# ----------------------------------------------------------------------------------------------
# The model


@dataclasses.dataclass(frozen=True)
class ForeSightOutput:
    """One frame's outputs.

    boxes (B, L, Q, 10) box codes in metres and logits (B, L, Q, C) of every detection layer; waypoints
    (B, L_f, A, M, T_f, 2) absolute (ego frame) and mode_logits (B, L_f, A, M) of every forecast layer
    (None with forecast disabled); centre (B, A, 3) the detached final-layer centres; anchors
    (B, A, M, T_f, 2) or None; reset (B,) bool the slots whose memory was reset this frame;
    detection / forecast the decoders' full outputs; dn_waypoints (B, L_f, n, T_f, 2) absolute and dn_centre
    (B, n, 2) the forecast-denoising mode of the n denoising queries and their final centres (training with
    ``dn.forecast`` only, else None).
    """

    boxes: Tensor
    logits: Tensor
    waypoints: Tensor | None
    mode_logits: Tensor | None
    centre: Tensor
    anchors: Tensor | None
    reset: Tensor
    detection: DetectionOutput
    forecast: ForecastOutput | None
    dn_waypoints: Tensor | None = None
    dn_centre: Tensor | None = None

    @property
    def final_boxes(self) -> Tensor:
        return self.boxes[:, -1]

    @property
    def final_logits(self) -> Tensor:
        return self.logits[:, -1]

    @property
    def scores(self) -> Tensor:
        """Confidence (B, Q) = max sigmoid of the final logits."""
        return self.logits[:, -1].sigmoid().amax(-1)

    @property
    def final_waypoints(self) -> Tensor | None:
        return None if self.waypoints is None else self.waypoints[:, -1]

    @property
    def final_mode_logits(self) -> Tensor | None:
        return None if self.mode_logits is None else self.mode_logits[:, -1]


class ForeSight(nn.Module):
    """ForeSight on perception tokens or camera images (``scene_encoder``; docs/foresight.md A-D, "Training from
    images"), streaming: the memory lives in the module.

    ``anchors`` is the per-class k-means table (C, M_km, T_f, 2) (``anchors.class_anchor_table``), kept
    as a non-persistent buffer (checkpoints store it apart, docs/foresight.md H); None only with forecast disabled.
    ``reset_memory()`` forgets every stream; a change of batch size starts a fresh memory. The memory
    (``StreamingMemory``, width detection.width) exists for every propagation but none; with the DP
    ablation (``propagation: direct_*``) it is filled with ``direct_entry`` and read with the stored box's
    yaw and velocity, with or without the forecast decoder; with the forecast decoder on, the temporal-anchor
    mode then shifts the stored extrapolation (constant position / velocity) as it shifts a forecast.
    """

    def __init__(self, config: ForeSightConfig, anchors: Tensor | None = None) -> None:
        super().__init__()
        self.config = c = config
        d = c.detection
        self.encoder: nn.Module
        if c.scene_encoder == "images" and c.image is not None:
            self.encoder = ImageSceneEncoder(c.image)
        else:
            self.encoder = PerceptionTokenEncoder(d.width, d.classes, d.pc_range, d.pe_freqs)
        self.detection = DetectionDecoder(d)
        self.forecast = ForecastDecoder(c.forecast, use_map=c.map.enabled) if c.forecast_enabled else None
        self.map_encoder = (MapEncoder(c.map, c.forecast.width, c.forecast.heads, c.forecast.xy_range)
                            if c.map.enabled and c.forecast_enabled else None)
        if c.forecast_enabled:
            f = c.forecast
            want = (d.classes, f.kmeans_modes, f.future_steps, 2)
            if anchors is None or tuple(anchors.shape) != want:
                raise DataError(f"ForeSight anchors: expected a table {want} (C, M_km, T_f, 2), got "
                                f"{None if anchors is None else tuple(anchors.shape)}")
            self.register_buffer("anchors", torch.as_tensor(anchors, dtype=torch.float32).clone(), persistent=False)
        else:
            self.anchors = None
        self.memory: StreamingMemory | None = None

    def reset_memory(self) -> None:
        self.memory = None

    def _memory(self, batch: int, like: Tensor) -> StreamingMemory:
        if self.memory is None or self.memory.prev_pose.shape[0] != batch:
            c = self.config
            self.memory = StreamingMemory(c.memory, batch, c.detection.width, c.detection.classes, dtype=like.dtype,
                                          device=like.device, box_motion=c.direct)
        return self.memory

    def _direct_entry(self, det: DetectionOutput) -> MemoryEntry:
        m = self.config.memory
        return direct_entry(det.boxes[:, -1], det.logits[:, -1], det.features, m.temporal_queries, m.future_steps,
                            m.step_dt_s, self.config.propagation == "direct_velocity")

    def forward(self, frame: PerceptionFrame | CameraFrame, ego_pose: Tensor | tuple[Tensor, Tensor], stamp_s: Tensor,
                new_scene: Tensor, dn: DenoisingQueries | None = None, lanes: MapInput | None = None
                ) -> ForeSightOutput:
        """frame (B, P, ...) perception tokens (current ego frame), or the camera images (``CameraFrame``) with
        ``scene_encoder: images``; ego_pose ego -> global (B, 4, 4) or
        (translation (B, 3), quaternion (B, 4)); stamp_s (B,) seconds; new_scene (B,) bool; dn the
        training-time denoising queries (``denoising.make_denoising``) or None: encoded by the scene
        encoder as perception tokens (with images: ``box_denoising_tokens``, their noised centres alone) and
        decoded beside the matching queries (``detection.dn_boxes``);
        they reach neither the forecast decoder nor memory; lanes the frame's lane nodes (``MapInput``, current
        ego frame) for the map cross-attention (``map.enabled``; None: no map this frame)."""
        c = self.config
        scene = self.encoder(frame)
        if dn is None:
            dn_tokens = None
        elif c.scene_encoder == "images":
            dn_tokens = box_denoising_tokens(dn, c.detection.width, scene.tokens.dtype)
        else:
            dn_tokens = self.encoder(PerceptionFrame(dn.boxes, dn.scores, dn.valid))
        b, dev = scene.tokens.shape[0], scene.tokens.device
        temporal = selected = memory = None
        reset = torch.ones(b, dtype=torch.bool, device=dev)
        if c.uses_memory:
            memory = self._memory(b, scene.tokens)
            reset = memory.pre_update(ego_pose, stamp_s, new_scene.to(torch.bool))
            temporal = memory.temporal_tokens()
            selected = memory.select(temporal)
        det = self.detection(scene, temporal, selected, dn_tokens, 0 if dn is None else dn.groups)
        centre, yaw, cls, velocity, _ = box_geometry(det.boxes[:, -1], det.logits[:, -1])
        if self.forecast is None:
            if memory is not None:
                memory.push(self._direct_entry(det))
            return ForeSightOutput(boxes=det.boxes, logits=det.logits, waypoints=None, mode_logits=None,
                                   centre=centre, anchors=None, reset=reset, detection=det, forecast=None)
        f = c.forecast
        old_traj = tau_now = None
        if memory is not None and selected is not None:
            src_traj, src_tau = source_forecasts(memory.data["traj"], memory.tau, selected.age, selected.slot)
            n = c.detection.queries
            old_traj = torch.cat([src_traj.new_zeros(b, n, *src_traj.shape[2:]), src_traj], 1)
            tau_now = torch.cat([src_tau.new_zeros(b, n), src_tau], 1)
        anchors = forecast_anchors(centre[..., :2], yaw, cls, velocity, self.anchors, f.future_steps, f.step_dt_s,
                                   f.temporal_anchor, old_traj, tau_now, det.from_memory if old_traj is not None
                                   else None)
        map_tokens = None if self.map_encoder is None or lanes is None else self.map_encoder(lanes)
        fc = self.forecast(det.features, centre, anchors, temporal, lanes=map_tokens, n_nearest=c.map.n_nearest)
        dn_wp = dn_centre = None
        if dn is not None and dn.future is not None and dn.traj_noise is not None and det.dn_features is not None \
                and det.dn_boxes is not None:
            dn_wp, dn_centre = forecast_denoising(self.forecast, det.dn_features, det.dn_boxes[:, -1], dn.valid,
                                                  dn.future + dn.traj_noise, dn.groups, temporal, map_tokens,
                                                  c.map.n_nearest)
        if memory is not None and c.direct:
            memory.push(self._direct_entry(det))
        elif memory is not None:
            _, best_feat, best_wp = fc.best()
            memory.push(memory_entry(det.boxes[:, -1], det.logits[:, -1], best_feat, best_wp,
                                     c.memory.temporal_queries))
        return ForeSightOutput(boxes=det.boxes, logits=det.logits, waypoints=fc.waypoints, mode_logits=fc.logits,
                               centre=centre, anchors=anchors, reset=reset, detection=det, forecast=fc,
                               dn_waypoints=dn_wp, dn_centre=dn_centre)
