"""Forecast anchors of the ForeSight forecast decoder (docs/foresight.md parts B, D).

Shapes: B batch, A = N + K agents (detections), C detection classes, G class groups, M_km k-means
modes, T_f future steps, T_h history frames, K temporal queries. Positions are metres in the current
ego frame; the k-means table is agent-centric (x along the heading, y to its left), as
``fsbench anchors`` writes it. Everything returned is detached (SparseDrive ``get_motion_anchor``).
The temporal-anchor mode is the last mode, after the M_km k-means modes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from fsbench.anchors.table import anchor_groups, load_anchor_table
from fsbench.errors import ConfigError, DataError
from fsbench.nuscenes.categories import DETECTION_CLASSES


def class_group_index(groups: Mapping[str, Sequence[str]], group_index: Mapping[str, int],
                      classes: Sequence[str] = DETECTION_CLASSES) -> np.ndarray:
    """The anchor group (C,) int64 of each detection class, -1 for a class in no group of the table
    (static classes: their anchors are the stationary path). groups: {group: classes} as the anchors'
    meta.json; group_index: {group: row} as ``load_anchor_table`` returns it."""
    out = np.full(len(classes), -1, np.int64)
    for group, members in groups.items():
        if group not in group_index:
            continue
        for name in members:
            if name not in classes:
                raise DataError(f"anchor groups: class {name!r} of group {group!r} is not a detection class")
            out[list(classes).index(name)] = group_index[group]
    return out


def class_anchor_table(anchors: np.ndarray | Tensor, class_group: np.ndarray | Tensor) -> Tensor:
    """Per-class k-means anchors (C, M_km, T_f, 2) float32 from the group table (G, M_km, T_f, 2) and the
    group of each class (C,) (-1: zeros, the stationary path)."""
    table = torch.as_tensor(np.asarray(anchors), dtype=torch.float32)
    group = torch.as_tensor(np.asarray(class_group), dtype=torch.long)
    if table.ndim != 4 or table.shape[-1] != 2:
        raise DataError(f"k-means anchors: expected (G, M_km, T_f, 2), got shape {tuple(table.shape)}")
    if bool((group >= table.shape[0]).any()):
        raise DataError(f"class groups name row {int(group.max())} but the anchor table has {table.shape[0]} groups")
    padded = torch.cat([table, torch.zeros_like(table[:1])])        # row G: stationary
    return padded[torch.where(group < 0, torch.full_like(group, table.shape[0]), group)]


def rotate(xy: Tensor, yaw: Tensor) -> Tensor:
    """R(yaw) xy, counter-clockwise: xy (..., 2), yaw (...) radians broadcast against xy's leading dims."""
    c, s = yaw.cos(), yaw.sin()
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], -1)


def kmeans_anchors(centre: Tensor, yaw: Tensor, cls: Tensor, table: Tensor) -> Tensor:
    """k-means forecast anchors (B, A, M_km, T_f, 2) in the ego frame: centre + R(yaw) table[cls].

    centre (B, A, 2), yaw (B, A) radians, cls (B, A) long (argmax class), table (C, M_km, T_f, 2)
    agent-centric (``class_anchor_table``). Detection inputs are detached.
    """
    local = table.to(centre.device, centre.dtype)[cls.long()]         # (B, A, M_km, T_f, 2)
    rotated = rotate(local, yaw.detach()[..., None, None])
    return centre.detach()[..., None, None, :] + rotated


def constant_velocity(velocity: Tensor, steps: int, step_dt_s: float) -> Tensor:
    """Constant-velocity displacements (..., T_f, 2): d(tau) = tau step_dt_s v for tau = 1 .. T_f,
    velocity (..., 2) m/s."""
    tau = torch.arange(1, steps + 1, dtype=velocity.dtype, device=velocity.device) * step_dt_s
    return tau[:, None] * velocity[..., None, :]


def shifted_forecast(traj: Tensor, tau_now: Tensor) -> Tensor:
    """The old best forecast shifted to now (docs/foresight.md B): d(tau) = p(tau_a + tau) - p(tau_a), tau = 1 .. T_f.

    traj (..., T_f + 1, 2+) positions of the old forecast for steps 0 .. T_f (current ego frame; only x, y
    used), tau_now (...) the step tau_a that is now for it (may be fractional). p(s) interpolates linearly
    between steps; beyond T_f it extends the last step's velocity: p(s) = p(T_f - 1) + (s - T_f + 1)
    (p(T_f) - p(T_f - 1)). Returns (..., T_f, 2).
    """
    pos = traj[..., :2]
    t_f = pos.shape[-2] - 1
    tau = tau_now.to(pos.dtype)[..., None]

    def at(s: Tensor) -> Tensor:                                       # s (..., S) -> (..., S, 2)
        lo = torch.floor(s).clamp(0, t_f - 1)
        w = (s - lo)[..., None]
        i = lo.long()[..., None].expand(*lo.shape, 2)
        p0 = torch.gather(pos, -2, i)
        p1 = torch.gather(pos, -2, i + 1)
        return p0 + w * (p1 - p0)

    steps = torch.arange(1, t_f + 1, dtype=pos.dtype, device=pos.device)
    return at(tau + steps) - at(tau)


