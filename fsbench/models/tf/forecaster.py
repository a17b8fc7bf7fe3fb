"""TF as an ``fsbench predict`` forecaster: ``--model tf``.

``TFForecaster`` streams one scene: ``reset(scene)`` forgets the tracks (``Tracker.reset``; ids keep
counting over the run); ``step(frame)`` runs the tracker on the frame's detections (global frame, the
sample's time in seconds; its ``min_score`` is the score gate: detections below it are not tracked), takes
``Tracker.history()`` (T_h = the model's ``history_frames``), turns it into ego-frame offsets
(``history.tracker_history`` + ``ego_offsets``; an untracked detection has its current position only), runs
the model (B = 1, under ``torch.inference_mode``) and returns every detection's box unchanged with
M = kmeans_modes modes x T_f steps in the global frame, probabilities = softmax of the last layer's mode
logits, and the track ids (``Output.track_id``, -1 untracked), which the runner keeps in the run's
``track_id`` column.

``build`` is the ``BUILTINS["tf"]`` entry (imported lazily). Config keys: ``checkpoint`` (WORK/models/NAME or
its ``checkpoint/``; required), ``anchors`` (default WORK/anchors/anchors.parquet), ``tracker`` (a tracker
preset name or .json path; default the checkpoint's ``tracker``), ``device`` (cpu | cuda), ``threads``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fsbench.errors import ConfigError, DataError
from fsbench.models.foresight.data import boxes_to_ego, points_to_global, pose_matrices
from fsbench.models.foresight.forecaster import checkpoint_dir, device_and_threads
from fsbench.models.tf.history import ego_offsets, tracker_history
from fsbench.models.tf.model import TFInputs, TrackingForecaster
from fsbench.models.tf.train import load_checkpoint
from fsbench.models.training import CHECKPOINT, sha256
from fsbench.predict.protocol import STEP_S, Frame, ModelContext, Output
from fsbench.runs.workspace import Workspace
from fsbench.tracking import Tracker, TrackerConfig, load_tracker_config


def frame_inputs(frame: Frame, history: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[TFInputs, np.ndarray]:
    """(inputs B = 1, the ego pose (4, 4)) of a frame's N boxes and their histories (xy (N, T_h, 2) global,
    time_s (N, T_h) relative, valid (N, T_h)): centres and yaws in the sample's ego frame, offsets by
    ``ego_offsets``; as ``data.GTAgents`` builds them in training."""
    b = frame.boxes
    n = len(b)
    pose = pose_matrices(frame.ego_translation[None], frame.ego_rotation[None])[0]
    poses = np.broadcast_to(pose, (n, 4, 4))
    centre, yaw, _ = boxes_to_ego(b.translation, b.rotation, np.zeros((n, 2)), poses)
    xy, time_s, valid = history
    offsets = ego_offsets(xy, valid, b.translation, poses)

    def t(x: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.from_numpy(np.array(x, copy=True))[None].to(dtype)

    inputs = TFInputs(t(offsets), t(np.where(valid, time_s, 0.0)), t(valid, torch.bool), t(b.detection_class, torch.long),
                      t(centre[:, :2]), t(yaw), torch.ones(1, n, dtype=torch.bool))
    return inputs, pose


class TFForecaster:
    """A loaded ``TrackingForecaster`` with its tracker as a streaming ``Forecaster`` (module docstring)."""

    def __init__(self, model: TrackingForecaster, tracker: TrackerConfig, device: str = "cpu") -> None:
        c = model.config
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.modes, self.steps = c.forecast.kmeans_modes, c.forecast.future_steps
        self.tracker = Tracker(dataclasses.replace(tracker, history_frames=c.history_frames))

    def reset(self, scene_token: str) -> None:
        self.tracker.reset()

    def step(self, frame: Frame) -> Output:
        b = frame.boxes
        now = frame.timestamp * 1e-6
        ids = self.tracker.step(b.translation[:, :2], b.velocity, b.detection_class, b.score, now)
        n = len(b)
        if n == 0:
            return Output(np.zeros((0, self.modes, self.steps, 2)), np.zeros((0, self.modes)), track_id=ids)
        history = tracker_history(self.tracker.history(), b.translation[:, :2], now)
        inputs, pose = frame_inputs(frame, history)
        with torch.inference_mode():
            out = self.model(inputs.to(self.device))
        waypoints = out.waypoints[0, -1].to("cpu", torch.float64).numpy()        # (N, M, T_f, 2) ego
        logits = out.logits[0, -1].to("cpu", torch.float64).numpy()             # (N, M)
        centre_ego = inputs.centre[0].to(torch.float64).numpy()
        trajs = points_to_global(waypoints, centre_ego, b.translation, pose)
        shifted = np.exp(logits - logits.max(1, keepdims=True))
        return Output(trajs, shifted / shifted.sum(1, keepdims=True), track_id=ids)


def build(config: dict[str, Any], ctx: ModelContext) -> tuple[TFForecaster, dict[str, Any], dict[str, Any]]:
    """``BUILTINS["tf"]``: (forecaster, resolved config, inputs {checkpoint, checkpoint_config, anchors})."""
    known = ("checkpoint", "anchors", "tracker", "device", "threads")
    unknown = sorted(set(config) - set(known))
    if unknown:
        raise ConfigError(f"model tf: unknown configuration keys {unknown}; known: {', '.join(known)}")
    ckpt = checkpoint_dir(config.get("checkpoint"), "tf", "TF", "fsbench train --model tf")
    anchors = Path(config.get("anchors") or Workspace(ctx.work).anchors_file)
    device, threads = device_and_threads(config, "tf")
    try:
        model, meta = load_checkpoint(ckpt, anchors, device=device)
    except (ConfigError, DataError) as exc:
        raise type(exc)(f"model tf: {exc}") from None
    if model.config.forecast.step_dt_s != STEP_S:
        raise ConfigError(f"model tf: {ckpt / 'config.json'} forecasts every {model.config.forecast.step_dt_s} s; "
                          f"runs are scored at {STEP_S} s steps")
    tracker_name = config.get("tracker", model.config.tracker)
    if not isinstance(tracker_name, str) or not tracker_name:
        raise ConfigError(f"model tf: tracker must be a tracker preset name or a .json path, got {tracker_name!r}")
    try:
        tracker = load_tracker_config(tracker_name)
    except ConfigError as exc:
        raise ConfigError(f"model tf: {exc}") from None
    forecaster = TFForecaster(model, tracker, device)
    weights = ckpt / "model.safetensors"
    resolved = {"checkpoint": str(ckpt), "anchors": str(anchors), "device": device, "threads": threads,
                "tracker": forecaster.tracker.config.to_json(), "model": model.config.to_json(),
                "epoch": meta.get("epoch"), "modes": forecaster.modes, "steps": forecaster.steps}
    inputs = {"checkpoint": {"path": str(weights), "sha256": sha256(weights)},
              "checkpoint_config": {"path": str(ckpt / "config.json"), "sha256": sha256(ckpt / "config.json")},
              "anchors": {"path": str(anchors), "sha256": sha256(anchors)}}
    return forecaster, resolved, inputs


__all__ = ["CHECKPOINT", "TFForecaster", "build", "frame_inputs"]
