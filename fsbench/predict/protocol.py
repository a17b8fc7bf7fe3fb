"""What ``fsbench predict`` hands a forecaster and what it expects back.

The runner walks every scene of WORK/gt in time order and, per sample, calls
``model.step(frame)`` with a :class:`Frame`; the model answers an :class:`Output`. A model is
anything with the :class:`Forecaster` shape (a ``typing.Protocol``: no base class needed):

- ``modes`` (M) and ``steps`` (T): fixed for the whole run;
- ``reset(scene_token)``: called at the start of every scene, before its first ``step``;
- ``step(frame) -> Output``: forecasts for the sample's boxes.

Every array is numpy float64 (int64 for indices), global frame, metres, seconds. The frame's
arrays are read-only views: copy before changing them. An :class:`Output` may hold numpy arrays
or torch tensors (any device); the runner converts and checks them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from fsbench.geometry import quaternion_to_matrix, quaternion_to_yaw
from fsbench.map.graph import LaneGraph
from fsbench.map.query import nodes_within
from fsbench.nuscenes.categories import ATTRIBUTES, DETECTION_CLASSES

STEP_S: float = 0.5
"""Seconds between forecast steps (the nuScenes key-frame rate, 2 Hz): step k is at k * 0.5 s."""


@dataclasses.dataclass(frozen=True)
class ModelContext:
    """What ``fsbench predict`` hands the builder of a built-in model besides its configuration."""

    work: Path
    steps: int  # the ground truth's future steps (default of ``steps``)


@dataclasses.dataclass(frozen=True)
class Boxes:
    """N boxes of one sample, as columns (global frame)."""

    translation: np.ndarray  # (N, 3) box centres
    size: np.ndarray  # (N, 3) width, length, height
    rotation: np.ndarray  # (N, 4) quaternion w, x, y, z
    velocity: np.ndarray  # (N, 2) m/s; NaN where the detector gives none
    score: np.ndarray  # (N,) detection scores, >= 0
    detection_class: np.ndarray  # (N,) int64 index into DETECTION_CLASSES
    attribute: np.ndarray  # (N,) int64 index into ATTRIBUTES, -1 for none
    num_pts: np.ndarray  # (N,) int64, -1 where unknown

    def __len__(self) -> int:
        return len(self.score)

    @property
    def yaw(self) -> np.ndarray:
        """(N,) heading of each box's length axis (rad, counter-clockwise from +x)."""
        return quaternion_to_yaw(self.rotation)

    @property
    def class_names(self) -> np.ndarray:
        """(N,) detection class names (``car``, ``pedestrian``, ...)."""
        return np.asarray(DETECTION_CLASSES, dtype=object)[self.detection_class]

    @property
    def attribute_names(self) -> np.ndarray:
        """(N,) attribute names, '' for none."""
        return np.asarray([*ATTRIBUTES, ""], dtype=object)[self.attribute]

    def take(self, rows: np.ndarray) -> Boxes:
        """The boxes at ``rows`` (an index or boolean mask), e.g. to drop some."""
        return Boxes(**{f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self)})


@dataclasses.dataclass(frozen=True)
class Frame:
    """One sample as the runner hands it to a forecaster."""

    scene_token: str
    scene_name: str
    sample_token: str
    index_in_scene: int  # 0, 1, ... in time order
    timestamp: int  # µs
    scene_time_s: float  # seconds since the scene's first sample
    ego_translation: np.ndarray  # (3,) ego pose at the LIDAR_TOP key frame, global
    ego_rotation: np.ndarray  # (4,) w, x, y, z
    sensor_translation: np.ndarray  # (3,) LIDAR_TOP calibrated sensor, in the ego frame
    sensor_rotation: np.ndarray  # (4,)
    boxes: Boxes  # the sample's detections, in the detections file's order
    lanes: LaneGraph | None  # the lane graph of the scene's map (WORK/gt/map); None where build-gt had none
    step_s: float = STEP_S

    def nearby_lanes(self, radius_m: float = 80.0) -> tuple[np.ndarray, np.ndarray]:
        """The lane nodes with a pose within ``radius_m`` of the ego ((M,) node ids of
        :attr:`lanes`, nearest first, and (M,) distances); empty without a map. The node's poses
        are ``lanes.node_poses(i)``; ``fsbench.map.query`` has the other queries."""
        if self.lanes is None:
            return np.zeros(0, np.int64), np.zeros(0)
        return nodes_within(self.lanes, self.ego_translation[:2], radius_m)

    @property
    def ego_to_global(self) -> np.ndarray:
        """(4, 4) homogeneous transform of the ego frame into the global frame."""
        return _transform(self.ego_translation, self.ego_rotation)

    @property
    def lidar_to_global(self) -> np.ndarray:
        """(4, 4) homogeneous transform of the LIDAR_TOP frame into the global frame."""
        return self.ego_to_global @ _transform(self.sensor_translation, self.sensor_rotation)


def _transform(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(q[None])[0]
    m[:3, 3] = t
    return m


@dataclasses.dataclass(frozen=True)
class Output:
    """A forecaster's answer for one sample.

    ``trajs`` (N, M, T, 2): M future paths per box, absolute global xy at T steps of
    :data:`STEP_S` after the sample; ``probs`` (N, M): finite, >= 0 (need not sum to 1).
    ``boxes``: None keeps the frame's boxes (N = their number); a :class:`Boxes` replaces them,
    so a model may refine, drop or add boxes (N = its length). ``track_id`` (N,) int64, optional:
    the track of each box (-1: untracked), kept in the run's ``track_id`` column; a model gives it
    for every sample or for none.
    """

    trajs: Any
    probs: Any
    boxes: Boxes | None = None
    track_id: Any = None


@runtime_checkable
class Forecaster(Protocol):
    """A streaming forecaster (see the module docstring)."""

    modes: int
    steps: int

    def reset(self, scene_token: str) -> None:
        """Forget the previous scene; the next ``step`` is the first sample of ``scene_token``."""

    def step(self, frame: Frame) -> Output:
        """Forecasts for ``frame.boxes`` (or for the boxes the output carries)."""
