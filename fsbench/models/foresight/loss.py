"""The training loss of one ForeSight frame (docs/foresight.md part E), from ``ForeSightOutput``
and the frame's ground truth: per-layer Hungarian detection loss summed over layers, plus the forecast
loss of every forecast layer towards the targets of the final-layer boxes."""

from __future__ import annotations

import dataclasses

from torch import Tensor

from fsbench.errors import DataError
from fsbench.models.foresight.config import BOX_CODE_SIZE, DenoisingConfig, LossConfig
from fsbench.models.foresight.denoising import DenoisingQueries
from fsbench.models.foresight.losses import (
    detection_loss,
    detection_targets,
    forecast_loss,
    total_loss,
    trajectory_ade,
)
from fsbench.models.foresight.model import ForeSightOutput
from fsbench.models.foresight.targets import forecast_targets


@dataclasses.dataclass(frozen=True)
class FrameTargets:
    """Ground truth of one frame of B streams, padded to G boxes, in the current ego frame.

    labels (B, G) long detection class; code (B, G, 10) ``targets.encode_boxes`` (NaN velocity allowed);
    future (B, G, T_f, 2) future centres; future_valid (B, G, T_f) bool; mask (B, G) bool (False: padding).
    """

    labels: Tensor
    code: Tensor
    future: Tensor
    future_valid: Tensor
    mask: Tensor

    def within(self, pc_range: tuple[float, ...]) -> FrameTargets:
        """These targets with ``mask`` False for GT whose BEV centre lies outside [x0, x1] x [y0, y1] of the
        range (x0, y0, z0, x1, y1, z1) m (StreamPETR ``ObjectRangeFilter``: boxes no query can reach are no
        targets). NaN centres are outside."""
        x, y = self.code[..., 0], self.code[..., 1]
        inside = (x >= pc_range[0]) & (x <= pc_range[3]) & (y >= pc_range[1]) & (y <= pc_range[4])
        return dataclasses.replace(self, mask=self.mask & inside)

    def check(self, batch: int, steps: int | None) -> None:
        b, g = self.mask.shape
        want = {"labels": (b, g), "code": (b, g, BOX_CODE_SIZE), "future_valid": (b, g, steps or self.future.shape[2]),
                "future": (b, g, steps or self.future.shape[2], 2)}
        if b != batch:
            raise DataError(f"frame targets: batch {b}, the model output {batch}")
        for name, shape in want.items():
            if tuple(getattr(self, name).shape) != shape:
                raise DataError(f"frame targets: {name} must be {shape}, got {tuple(getattr(self, name).shape)}")


