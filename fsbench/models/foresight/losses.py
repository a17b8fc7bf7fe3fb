"""Detection and forecast losses and the Hungarian assignment (docs/foresight.md part E).

Pure functions on tensors; labels use C (the number of classes) for background. The detection part
follows StreamPETR's 428-query config (FocalLoss 2.0, L1 0.25 with code weights [2,2,1,...],
HungarianAssigner3D with FocalLossCost 2.0 + BBox3DL1Cost 0.25); the forecast part UniAD's TrajLoss
weights with ADE in place of the NLL term.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from fsbench.models.foresight.config import QUALITY_THRESHOLDS_M, LossConfig

MATCH_CODE_DIMS = 8
"""The Hungarian L1 cost uses the first 8 code values (no velocity), as StreamPETR's assigner."""


def sigmoid_focal_loss(logits: Tensor, labels: Tensor, alpha: float, gamma: float,
                       query_mask: Tensor | None = None) -> Tensor:
    """Sigmoid focal loss summed over queries and classes, divided by max(#positives, 1) (scalar).

    logits (..., Q, C); labels (..., Q) long in [0, C], C = background; query_mask (..., Q) bool
    (False: not counted). With p = sigmoid(x), y the one-hot label, p_t = p y + (1 - p)(1 - y),
    alpha_t = alpha y + (1 - alpha)(1 - y): loss = -alpha_t (1 - p_t)^gamma log p_t (mmdet).
    """
    c = logits.shape[-1]
    target = F.one_hot(labels.long(), c + 1)[..., :c].to(logits.dtype)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p = logits.sigmoid()
    p_t = p * target + (1 - p) * (1 - target)
    alpha_t = alpha * target + (1 - alpha) * (1 - target)
    loss = alpha_t * (1 - p_t).pow(gamma) * ce
    positive = labels < c
    if query_mask is not None:
        loss = loss * query_mask[..., None].to(loss.dtype)
        positive = positive & query_mask
    return loss.sum() / positive.sum().clamp_min(1).to(loss.dtype)


def centre_quality(pred_xy: Tensor, target_xy: Tensor) -> Tensor:
    """Quality (...,) in {0, 1/4, ..., 1} of predicted centres against their GT centres: the fraction of
    the thresholds T in ``QUALITY_THRESHOLDS_M`` (nuScenes AP's 0.5, 1, 2, 4 m) with ||pred - gt|| < T,
    i.e. the share of the AP thresholds at which the box would be a true positive (a non-finite
    target counts as quality 1). pred_xy, target_xy (..., 2) m; no gradient flows through it."""
    d = torch.linalg.vector_norm(pred_xy.detach() - target_xy.to(pred_xy.dtype), dim=-1)
    d = torch.nan_to_num(d, nan=0.0, posinf=0.0)
    hits = torch.stack([(d < t).to(pred_xy.dtype) for t in QUALITY_THRESHOLDS_M], -1)
    return hits.mean(-1)


def quality_focal_loss(logits: Tensor, labels: Tensor, quality: Tensor, beta: float,
                       query_mask: Tensor | None = None) -> Tensor:
    """Quality focal loss (Li et al., Generalized Focal Loss, NeurIPS 2020) summed over queries and
    classes, divided by max(#positives, 1) (scalar).

    logits (..., Q, C); labels (..., Q) long in [0, C], C = background; quality (..., Q) in [0, 1] (read
    at the positives only); query_mask (..., Q) bool. With p = sigmoid(x) and the soft target y = quality
    at the label's class and 0 elsewhere: loss = |y - p|^beta * BCE(x, y).
    """
    c = logits.shape[-1]
    onehot = F.one_hot(labels.long(), c + 1)[..., :c].to(logits.dtype)
    target = onehot * quality.to(logits.dtype)[..., None]
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    loss = (target - logits.sigmoid()).abs().pow(beta) * ce
    positive = labels < c
    if query_mask is not None:
        loss = loss * query_mask[..., None].to(loss.dtype)
        positive = positive & query_mask
    return loss.sum() / positive.sum().clamp_min(1).to(loss.dtype)


def box_l1_loss(pred: Tensor, target: Tensor, positive: Tensor, code_weights: Tensor) -> Tensor:
    """sum over positives with a finite target of sum_j w_j |pred_j - target_j|, divided by
    max(#positives, 1) (scalar; StreamPETR drops non-finite targets but keeps them in the count).

    pred, target (..., 10) box codes; positive (..., ) bool; code_weights (10,).
    """
    keep = positive & torch.isfinite(target).all(-1)
    safe = torch.where(keep[..., None], target, pred.detach())
    per_box = ((pred - safe).abs() * code_weights.to(pred.dtype)).sum(-1)
    return (per_box * keep.to(pred.dtype)).sum() / positive.sum().clamp_min(1).to(pred.dtype)


