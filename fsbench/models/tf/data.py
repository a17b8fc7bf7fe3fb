"""Training data of TF: ground-truth agents with their histories and futures, per sample, in the
sample's ego frame (docs/foresight.md G: TF trains on ground-truth histories).

``GTAgents`` reads WORK/gt (samples.parquet: the LIDAR_TOP ego poses; boxes.parquet: the boxes with
their past and future columns) once, vectorised over the split, and keeps every box of a movable class
(``MOVABLE_CLASSES``: no traffic cones or barriers) with at least one valid future step whose ego-frame
centre lies inside the decoder's ``xy_range``. ``batch(samples)`` pads the agents of a few samples to
``TFInputs`` + targets; ``schedule`` is the seeded per-epoch order of the samples that have agents.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
from torch import Tensor

from fsbench.errors import DataError
from fsbench.eval.profiles import MOVABLE_CLASSES
from fsbench.io.parquet import read_table
from fsbench.models.foresight.data import boxes_to_ego, futures_to_ego, pose_matrices
from fsbench.models.tf.history import ego_offsets, gt_history
from fsbench.models.tf.model import TFInputs
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.runs.workspace import Workspace, workspace

GT_COLUMNS = ["sample_token", "detection_class", "translation_x", "translation_y", "translation_z", "rotation_w",
              "rotation_x", "rotation_y", "rotation_z", "past_xy", "past_valid", "past_time_s", "future_xy",
              "future_valid"]


def _fixed(table: pa.Table, name: str, width: int) -> np.ndarray:
    col = table.column(name).combine_chunks()
    return col.flatten().to_numpy(zero_copy_only=False).reshape(len(table), width)


@dataclasses.dataclass(frozen=True)
class TFBatch:
    """Inputs (``TFInputs``, B samples x A agents, padded) and targets: future (B, A, T_f, 2) displacements
    from the current centre (ego frame; 0 where invalid), future_valid (B, A, T_f) bool."""

    inputs: TFInputs
    future: Tensor
    future_valid: Tensor


class GTAgents:
    """The agents of one split (see the module docstring), as flat arrays sorted by sample."""

    def __init__(self, work: Path | Workspace, history_frames: int, xy_range: tuple[float, float, float, float],
                 future_steps: int) -> None:
        ws = workspace(work)
        ws.require_gt()
        hint = f"run `fsbench build-gt --work {ws.root}` first"
        s = read_table(ws.gt_samples, hint=hint)
        self.sample_tokens: list[str] = s.column("sample_token").to_pylist()
        index = {tok: i for i, tok in enumerate(self.sample_tokens)}

        def cols(t: pa.Table, prefix: str, comps: str) -> np.ndarray:
            return np.stack([t.column(f"{prefix}_{c}").to_numpy() for c in comps], 1).astype(np.float64)

        self.ego_pose = pose_matrices(cols(s, "ego_translation", "xyz"), cols(s, "ego_rotation", "wxyz"))
        t = read_table(ws.gt_boxes, hint=hint, columns=GT_COLUMNS)
        t = t.filter(pc.is_in(t.column("detection_class").cast("string"), value_set=pc.cast(list(MOVABLE_CLASSES),
                                                                                              "string")))
        steps = t.schema.field("future_valid").type.list_size
        if steps != future_steps:
            raise DataError(f"{ws.gt_boxes}: futures of {steps} steps, the model forecasts {future_steps}; rebuild "
                            f"the ground truth or change forecast.future_steps")
        past = t.schema.field("past_valid").type.list_size
        fut_valid = _fixed(t, "future_valid", steps).astype(bool)
        keep = fut_valid.any(1)
        t, fut_valid = t.filter(keep), fut_valid[keep]
        tokens = t.column("sample_token").to_pylist()
        if any(tok not in index for tok in tokens):
            raise DataError(f"{ws.gt_boxes}: boxes of samples missing from {ws.gt_samples}; rebuild with "
                            "`fsbench build-gt`")
        sample = np.array([index[tok] for tok in tokens], np.int64)
        cls_index = {c: i for i, c in enumerate(DETECTION_CLASSES)}
        cls = np.array([cls_index[c] for c in t.column("detection_class").to_pylist()], np.int64)
        centre = cols(t, "translation", "xyz")
        pose = self.ego_pose[sample]
        c_ego, yaw_ego, _ = boxes_to_ego(centre, cols(t, "rotation", "wxyz"), np.zeros((len(t), 2)), pose)
        hist_xy, hist_t, hist_valid = gt_history(_fixed(t, "past_xy", 2 * past).reshape(-1, past, 2),
                                                 _fixed(t, "past_valid", past).astype(bool),
                                                 _fixed(t, "past_time_s", past), centre[:, :2], history_frames)
        offsets = ego_offsets(hist_xy, hist_valid, centre, pose)
        fut = futures_to_ego(_fixed(t, "future_xy", 2 * steps).reshape(-1, steps, 2), centre, pose)
        fut = np.where(fut_valid[..., None], fut, 0.0)
        x0, y0, x1, y1 = xy_range
        inside = (c_ego[:, 0] >= x0) & (c_ego[:, 0] <= x1) & (c_ego[:, 1] >= y0) & (c_ego[:, 1] <= y1)
        order = np.flatnonzero(inside)[np.argsort(sample[inside], kind="stable")]
        self.sample, self.cls = sample[order], cls[order]
        self.centre, self.yaw = c_ego[order, :2], yaw_ego[order]
        self.offsets = offsets[order]
        self.time_s = np.where(hist_valid, hist_t, 0.0)[order]
        self.valid = hist_valid[order]
        self.future, self.future_valid = fut[order], fut_valid[order]
        self.starts = np.searchsorted(self.sample, np.arange(len(self.sample_tokens) + 1))

    def __len__(self) -> int:
        """Agents."""
        return len(self.sample)

    @property
    def samples_with_agents(self) -> np.ndarray:
        """(S',) the samples that have at least one agent."""
        return np.flatnonzero(np.diff(self.starts) > 0)

    def schedule(self, batch: int, seed: int, epoch: int) -> list[np.ndarray]:
        """Epoch ``epoch``'s batches: the samples with agents in the order of
        ``default_rng((seed, epoch)).permutation``, cut into chunks of ``batch`` (the last may be shorter)."""
        rows = self.samples_with_agents
        rows = rows[np.random.default_rng((seed, epoch)).permutation(len(rows))]
        return [rows[i:i + batch] for i in range(0, len(rows), batch)]

    def batch(self, samples: np.ndarray) -> TFBatch:
        """The agents of ``samples`` (B,), padded to the largest count A (padding: agent_valid False, zeros)."""
        counts = self.starts[np.asarray(samples) + 1] - self.starts[np.asarray(samples)]
        b, a = len(samples), int(counts.max(initial=0))
        t_h, t_f = self.valid.shape[1], self.future.shape[1]
        rows = np.concatenate([np.arange(self.starts[s], self.starts[s + 1]) for s in samples]) if b else \
            np.zeros(0, np.int64)
        bi = np.repeat(np.arange(b), counts)
        ai = np.arange(len(rows)) - np.repeat(np.cumsum(counts) - counts, counts)

        def pad(x: np.ndarray, shape: tuple[int, ...], dtype: type) -> Tensor:
            out = np.zeros((b, a, *shape), dtype)
            out[bi, ai] = x[rows]
            return torch.from_numpy(out)

        agent_valid = np.zeros((b, a), bool)
        agent_valid[bi, ai] = True
        inputs = TFInputs(pad(self.offsets, (t_h, 2), np.float32), pad(self.time_s, (t_h,), np.float32),
                          pad(self.valid, (t_h,), bool), pad(self.cls, (), np.int64), pad(self.centre, (2,), np.float32),
                          pad(self.yaw, (), np.float32), torch.from_numpy(agent_valid))
        return TFBatch(inputs, pad(self.future, (t_f, 2), np.float32), pad(self.future_valid, (t_f,), bool))


__all__ = ["GTAgents", "TFBatch"]