def frame_loss(output: ForeSightOutput, gt: FrameTargets, config: LossConfig, dn: DenoisingQueries | None = None,
               dn_config: DenoisingConfig | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """L = lambda_det (sum_l L_det(l) + w_dn sum_l L_dn(l)) + lambda_forecast sum_l' (L_forecast(l')
    + w_dnf L_dnf(l')) (``losses.total_loss``; w_dn = dn_config.weight, w_dnf = dn_config.forecast_weight,
    both 1 without dn_config).

    L_det(l): ``detection_loss`` of layer l's boxes and logits with its own Hungarian assignment
    (``detection_targets``). L_forecast(l'): ``forecast_loss`` of forecast layer l''s displacements
    (waypoints - final centre) and mode logits towards ``forecast_targets`` of the final-layer centres
    (nearest GT centre within assign_radius_m). L_dn(l): ``detection_loss`` of layer l's denoising outputs
    (``output.detection.dn_boxes`` / ``dn_logits``) towards their own GT (``dn.labels``, ``dn.target``;
    padding rows masked), when ``dn`` is given. L_dnf(l'): ``trajectory_ade`` of forecast layer l''s
    denoising mode (``output.dn_waypoints`` - ``dn_centre``) towards ``dn.future`` over ``dn.forecast_rows``,
    when both are there. Returns the total and named terms (detached scalars): ``det.l{l}.cls`` / ``.l1``
    (unweighted), ``det`` (summed weighted), ``dn.l{l}.cls`` / ``.l1`` and ``dn`` (the same for denoising),
    ``forecast.l{l}.ce`` / ``.ade`` / ``.fde``, ``forecast`` (summed, without denoising), ``dn.forecast.l{l}.ade``
    and ``dn_forecast``, ``forecast_agents`` and ``total``. With ``dn_config`` enabled the dn terms (and, with
    its ``forecast`` and a forecast decoder, the dn.forecast terms) are there, 0, without ``dn`` too, so that
    every step of a training has the same terms.
    """
    b, n_layers = output.boxes.shape[:2]
    steps = None if output.waypoints is None else output.waypoints.shape[-2]
    gt.check(b, steps)
    terms: dict[str, Tensor] = {}
    det_sum = output.boxes.new_zeros(())
    for layer in range(n_layers):
        logits, boxes = output.logits[:, layer], output.boxes[:, layer]
        labels, codes, _ = detection_targets(logits, boxes, gt.labels, gt.code, gt.mask, config)
        part = detection_loss(logits, boxes, labels, codes, config)
        det_sum = det_sum + part["loss"]
        terms[f"det.l{layer}.cls"], terms[f"det.l{layer}.l1"] = part["cls"].detach(), part["l1"].detach()
    terms["det"] = det_sum.detach()
    dn_w = 1.0 if dn_config is None else dn_config.weight
    dnf_w = 1.0 if dn_config is None else dn_config.forecast_weight
    report = dn_config is not None and dn_config.enabled
    if dn is not None:
        dn_boxes, dn_logits = output.detection.dn_boxes, output.detection.dn_logits
        if dn_boxes is None or dn_logits is None or dn_boxes.shape[:1] + dn_boxes.shape[2:3] != dn.valid.shape:
            raise DataError(f"denoising loss: the output has no denoising rows for queries {tuple(dn.valid.shape)} "
                            f"(give the same DenoisingQueries to the model)")
        dn_sum = output.boxes.new_zeros(())
        for layer in range(dn_boxes.shape[1]):
            part = detection_loss(dn_logits[:, layer], dn_boxes[:, layer], dn.labels, dn.target, config,
                                  query_mask=dn.valid)
            dn_sum = dn_sum + part["loss"]
            terms[f"dn.l{layer}.cls"], terms[f"dn.l{layer}.l1"] = part["cls"].detach(), part["l1"].detach()
        terms["dn"] = dn_sum.detach()
        det_sum = det_sum + dn_w * dn_sum
    elif report:
        zero = output.boxes.new_zeros(())
        for layer in range(n_layers):
            terms[f"dn.l{layer}.cls"], terms[f"dn.l{layer}.l1"] = zero, zero
        terms["dn"] = zero
    fc_sum = output.boxes.new_zeros(())
    if output.waypoints is not None and output.mode_logits is not None:
        target = forecast_targets(output.centre, gt.code[..., :3], gt.future, gt.future_valid, gt.mask,
                                  config.assign_radius_m)
        disp = output.waypoints - output.centre[:, None, :, None, None, :2]
        for layer in range(disp.shape[1]):
            part = forecast_loss(disp[:, layer], output.mode_logits[:, layer], target.displacement, target.valid,
                                 target.assigned, config)
            fc_sum = fc_sum + part["loss"]
            for key in ("ce", "ade", "fde"):
                terms[f"forecast.l{layer}.{key}"] = part[key].detach()
            terms["forecast_agents"] = part["agents"]
    terms["forecast"] = fc_sum.detach()
    dn_wp, dn_centre = output.dn_waypoints, output.dn_centre
    dn_future = None if dn is None else dn.future
    dn_future_valid = None if dn is None else dn.future_valid
    has_dnf = dn is not None and dn_wp is not None and dn_centre is not None and dn_future is not None \
        and dn_future_valid is not None
    if output.waypoints is not None and (has_dnf or report and dn_config is not None and dn_config.forecast):
        dnf_sum = output.boxes.new_zeros(())
        for layer in range(output.waypoints.shape[1]):
            part = output.boxes.new_zeros(())
            if has_dnf:
                part = trajectory_ade(dn_wp[:, layer] - dn_centre[:, :, None], dn_future, dn_future_valid,
                                      dn.forecast_rows)
            dnf_sum = dnf_sum + part
            terms[f"dn.forecast.l{layer}.ade"] = part.detach()
        terms["dn_forecast"] = dnf_sum.detach()
        fc_sum = fc_sum + dnf_w * dnf_sum
    total = total_loss(det_sum, fc_sum, config)
    terms["total"] = total.detach()
    return total, terms
