"""The TF network (docs/foresight.md G, "+ TF"): a GRU history encoder over each agent's T_h track
positions, then ForeSight's forecast decoder without temporal cross-attention, temporal anchor or map.

Shapes: B batch, A agents, T_h history slots, C detection classes, M = kmeans_modes modes, T_f future
steps, D = ``TFConfig.width``, L decoder layers. Positions are metres in the sample's ego frame.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor, nn

from fsbench.errors import DataError
from fsbench.models.foresight.anchors import kmeans_anchors, rotate
from fsbench.models.foresight.forecast_decoder import ForecastDecoder, ForecastOutput
from fsbench.models.tf.config import TFConfig
from fsbench.nuscenes.categories import DETECTION_CLASSES

HISTORY_INPUTS = 4
"""Per history step: dx / scale, dy / scale, dt (s, <= 0), valid (1.0)."""


@dataclasses.dataclass(frozen=True)
class TFInputs:
    """One batch of agents. offsets (B, A, T_h, 2) history positions minus the current one, ego frame (m;
    any value where invalid); time_s (B, A, T_h) seconds relative to now (any value where invalid); valid
    (B, A, T_h) bool; cls (B, A) long class index; centre (B, A, 2) current ego-frame centres; yaw (B, A)
    ego-frame headings (rad); agent_valid (B, A) bool (False: padding)."""

    offsets: Tensor
    time_s: Tensor
    valid: Tensor
    cls: Tensor
    centre: Tensor
    yaw: Tensor
    agent_valid: Tensor

    def to(self, device: torch.device | str, dtype: torch.dtype = torch.float32) -> TFInputs:
        return TFInputs(self.offsets.to(device, dtype), self.time_s.to(device, dtype), self.valid.to(device),
                        self.cls.to(device), self.centre.to(device, dtype), self.yaw.to(device, dtype),
                        self.agent_valid.to(device))


class HistoryEncoder(nn.Module):
    """H (B, A, D) of histories: x_t = [dx / s, dy / s, dt, 1] per valid step (s = position_scale_m), a
    GRU cell over the steps in time order that skips invalid ones (h_t = h_{t-1} there, so padding never
    changes the result), h_0 = 0; H = Linear(h_T) + E_cls[cls]. An agent with only its current position
    runs one step."""

    def __init__(self, width: int, hidden: int, position_scale_m: float, classes: int = len(DETECTION_CLASSES)
                 ) -> None:
        super().__init__()
        self.hidden, self.scale = hidden, float(position_scale_m)
        self.cell = nn.GRUCell(HISTORY_INPUTS, hidden)
        self.out = nn.Linear(hidden, width)
        self.cls_embed = nn.Embedding(classes, width)

    def step_inputs(self, offsets: Tensor, time_s: Tensor, valid: Tensor) -> Tensor:
        """x (B, A, T_h, 4); zeros where invalid."""
        ok = valid[..., None]
        x = torch.cat([offsets / self.scale, time_s[..., None], torch.ones_like(time_s[..., None])], -1)
        return torch.where(ok, x, torch.zeros_like(x))

    def forward(self, offsets: Tensor, time_s: Tensor, valid: Tensor, cls: Tensor) -> Tensor:
        """offsets (B, A, T_h, 2), time_s (B, A, T_h), valid (B, A, T_h) bool, cls (B, A) long -> (B, A, D)."""
        b, a, t = valid.shape
        x = self.step_inputs(offsets, time_s, valid).reshape(b * a, t, HISTORY_INPUTS)
        ok = valid.reshape(b * a, t, 1)
        h = x.new_zeros(b * a, self.hidden)
        for i in range(t):
            h = torch.where(ok[:, i], self.cell(x[:, i], h), h)
        return self.out(h).reshape(b, a, -1) + self.cls_embed(cls.long())


class TrackingForecaster(nn.Module):
    """HistoryEncoder + ForecastDecoder (no temporal tokens, no map). ``anchors`` is the per-class k-means
    table (C, M, T_f, 2) (``foresight.anchors.class_anchor_table``; a non-persistent buffer, checked by the
    anchors file's sha256 instead); each agent's anchors are rotated into its heading and placed at its
    centre (``kmeans_anchors``)."""

    def __init__(self, config: TFConfig, anchors: Tensor) -> None:
        super().__init__()
        self.config = c = config
        f = c.forecast
        want = (len(DETECTION_CLASSES), f.kmeans_modes, f.future_steps, 2)
        if tuple(anchors.shape) != want:
            raise DataError(f"TF anchors: expected a table {want} (C, M, T_f, 2), got {tuple(anchors.shape)}")
        self.encoder = HistoryEncoder(c.width, c.gru_hidden, c.position_scale_m)
        self.decoder = ForecastDecoder(f, use_map=False)
        self.register_buffer("anchors", torch.as_tensor(anchors, dtype=torch.float32).clone(), persistent=False)

    def forward(self, inputs: TFInputs) -> ForecastOutput:
        """Waypoints (B, L, A, M, T_f, 2) absolute ego xy and logits (B, L, A, M) (``ForecastOutput``).

        ``frame`` agent: the offsets rotated by -yaw, every agent decoded alone (batch row (b, a) of B * A,
        centre 0, anchors table[cls] unrotated), then waypoints and anchors mapped back, w_ego = centre + R(yaw) w.
        ``frame`` ego: the sample's agents decoded together around their ego-frame centres."""
        if self.config.frame == "ego":
            feat = self.encoder(inputs.offsets, inputs.time_s, inputs.valid, inputs.cls)
            anchors = kmeans_anchors(inputs.centre, inputs.yaw, inputs.cls, self.anchors)
            return self.decoder(feat, inputs.centre, anchors, temporal=None, det_valid=inputs.agent_valid)
        yaw = inputs.yaw.detach()
        b, a = yaw.shape
        local = rotate(inputs.offsets, -yaw[..., None])
        feat = self.encoder(local, inputs.time_s, inputs.valid, inputs.cls).reshape(b * a, 1, -1)
        origin = inputs.centre.new_zeros(b * a, 1, 2)
        anchors = kmeans_anchors(origin, yaw.new_zeros(b * a, 1), inputs.cls.reshape(b * a, 1), self.anchors)
        out = self.decoder(feat, origin, anchors, temporal=None)
        centre = inputs.centre.detach()
        layers = out.waypoints.shape[1]
        in_frame = out.waypoints[:, :, 0].reshape(b, a, layers, *out.waypoints.shape[3:]).transpose(1, 2)  # B L A M T 2
        waypoints = centre[:, None, :, None, None] + rotate(in_frame, yaw[:, None, :, None, None])
        return ForecastOutput(waypoints=waypoints, logits=out.logits[:, :, 0].reshape(b, a, layers, -1).transpose(1, 2),
                              features=out.features[:, 0].reshape(b, a, *out.features.shape[2:]),
                              anchors=kmeans_anchors(centre, yaw, inputs.cls, self.anchors), centre=centre)


__all__ = ["HISTORY_INPUTS", "HistoryEncoder", "TFInputs", "TrackingForecaster"]
