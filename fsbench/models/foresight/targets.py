"""Training targets (docs/foresight.md part E): the 10-d box code of the ground truth, and
the forecast targets of the final-layer detections (nearest GT centre within 2 m)."""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor


def encode_boxes(centre: Tensor, size_wlh: Tensor, yaw: Tensor, velocity: Tensor) -> Tensor:
    """The 10-d box code (..., 10) = (x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy) of boxes
    with centres (..., 3) m, sizes (..., 3) (w, l, h) m, yaw (...) rad and velocities (..., 2) m/s
    (StreamPETR ``normalize_bbox``; NaN velocities stay NaN and drop the box from the L1 loss)."""
    return torch.cat([centre, size_wlh.log(), yaw.sin()[..., None], yaw.cos()[..., None], velocity], -1)


@dataclasses.dataclass(frozen=True)
class ForecastTargets:
    """Forecast targets of Q predicted agents.

    displacement (B, Q, T_f, 2): the assigned GT's future minus its current centre, in the frame of
    the inputs (the model's current ego frame), 0 where there is no target; valid (B, Q, T_f) bool;
    assigned (B, Q) bool; gt_index (B, Q) long, -1 where unassigned.
    """

    displacement: Tensor
    valid: Tensor
    assigned: Tensor
    gt_index: Tensor


def forecast_targets(pred_centre: Tensor, gt_centre: Tensor, gt_future: Tensor, gt_future_valid: Tensor,
                     gt_mask: Tensor, radius_m: float) -> ForecastTargets:
    """Each predicted agent takes the nearest GT centre in BEV if it is within radius_m (inclusive);
    several agents may share one GT; ties go to the lower GT index.

    pred_centre (B, Q, 2+), gt_centre (B, G, 2+) (only x, y are used), gt_future (B, G, T_f, 2) future
    centres, gt_future_valid (B, G, T_f) bool, gt_mask (B, G) bool (False: padding), all in the model's
    current ego frame. d_qg = |p_q - g_g|_2; target of q = gt_future[g*] - gt_centre[g*],
    g* = argmin_g d_qg, when d_qg* <= radius_m.
    """
    diff = pred_centre[:, :, None, :2] - gt_centre[:, None, :, :2]                # (B, Q, G, 2)
    dist2 = (diff * diff).sum(-1)
    dist2 = torch.where(gt_mask[:, None, :], dist2, torch.full_like(dist2, float("inf")))
    b, q = pred_centre.shape[:2]
    t_f = gt_future.shape[2]
    if gt_centre.shape[1] == 0:
        return ForecastTargets(torch.zeros(b, q, t_f, 2, dtype=gt_future.dtype, device=gt_future.device),
                               torch.zeros(b, q, t_f, dtype=torch.bool, device=gt_future.device),
                               torch.zeros(b, q, dtype=torch.bool, device=gt_future.device),
                               torch.full((b, q), -1, dtype=torch.long, device=gt_future.device))
    best2, best = dist2.min(-1)                                                    # first minimum
    assigned = best2 <= radius_m * radius_m
    disp = gt_future - gt_centre[:, :, None, :2]                                   # (B, G, T_f, 2)
    disp = torch.gather(disp, 1, best[..., None, None].expand(b, q, t_f, 2))
    valid = torch.gather(gt_future_valid, 1, best[..., None].expand(b, q, t_f)) & assigned[..., None]
    disp = torch.where(valid[..., None], disp, torch.zeros_like(disp))
    return ForecastTargets(disp, valid, assigned, torch.where(assigned, best, torch.full_like(best, -1)))