def temporal_anchor_mode(centre: Tensor, velocity: Tensor, steps: int, step_dt_s: float,
                         old_traj: Tensor | None = None, tau_now: Tensor | None = None,
                         propagated: Tensor | None = None) -> Tensor:
    """The temporal-anchor mode (B, A, T_f, 2) in the ego frame, re-anchored at the detection centre.

    centre (B, A, 2), velocity (B, A, 2) predicted (vx, vy) m/s, old_traj (B, A, T_f + 1, 2+) the source
    entry's best forecast (any value where not propagated), tau_now (B, A) its step tau_a, propagated
    (B, A) bool. Propagated queries: centre + ``shifted_forecast``; fresh ones (or no memory):
    centre + ``constant_velocity``. Detached.
    """
    centre, velocity = centre.detach(), velocity.detach()
    disp = constant_velocity(velocity, steps, step_dt_s)
    if old_traj is not None:
        if tau_now is None or propagated is None:
            raise DataError("temporal anchors: old_traj needs tau_now and propagated")
        if old_traj.shape[-2] != steps + 1:
            raise DataError(f"temporal anchors: old_traj has {old_traj.shape[-2] - 1} steps, the decoder {steps}")
        shifted = shifted_forecast(old_traj.detach().to(disp.dtype), tau_now)
        disp = torch.where(propagated[..., None, None], shifted, disp)
    return centre[..., None, :] + disp


def source_forecasts(memory_traj: Tensor, tau: Tensor, age: Tensor, slot: Tensor) -> tuple[Tensor, Tensor]:
    """The old best forecasts (B, K, T_f + 1, 3) and their steps tau_a (B, K) of K selected temporal queries.

    memory_traj (B, T_h, K_mem, T_f + 1, 3) (``StreamingMemory.data['traj']``, already in the current ego
    frame), tau (T_h,) the step of each age, age (B, K) long 1-based and slot (B, K) long (``TemporalTokens``).
    """
    b = memory_traj.shape[0]
    rows = torch.arange(b, device=memory_traj.device)[:, None]
    a = (age.long() - 1).clamp(min=0)
    return memory_traj[rows, a, slot.long()], tau.to(memory_traj.device, memory_traj.dtype)[a]


def forecast_anchors(centre: Tensor, yaw: Tensor, cls: Tensor, velocity: Tensor, table: Tensor, steps: int,
                     step_dt_s: float, temporal_anchor: bool = True, old_traj: Tensor | None = None,
                     tau_now: Tensor | None = None, propagated: Tensor | None = None) -> Tensor:
    """Forecast anchors (B, A, M, T_f, 2), M = M_km + temporal_anchor: the ``kmeans_anchors`` then (last)
    the ``temporal_anchor_mode``. Inputs as those two functions; table (C, M_km, T_f, 2)."""
    if table.shape[-2] != steps:
        raise DataError(f"k-means anchors have {table.shape[-2]} steps, the decoder {steps}")
    parts = [kmeans_anchors(centre, yaw, cls, table)]
    if temporal_anchor:
        mode = temporal_anchor_mode(centre, velocity, steps, step_dt_s, old_traj, tau_now, propagated)
        parts.append(mode[:, :, None])
    return torch.cat(parts, 2)


def load_anchors(path: Path, config: Any) -> Tensor:
    """The per-class k-means table (C, M_km, T_f, 2) from an ``fsbench anchors`` file (its meta.json's
    groups, or the default groups); ConfigError when its modes / steps differ from the model's. ``config``:
    a model config with a ``forecast`` ``ForecastDecoderConfig`` (ForeSight's, TF's)."""
    path = Path(path)
    table, _, group_index = load_anchor_table(path)
    groups = anchor_groups(path)
    f = config.forecast
    if table.shape[1:3] != (f.kmeans_modes, f.future_steps):
        raise ConfigError(f"{path}: {table.shape[1]} modes x {table.shape[2]} steps, the model wants "
                          f"forecast.kmeans_modes {f.kmeans_modes} x future_steps {f.future_steps}; run "
                          f"`fsbench anchors --modes {f.kmeans_modes}` or change the config")
    return class_anchor_table(table, class_group_index(groups, group_index))