def match_cost(logits: Tensor, pred_code: Tensor, gt_labels: Tensor, gt_code: Tensor, config: LossConfig,
               eps: float = 1e-12) -> Tensor:
    """Hungarian cost (Q, G) of Q predictions against G ground-truth boxes (StreamPETR HungarianAssigner3D).

    logits (Q, C), pred_code (Q, 10), gt_labels (G,) long, gt_code (G, 10). With p = sigmoid(x):
    cls = match_cls_cost * [-log(p + eps) alpha (1 - p)^gamma + log(1 - p + eps) (1 - alpha) p^gamma]
    at the GT class; reg = match_l1_cost * sum_{j<8} |pred_j - gt_j| (no code weights); non-finite
    costs become 100 (as the assigner's nan_to_num).
    """
    p = logits.sigmoid()
    a, g = config.focal_alpha, config.focal_gamma
    pos = -(p + eps).log() * a * (1 - p).pow(g)
    neg = -(1 - p + eps).log() * (1 - a) * p.pow(g)
    cls = (pos - neg)[:, gt_labels.long()] * config.match_cls_cost
    reg = torch.cdist(pred_code[:, :MATCH_CODE_DIMS], gt_code[:, :MATCH_CODE_DIMS].to(pred_code.dtype), p=1)
    return torch.nan_to_num(cls + config.match_l1_cost * reg, nan=100.0, posinf=100.0, neginf=-100.0)


def hungarian_assign(logits: Tensor, pred_code: Tensor, gt_labels: Tensor, gt_code: Tensor,
                     config: LossConfig) -> tuple[Tensor, Tensor]:
    """Minimum-cost one-to-one assignment of Q predictions to G GT boxes (scipy linear_sum_assignment on
    ``match_cost``): (pred_index (min(Q, G),), gt_index (min(Q, G),)) long, sorted by pred_index."""
    if gt_labels.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=logits.device)
        return empty, empty
    cost = match_cost(logits.detach(), pred_code.detach(), gt_labels, gt_code, config)
    rows, cols = linear_sum_assignment(cost.to(torch.float64).cpu().numpy())
    order = np.argsort(rows, kind="stable")
    return (torch.as_tensor(rows[order], dtype=torch.long, device=logits.device),
            torch.as_tensor(cols[order], dtype=torch.long, device=logits.device))


def detection_targets(logits: Tensor, pred_code: Tensor, gt_labels: Tensor, gt_code: Tensor, gt_mask: Tensor,
                      config: LossConfig) -> tuple[Tensor, Tensor, Tensor]:
    """Hungarian targets of a batch: labels (B, Q) long (C = background), box codes (B, Q, 10) (0 where
    background), positive (B, Q) bool. logits (B, Q, C), pred_code (B, Q, 10), gt_labels (B, G) long,
    gt_code (B, G, 10), gt_mask (B, G) bool (False: padding). One assignment per batch element."""
    b, q, c = logits.shape
    labels = torch.full((b, q), c, dtype=torch.long, device=logits.device)
    codes = torch.zeros(b, q, pred_code.shape[-1], dtype=pred_code.dtype, device=logits.device)
    for i in range(b):
        keep = gt_mask[i]
        rows, cols = hungarian_assign(logits[i], pred_code[i], gt_labels[i][keep], gt_code[i][keep], config)
        labels[i, rows] = gt_labels[i][keep][cols].long()
        codes[i, rows] = gt_code[i][keep][cols].to(codes.dtype)
    return labels, codes, labels < c


def detection_loss(logits: Tensor, pred_code: Tensor, labels: Tensor, target_code: Tensor, config: LossConfig,
                   query_mask: Tensor | None = None) -> dict[str, Tensor]:
    """One decoder layer's detection loss: cls_weight * focal + l1_weight * L1 (scalars in a dict with
    ``loss``, ``cls``, ``l1``, the last two unweighted). Shapes as ``sigmoid_focal_loss`` and ``box_l1_loss``;
    with ``cls_target`` ``quality`` the focal term is ``quality_focal_loss`` on ``centre_quality`` of the
    layer's own centres."""
    c = logits.shape[-1]
    positive = labels < c
    if query_mask is not None:
        positive = positive & query_mask
    if config.cls_target == "quality":
        quality = centre_quality(pred_code[..., :2], target_code[..., :2])
        cls = quality_focal_loss(logits, labels, quality, config.focal_gamma, query_mask)
    else:
        cls = sigmoid_focal_loss(logits, labels, config.focal_alpha, config.focal_gamma, query_mask)
    l1 = box_l1_loss(pred_code, target_code, positive, torch.tensor(config.code_weights, device=pred_code.device))
    return {"loss": config.cls_weight * cls + config.l1_weight * l1, "cls": cls, "l1": l1}


