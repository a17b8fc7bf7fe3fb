"""The joint streaming memory queue (docs/foresight.md part B).

One entry per past frame, newest first (age a = 1 .. T_h), each holding the K queries pushed at
that frame: best-mode forecast features and positions, the box, class logits and score (the DP
ablation stores the detection feature at every step and the box's extrapolation as positions). At every new
frame the stored geometry is moved into the current ego frame (paper Eq. 1), each entry is read at
the forecast step that is "now" for it, and the top-K of the K*T_h candidates become the frame's
temporal queries. Everything stored is detached. The maths are pure functions; ``StreamingMemory``
only holds the tensors and orders the calls.

Poses are ego -> global, either 4x4 matrices (B, 4, 4) or (translation (B, 3), quaternion (B, 4),
w x y z as nuScenes). Yaw pairs are (sin, cos), as in the 10-d box code.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from fsbench.errors import DataError
from fsbench.models.foresight.config import MemoryConfig

BOX_FIELDS = 7
"""Stored box: (w, l, h) in metres, (sin yaw, cos yaw), (vx, vy) in m/s."""


# ----------------------------------------------------------------------------------------------
# Pure geometry


def pose_matrix(translation: Tensor, rotation: Tensor) -> Tensor:
    """Ego -> global 4x4 poses (B, 4, 4) float64 from translations (B, 3) and quaternions (B, 4)
    (w, x, y, z; normalised here)."""
    q = rotation.to(torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rot = torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)
    out = torch.zeros(q.shape[:-1] + (4, 4), dtype=torch.float64, device=q.device)
    out[..., :3, :3] = rot
    out[..., :3, 3] = translation.to(torch.float64)
    out[..., 3, 3] = 1.0
    return out


def as_pose_matrix(pose: Tensor | tuple[Tensor, Tensor]) -> Tensor:
    """A pose (B, 4, 4) or (translation (B, 3), quaternion (B, 4)) as (B, 4, 4) float64."""
    if isinstance(pose, tuple):
        return pose_matrix(*pose)
    if pose.ndim != 3 or pose.shape[-2:] != (4, 4):
        raise DataError(f"ego_pose: expected (B, 4, 4) or (translation, quaternion), got shape {tuple(pose.shape)}")
    return pose.to(torch.float64)


def rigid_inverse(pose: Tensor) -> Tensor:
    """Inverse (B, 4, 4) of rigid transforms (B, 4, 4): [R^T, -R^T t]."""
    rot_t = pose[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(pose)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ pose[..., :3, 3:4]).squeeze(-1)
    out[..., 3, 3] = 1.0
    return out


def ego_motion(prev_pose: Tensor, cur_pose: Tensor) -> Tensor:
    """Paper Eq. 1: T = T_ego,t^-1 . T_ego,t-1 (B, 4, 4), mapping previous-ego points to the current ego
    frame, from ego -> global poses (B, 4, 4) of the previous and the current frame."""
    return rigid_inverse(cur_pose) @ prev_pose


def transform_points(transform: Tensor, points: Tensor) -> Tensor:
    """p' = R p + t for points (B, ..., 3) under transforms (B, 4, 4); same shape and dtype as points."""
    b = points.shape[0]
    t = transform.to(points.dtype)
    flat = points.reshape(b, -1, 3)
    out = flat @ t[:, :3, :3].transpose(-1, -2) + t[:, None, :3, 3]
    return out.reshape(points.shape)


def rotate_xy(transform: Tensor, vectors: Tensor) -> Tensor:
    """v' = (R [vx, vy, 0])_xy for planar vectors (B, ..., 2) (velocities) under transforms (B, 4, 4)."""
    b = vectors.shape[0]
    rot = transform[:, :3, :2].to(vectors.dtype)          # the columns that multiply vx, vy
    flat = vectors.reshape(b, -1, 2)
    out = (flat @ rot.transpose(-1, -2))[..., :2]
    return out.reshape(vectors.shape)


def rotate_yaw_pairs(transform: Tensor, sin_cos: Tensor) -> Tensor:
    """Yaw pairs (sin, cos) (B, ..., 2) of headings rotated by transforms (B, 4, 4): the heading
    (cos, sin, 0) rotated by R, its x-y part renormalised."""
    heading = rotate_xy(transform, sin_cos.flip(-1))       # (cos', sin')
    heading = heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return heading.flip(-1)


