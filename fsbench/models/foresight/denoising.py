"""Detection denoising groups (docs/foresight.md part E "Detection DN"; DN-DETR, StreamPETR
``prepare_for_dn``): noised copies of the GT boxes as extra decoder queries in training, each
supervised by its own GT (no Hungarian matching), and the attention mask that keeps them apart.

Shapes: B batch; G GT slots per frame (padded); C classes; P the most valid GT of one frame of the batch;
R groups; n = R * P denoising queries (group r holds rows r * P ... r * P + P - 1); Q matching queries.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import Tensor

from fsbench.models.foresight.config import BOX_CODE_SIZE, DenoisingConfig


@dataclasses.dataclass(frozen=True)
class DenoisingQueries:
    """The denoising queries of one frame of B streams, as perception tokens plus their targets.

    boxes (B, n, 10) the noised GT box codes (x, y, z, log w, log l, log h, sin, cos, vx, vy; a NaN
    velocity becomes 0), scores (B, n, C) token class scores (s at the GT class, 0 elsewhere, s ~ U(0, 1)),
    valid (B, n) bool (False: padding of a frame with fewer than P GT), labels (B, n) long (C: background,
    the copies moved by more than ``split``), target (B, n, 10) the GT box codes; ``groups`` R and ``pad`` P.
    With futures given (forecast denoising): future (B, n, T_f, 2) the GT's future displacement (future
    centre minus current centre, 0 where invalid), future_valid (B, n, T_f) bool, traj_noise (B, n, T_f, 2)
    U(-forecast_noise_m, forecast_noise_m) per step and coordinate; else None.
    """

    boxes: Tensor
    scores: Tensor
    valid: Tensor
    labels: Tensor
    target: Tensor
    groups: int
    pad: int
    future: Tensor | None = None
    future_valid: Tensor | None = None
    traj_noise: Tensor | None = None

    @property
    def positive(self) -> Tensor:
        """(B, n) bool: a valid copy labelled with its GT class."""
        return self.valid & (self.labels < self.scores.shape[-1])

    def rows(self, keep: Tensor) -> DenoisingQueries:
        """The batch rows where keep (B,) bool (or an index tensor) selects."""
        def pick(x: Tensor | None) -> Tensor | None:
            return None if x is None else x[keep]

        return dataclasses.replace(self, boxes=self.boxes[keep], scores=self.scores[keep], valid=self.valid[keep],
                                   labels=self.labels[keep], target=self.target[keep], future=pick(self.future),
                                   future_valid=pick(self.future_valid), traj_noise=pick(self.traj_noise))

    @property
    def forecast_rows(self) -> Tensor:
        """(B, n) bool: the copies with a forecast-denoising target (positive, a valid future step)."""
        if self.future_valid is None:
            return torch.zeros_like(self.valid)
        return self.positive & self.future_valid.any(-1)


def group_count(config: DenoisingConfig, most_gt: int) -> int:
    """R = min(det_groups, max(1, max_queries // P)) for P = most_gt >= 1 (StreamPETR's
    min(scalar, num_query // max(known_num))); 0 when denoising is off or no frame has a GT box."""
    if not config.enabled or most_gt <= 0:
        return 0
    return min(config.det_groups, max(1, config.max_queries // most_gt))


def make_denoising(labels: Tensor, code: Tensor, mask: Tensor, classes: int, config: DenoisingConfig,
                   generator: torch.Generator | None = None, future: Tensor | None = None,
                   future_valid: Tensor | None = None) -> DenoisingQueries | None:
    """Noised GT copies (``DenoisingQueries``) of GT labels (B, G) long, box codes (B, G, 10) and
    mask (B, G) bool; None when no group is made (``group_count`` 0). With ``config.forecast`` and the GT's
    future centres future (B, G, T_f, 2) with future_valid (B, G, T_f) bool, also the forecast-denoising
    targets (displacements from the GT centre) and the trajectory noise, drawn after u and s.

    The valid GT of each frame move to its first slots (stable order), P = the most of one frame. Per
    copy, u ~ U(-1, 1)^3 and centre' = centre + u * (w, l, h) / 2 * noise with (w, l, h) = exp(code[3:6]);
    label = C where |u|_2 > split; the other code values are the GT's. Random draws come from
    ``generator`` (or torch's global RNG): u (B, R, P, 3) first, then s (B, R, P).
    """
    b = labels.shape[0]
    order = torch.sort((~mask).to(torch.int8), dim=1, stable=True).indices
    count = mask.sum(1)
    pad = int(count.max()) if b else 0
    groups = group_count(config, pad)
    if groups == 0:
        return None
    order = order[:, :pad]
    gt_code = torch.gather(code, 1, order[..., None].expand(-1, -1, BOX_CODE_SIZE))
    gt_labels = torch.gather(labels, 1, order).long()
    valid = torch.arange(pad, device=labels.device)[None] < count[:, None]               # (B, P)
    gt_code = torch.where(valid[..., None], gt_code, torch.zeros_like(gt_code))
    gt_labels = torch.where(valid, gt_labels, torch.full_like(gt_labels, classes))

    def tile(x: Tensor) -> Tensor:                                                        # (B, P, ...) -> (B, R * P, ...)
        return x[:, None].expand(b, groups, *x.shape[1:]).reshape(b, groups * pad, *x.shape[2:])

    u = torch.rand(b, groups, pad, 3, generator=generator, device=code.device, dtype=code.dtype) * 2 - 1
    s = torch.rand(b, groups, pad, generator=generator, device=code.device, dtype=code.dtype)
    u, s = u.reshape(b, groups * pad, 3), s.reshape(b, groups * pad)
    target, dn_labels, dn_valid = tile(gt_code), tile(gt_labels), tile(valid)
    half = target[..., 3:6].exp() / 2
    boxes = torch.cat([target[..., :3] + u * half * config.noise, target[..., 3:8],
                       torch.nan_to_num(target[..., 8:10], nan=0.0)], -1)
    boxes = torch.where(dn_valid[..., None], boxes, torch.zeros_like(boxes))
    dn_labels = torch.where(u.norm(dim=-1) > config.split, torch.full_like(dn_labels, classes), dn_labels)
    scores = F.one_hot(tile(gt_labels).clamp(max=classes - 1), classes).to(code.dtype) * s[..., None]
    scores = torch.where(dn_valid[..., None], scores, torch.zeros_like(scores))
    fut = fut_valid = noise = None
    if config.forecast and future is not None and future_valid is not None:
        t_f = future.shape[2]
        fut_valid = tile(torch.gather(future_valid, 1, order[..., None].expand(-1, -1, t_f)) & valid[..., None])
        disp = torch.gather(future, 1, order[..., None, None].expand(-1, -1, t_f, 2)) - gt_code[:, :, None, :2]
        fut = torch.where(fut_valid[..., None], tile(disp), torch.zeros((), dtype=disp.dtype))
        noise = (torch.rand(b, groups * pad, t_f, 2, generator=generator, device=code.device, dtype=code.dtype)
                 * 2 - 1) * config.forecast_noise_m
    return DenoisingQueries(boxes=boxes, scores=scores, valid=dn_valid, labels=dn_labels, target=target,
                            groups=groups, pad=pad, future=fut, future_valid=fut_valid, traj_noise=noise)


def denoising_attention_mask(groups: int, pad: int, matching: int, device: torch.device | str | None = None
                             ) -> Tensor:
    """Self-attention mask (n + Q, n + Q) bool, True = query i may not see key j, for the queries
    [R groups of P denoising queries ; Q matching queries]: a matching query sees no denoising query, a
    denoising query sees its own group and every matching query (DN-DETR)."""
    n = groups * pad
    group = torch.cat([torch.arange(n, device=device) // max(pad, 1), torch.full((matching,), -1, device=device)])
    is_dn = group >= 0
    return is_dn[None, :] & (group[:, None] != group[None, :])