def forecast_loss(pred_disp: Tensor, mode_logits: Tensor, target_disp: Tensor, target_valid: Tensor,
                  assigned: Tensor, config: LossConfig) -> dict[str, Tensor]:
    """Forecast loss towards the min-ADE mode (UniAD TrajLoss weights, ADE instead of NLL).

    pred_disp (..., M, T_f, 2) predicted displacements (waypoints minus the detection centre),
    mode_logits (..., M), target_disp (..., T_f, 2), target_valid (..., T_f) bool, assigned (...) bool.
    Agents count when assigned with at least one valid step. e_mt = |pred_mt - target_t|_2;
    ADE_m = sum_t v_t e_mt / sum_t v_t; m^ = argmin_m ADE_m (first on ties); FDE = e at the last valid
    step of m^; loss = ce_w CE(logits, m^) + ade_w ADE_m^ + fde_w FDE_m^, each averaged over the agents.
    Returns ``loss``, ``ce``, ``ade``, ``fde`` (unweighted means) and ``agents`` (count).
    """
    m, t_f = pred_disp.shape[-3:-1]
    pred = pred_disp.reshape(-1, m, t_f, 2)
    logits = mode_logits.reshape(-1, m)
    valid = target_valid.reshape(-1, t_f)
    used = assigned.reshape(-1) & valid.any(-1)
    pred, logits, valid = pred[used], logits[used], valid[used]
    target = torch.where(valid[..., None], target_disp.reshape(-1, t_f, 2)[used], torch.zeros_like(pred[:, 0]))
    n = pred.shape[0]
    if n == 0:
        zero = pred_disp.sum() * 0 + mode_logits.sum() * 0
        return {"loss": zero, "ce": zero, "ade": zero, "fde": zero, "agents": torch.tensor(0)}
    err = (pred - target[:, None]).norm(dim=-1)                                  # (A, M, T_f)
    vf = valid[:, None].to(err.dtype)
    ade = (err * vf).sum(-1) / vf.sum(-1)                                          # (A, M)
    best = ade.detach().argmin(-1)
    last = (valid.long() * torch.arange(1, t_f + 1, device=valid.device)).argmax(-1)   # last valid step
    rows = torch.arange(n, device=pred.device)
    ade_best = ade[rows, best].mean()
    fde_best = err[rows, best, last].mean()
    ce = F.cross_entropy(logits, best)
    loss = (config.forecast_ce_weight * ce + config.forecast_ade_weight * ade_best
            + config.forecast_fde_weight * fde_best)
    return {"loss": loss, "ce": ce, "ade": ade_best, "fde": fde_best, "agents": torch.tensor(n)}


def trajectory_ade(pred_disp: Tensor, target_disp: Tensor, target_valid: Tensor, rows: Tensor) -> Tensor:
    """Mean ADE over the rows (scalar; 0 with a gradient path when no row counts): the forecast-denoising loss.

    pred_disp, target_disp (..., T_f, 2) displacements; target_valid (..., T_f) bool; rows (...) bool, the
    agents that count (a row needs a valid step). ADE_i = sum_t v_t |p_it - g_it|_2 / sum_t v_t."""
    t_f = pred_disp.shape[-2]
    used = rows.reshape(-1) & target_valid.reshape(-1, t_f).any(-1)
    pred, target = pred_disp.reshape(-1, t_f, 2)[used], target_disp.reshape(-1, t_f, 2)[used]
    valid = target_valid.reshape(-1, t_f)[used].to(pred.dtype)
    if pred.shape[0] == 0:
        return pred_disp.sum() * 0
    err = (pred - torch.where(valid[..., None] > 0, target, pred.detach())).norm(dim=-1)
    return ((err * valid).sum(-1) / valid.sum(-1)).mean()


def total_loss(det: Tensor, forecast: Tensor, config: LossConfig) -> Tensor:
    """L = lambda_det * L_det + lambda_forecast * L_forecast (each already summed over layers)."""
    return config.lambda_det * det + config.lambda_forecast * forecast