# ----------------------------------------------------------------------------------------------
# Pure forecast-to-now and selection


def step_of_age(history_frames: int, frame_dt_s: float, step_dt_s: float) -> Tensor:
    """tau_a = a * frame_dt_s / step_dt_s for a = 1 .. T_h: (T_h,) float64."""
    ages = torch.arange(1, history_frames + 1, dtype=torch.float64)
    return ages * (frame_dt_s / step_dt_s)


def _at_step(x: Tensor, index: Tensor) -> Tensor:
    """x (B, T_h, K, S, E) read at step index[a] (T_h,) of every age: (B, T_h, K, E)."""
    b, t_h, k, _, e = x.shape
    idx = index.to(x.device).view(1, t_h, 1, 1, 1).expand(b, t_h, k, 1, e)
    return torch.gather(x, 3, idx).squeeze(3)


@dataclasses.dataclass(frozen=True)
class TemporalTokens:
    """Temporal tokens, n = K*T_h of them (index (a - 1) * K + k) or the K selected ones.

    feat (B, n, D), centre (B, n, 3), yaw (B, n, 2) (sin, cos), velocity (B, n, 2) m/s, size (B, n, 3)
    (w, l, h), cls (B, n, C) logits, score (B, n) decayed confidence, valid (B, n) bool, age (B, n)
    long (a, 1-based), slot (B, n) long (k).
    """

    feat: Tensor
    centre: Tensor
    yaw: Tensor
    velocity: Tensor
    size: Tensor
    cls: Tensor
    score: Tensor
    valid: Tensor
    age: Tensor
    slot: Tensor

    def gather(self, index: Tensor) -> TemporalTokens:
        """The tokens at index (B, k) long."""
        def take(x: Tensor) -> Tensor:
            if x.ndim == 2:
                return torch.gather(x, 1, index)
            return torch.gather(x, 1, index[..., None].expand(-1, -1, x.shape[-1]))
        return TemporalTokens(**{f.name: take(getattr(self, f.name)) for f in dataclasses.fields(self)})


def forecast_to_now(traj: Tensor, feat: Tensor, box: Tensor, cls: Tensor, score: Tensor, valid: Tensor,
                    tau: Tensor, conf_decay: float, step_dt_s: float, static_min_disp_m: float,
                    box_motion: bool = False) -> TemporalTokens:
    """Read every stored query at the forecast step that is now for its entry (docs/foresight.md B).

    Inputs: traj (B, T_h, K, T_f+1, 3) best-mode positions for tau = 0 .. T_f (current ego frame),
    feat (B, T_h, K, T_f, D) for tau = 1 .. T_f, box (B, T_h, K, 7), cls (B, T_h, K, C),
    score (B, T_h, K), valid (B, T_h, K) bool, tau (T_h,) the step of each age.

    With lo = floor(tau), w = tau - lo and s = ceil(tau):
    centre = (1 - w) traj[lo] + w traj[lo + 1]; feature likewise between steps max(lo, 1) and lo + 1
    (there is no feature at tau = 0); tangent g = traj[s] - traj[s - 1]; yaw = atan2(g_y, g_x), the
    stored yaw where |g_xy| < static_min_disp_m; velocity = g_xy / step_dt_s; size stored;
    score = score * conf_decay ** (a - 1); valid &= tau <= T_f. Output: K*T_h tokens, age-major.

    ``box_motion`` (the DP ablation, ``propagation: direct_*``): yaw and velocity are the stored box's
    (already in the current ego frame, ``StreamingMemory.pre_update``), not the tangent's: the traj is
    then an extrapolation of the box, and a static or reversing object keeps its heading and the
    detector's velocity estimate.
    """
    b, t_h, k, s1, _ = traj.shape
    t_f = s1 - 1
    dev = traj.device
    tau = tau.to(torch.float64)
    in_range = tau <= t_f + 1e-9                                             # (T_h,)
    tau_c = torch.where(in_range, tau, torch.full_like(tau, float(t_f)))
    lo = torch.floor(tau_c + 1e-9).long().clamp(0, t_f)
    w = (tau_c - lo.to(torch.float64)).clamp(0.0, 1.0)
    hi = (lo + 1).clamp(max=t_f)
    seg = torch.ceil(tau_c - 1e-9).long().clamp(1, t_f)
    w_p = w.to(traj.dtype).to(dev).view(1, t_h, 1, 1)
    centre = (1 - w_p) * _at_step(traj, lo) + w_p * _at_step(traj, hi)
    f_lo, f_hi = (lo.clamp(min=1) - 1), (hi.clamp(min=1) - 1)
    w_f = w.to(feat.dtype).to(dev).view(1, t_h, 1, 1)
    token_feat = (1 - w_f) * _at_step(feat, f_lo) + w_f * _at_step(feat, f_hi)
    tangent = (_at_step(traj, seg) - _at_step(traj, seg - 1))[..., :2]
    length = tangent.norm(dim=-1, keepdim=True)
    moving = length >= static_min_disp_m
    if box_motion:
        yaw, velocity = box[..., 3:5], box[..., 5:7]
    else:
        yaw = torch.where(moving, tangent.flip(-1) / length.clamp_min(1e-12), box[..., 3:5])
        velocity = tangent / step_dt_s
    decay = (conf_decay ** torch.arange(t_h, dtype=torch.float64)).to(score.dtype).to(dev)
    ok = valid & in_range.to(dev).view(1, t_h, 1)
    age = torch.arange(1, t_h + 1, device=dev).view(1, t_h, 1).expand(b, t_h, k)
    slot = torch.arange(k, device=dev).view(1, 1, k).expand(b, t_h, k)

    def flat(x: Tensor) -> Tensor:
        return x.reshape(b, t_h * k, *x.shape[3:])

    return TemporalTokens(feat=flat(token_feat), centre=flat(centre), yaw=flat(yaw), velocity=flat(velocity),
                          size=flat(box[..., :3]), cls=flat(cls), score=flat(score * decay.view(1, t_h, 1)),
                          valid=flat(ok), age=flat(age), slot=flat(slot))


