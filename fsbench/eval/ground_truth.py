"""The ground truth of WORK/gt as the scoring reads it: one set of arrays shared by the detection
and the forecast evaluations, their filters and the comparison."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Final

import numpy as np
import pyarrow as pa

from fsbench.errors import DataError
from fsbench.io.parquet import read_table
from fsbench.nuscenes.categories import ATTRIBUTES, BICYCLE_RACK_CATEGORY, DETECTION_CLASSES
from fsbench.runs.workspace import Workspace, workspace

GT_COLUMNS: Final[list[str]] = [
    "annotation_token", "sample_token", "category_name", "detection_class", "attribute_name", "num_attributes",
    "visibility_token", "num_lidar_pts", "num_radar_pts", "translation_x", "translation_y", "translation_z",
    "size_w", "size_l", "size_h", "rotation_w", "rotation_x", "rotation_y", "rotation_z", "velocity_x",
    "velocity_y", "ego_dist", "in_bike_rack", "motion_label"]


@dataclasses.dataclass(frozen=True)
class EvalGroundTruth:
    """The ground truth of WORK/gt as arrays: the split's samples and every annotation."""

    sample_tokens: pa.Array  # (S,)
    ego_xy: np.ndarray  # (S, 2) LIDAR_TOP ego pose of each sample
    token: pa.Array  # (N,) annotation tokens
    sample: np.ndarray  # (N,) index into sample_tokens
    detection_class: np.ndarray  # (N,) index into DETECTION_CLASSES, -1 when not evaluated
    is_rack: np.ndarray  # (N,)
    translation: np.ndarray  # (N, 3)
    size: np.ndarray
    rotation: np.ndarray
    velocity: np.ndarray  # (N, 2)
    num_pts: np.ndarray
    attribute: np.ndarray  # (N,) index into ATTRIBUTES, -1 for ''
    num_attributes: np.ndarray
    ego_dist: np.ndarray
    in_bike_rack: np.ndarray
    visibility: np.ndarray  # (N,) visibility token ('' none)
    motion_label: np.ndarray
    checksum_source: Path
    category: np.ndarray | None = None
    """(N,) nuScenes category names (object), where a protocol reads them (MFEval's pre-filter
    pairs predictions with police cars, which are no detection class); None in hand-made ground truth."""


def load_ground_truth(work: Path | Workspace, *, threads: bool = True) -> EvalGroundTruth:
    """Read WORK/gt/{samples,boxes}.parquet for scoring (``threads``: pyarrow's, else one core)."""
    ws = workspace(work)
    hint = "run `fsbench build-gt` first"
    samples = read_table(ws.gt_samples, hint=hint, columns=["sample_token", "ego_translation_x", "ego_translation_y"],
                         threads=threads)
    boxes = read_table(ws.gt_boxes, hint=hint, columns=GT_COLUMNS, threads=threads)
    tokens = samples.column("sample_token").combine_chunks()
    s_idx = pa.compute.index_in(boxes.column("sample_token"), value_set=tokens)
    if s_idx.null_count:
        raise DataError(f"{ws.gt_boxes}: boxes of samples missing from samples.parquet; rebuild "
                        "the ground truth with `fsbench build-gt`")

    def col(name: str) -> np.ndarray:
        return boxes.column(name).combine_chunks().to_numpy(zero_copy_only=False)

    def names_to_index(name: str, vocab: tuple[str, ...]) -> np.ndarray:
        idx = pa.compute.index_in(boxes.column(name), value_set=pa.array(vocab))
        return idx.fill_null(-1).combine_chunks().to_numpy(zero_copy_only=False).astype(np.int64)

    return EvalGroundTruth(
        sample_tokens=tokens,
        ego_xy=np.stack([samples.column("ego_translation_x").to_numpy(),
                         samples.column("ego_translation_y").to_numpy()], axis=1),
        token=boxes.column("annotation_token").combine_chunks(),
        sample=s_idx.combine_chunks().to_numpy(zero_copy_only=False).astype(np.int64),
        detection_class=names_to_index("detection_class", DETECTION_CLASSES),
        is_rack=col("category_name") == BICYCLE_RACK_CATEGORY,
        translation=np.stack([col(f"translation_{c}") for c in "xyz"], axis=1),
        size=np.stack([col(f"size_{c}") for c in "wlh"], axis=1),
        rotation=np.stack([col(f"rotation_{c}") for c in "wxyz"], axis=1),
        velocity=np.stack([col("velocity_x"), col("velocity_y")], axis=1),
        num_pts=col("num_lidar_pts").astype(np.int64) + col("num_radar_pts").astype(np.int64),
        attribute=names_to_index("attribute_name", ATTRIBUTES),
        num_attributes=col("num_attributes").astype(np.int64),
        ego_dist=col("ego_dist"),
        in_bike_rack=col("in_bike_rack").astype(bool),
        visibility=col("visibility_token").astype(object),
        motion_label=col("motion_label").astype(object),
        checksum_source=ws.gt,
        category=col("category_name").astype(object),
    )