def select_top_k(score: Tensor, valid: Tensor, k: int, per_frame: int, last_frame: bool) -> Tensor:
    """Indices (B, k) long of the k best candidates by score (B, n) among the valid (B, n) ones,
    best first; ties keep the candidate order (stable sort); invalid candidates come last.
    ``last_frame`` restricts the candidates to the first ``per_frame`` (the newest entry)."""
    allowed = valid.clone()
    if last_frame:
        allowed[:, per_frame:] = False
    keyed = torch.where(allowed, score, torch.full_like(score, float("-inf")))
    order = torch.sort(keyed, dim=1, descending=True, stable=True).indices
    return order[:, :k]


# ----------------------------------------------------------------------------------------------
# The queue


@dataclasses.dataclass(frozen=True)
class MemoryEntry:
    """What one frame pushes: the K kept queries of every batch slot.

    feat (B, K, T_f, D), traj (B, K, T_f+1, 3) current-ego positions (tau = 0 is the detection
    centre), box (B, K, 7) (w, l, h, sin, cos, vx, vy), cls (B, K, C) logits, score (B, K),
    valid (B, K) bool.
    """

    feat: Tensor
    traj: Tensor
    box: Tensor
    cls: Tensor
    score: Tensor
    valid: Tensor


class StreamingMemory:
    """FIFO of T_h entries per batch slot, newest first, stored as stacked tensors (B, T_h, K, ...).

    Per frame: ``pre_update`` (resets, Eq. 1), ``temporal_tokens`` / ``select`` (forecast-to-now,
    top-K), then ``push`` of the frame's kept queries. A slot resets (every entry invalid) on a new
    scene or clip, on its first frame, or when the time since its previous frame is above
    ``max_gap_s`` or negative. ``box_motion``: ``forecast_to_now`` reads yaw and velocity from the stored
    box (the DP ablation, whose entries hold a box extrapolation instead of a forecast).
    """

    FIELDS = ("feat", "traj", "box", "cls", "score", "valid")

    def __init__(self, config: MemoryConfig, batch: int, width: int, classes: int,
                 dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu",
                 box_motion: bool = False) -> None:
        self.config = config
        self.box_motion = box_motion
        c, b, t_h, k, t_f = config, batch, config.history_frames, config.temporal_queries, config.future_steps
        self.shapes = {"feat": (b, k, t_f, width), "traj": (b, k, t_f + 1, 3), "box": (b, k, BOX_FIELDS),
                       "cls": (b, k, classes), "score": (b, k), "valid": (b, k)}
        self.data = {name: torch.zeros((b, t_h) + shape[1:], dtype=torch.bool if name == "valid" else dtype,
                                       device=device) for name, shape in self.shapes.items()}
        self.prev_pose = torch.eye(4, dtype=torch.float64, device=device).expand(b, 4, 4).clone()
        self.prev_stamp_s = torch.zeros(b, dtype=torch.float64, device=device)
        self.has_prev = torch.zeros(b, dtype=torch.bool, device=device)
        self.tau = step_of_age(t_h, c.frame_dt_s, c.step_dt_s)

    def pre_update(self, ego_pose: Tensor | tuple[Tensor, Tensor], stamp_s: Tensor, new_scene: Tensor) -> Tensor:
        """Start a frame: reset slots, then move every kept entry into the new ego frame (Eq. 1).

        ego_pose: (B, 4, 4) or (translation (B, 3), quaternion (B, 4)), ego -> global at this frame;
        stamp_s (B,) seconds; new_scene (B,) bool. Returns the slots reset (B,) bool.
        """
        pose = as_pose_matrix(ego_pose).to(self.prev_pose.device)
        stamp = stamp_s.to(torch.float64).to(self.prev_pose.device)
        b = self.prev_pose.shape[0]
        if pose.shape[0] != b or stamp.shape != (b,) or new_scene.shape != (b,):
            raise DataError(f"pre_update: ego_pose, stamp_s and new_scene must have batch {b}, got "
                            f"{pose.shape[0]}, {tuple(stamp.shape)}, {tuple(new_scene.shape)}")
        gap = stamp - self.prev_stamp_s
        keep = self.has_prev & ~new_scene.to(self.has_prev.device) & (gap <= self.config.max_gap_s) & (gap >= 0)
        motion = torch.where(keep.view(b, 1, 1), ego_motion(self.prev_pose, pose),
                             torch.eye(4, dtype=torch.float64, device=pose.device))
        d = self.data
        d["traj"] = transform_points(motion, d["traj"])
        d["box"] = torch.cat([d["box"][..., :3], rotate_yaw_pairs(motion, d["box"][..., 3:5]),
                              rotate_xy(motion, d["box"][..., 5:7])], -1)
        for name in self.FIELDS:
            d[name] = torch.where(keep.view((b,) + (1,) * (d[name].ndim - 1)), d[name], torch.zeros_like(d[name]))
        self.prev_pose, self.prev_stamp_s = pose, stamp
        self.has_prev = torch.ones_like(self.has_prev)
        return ~keep

    def temporal_tokens(self) -> TemporalTokens:
        """The K*T_h forecast-to-now tokens of the current frame (``forecast_to_now``)."""
        d, c = self.data, self.config
        return forecast_to_now(d["traj"], d["feat"], d["box"], d["cls"], d["score"], d["valid"], self.tau,
                               c.conf_decay, c.step_dt_s, c.static_min_disp_m, self.box_motion)

    def select(self, tokens: TemporalTokens | None = None) -> TemporalTokens:
        """The K temporal queries q_prop: top-K of the tokens by decayed score (``select_top_k``), each with
        its source (age, slot)."""
        tokens = self.temporal_tokens() if tokens is None else tokens
        c = self.config
        index = select_top_k(tokens.score, tokens.valid, c.temporal_queries, c.temporal_queries,
                             c.temporal_select == "last_frame")
        return tokens.gather(index)

    def push(self, entry: MemoryEntry) -> None:
        """Push the frame's kept queries as the newest entry (detached); the oldest falls out."""
        if self.config.history_frames == 0:
            return
        for name in self.FIELDS:
            value = getattr(entry, name)
            if tuple(value.shape) != self.shapes[name]:
                raise DataError(f"MemoryEntry.{name}: expected shape {self.shapes[name]}, got {tuple(value.shape)}")
            old = self.data[name]
            self.data[name] = torch.cat([value.detach().to(old.dtype)[:, None], old[:, :-1]], 1)
