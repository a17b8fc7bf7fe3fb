"""Predicted boxes as columns (:class:`Predictions`) and the value checks every input shares.

A submission JSON and a Parquet predictions table are read into the same columns and then
checked by the same vectorised :func:`check_values`, so both inputs accept exactly the same
boxes: finite positions, sizes > 0, a non-zero quaternion, velocities finite or NaN (NaN is how
the devkit writes an unknown velocity), scores finite and >= 0, forecasts finite with
probabilities finite and >= 0 (known class and attribute names: each reader, as it maps them to indices).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Final

import numpy as np

from fsbench.errors import DataError

NO_ATTRIBUTE: Final[int] = -1
"""The attribute index of a box without one (``attribute_name`` '')."""
NO_NUM_PTS: Final[int] = -1
"""The ``num_pts`` of a box whose input gives none."""
MAX_STEPS: Final[int] = 40
"""The most steps a forecast holds: the longest future build-gt makes and a profile scores (20 s at 2 Hz)."""
MAX_MODES: Final[int] = 64
"""The most modes a forecast holds (a profile's K and the anchors' modes are at most this many)."""


@dataclasses.dataclass(frozen=True)
class Predictions:
    """Predicted boxes as columns, in input order (P boxes, S samples with a key)."""

    sample_tokens: list[str]  # (S,) the samples, in input order (empty ones included)
    sample: np.ndarray  # (P,) int64 index into sample_tokens
    translation: np.ndarray  # (P, 3)
    size: np.ndarray  # (P, 3)
    rotation: np.ndarray  # (P, 4) w, x, y, z
    velocity: np.ndarray  # (P, 2), NaN allowed
    detection_class: np.ndarray  # (P,) int64 index into DETECTION_CLASSES
    score: np.ndarray  # (P,)
    attribute: np.ndarray  # (P,) int64 index into ATTRIBUTES, -1 for ''
    num_pts: np.ndarray  # (P,) int64, -1 where the input gives none
    meta: dict[str, Any]
    trajs: np.ndarray | None = None  # (P, M, T, 2) forecast positions (or offsets, as the meta says)
    trajs_prob: np.ndarray | None = None  # (P, M) mode probabilities, finite and >= 0
    track_id: np.ndarray | None = None  # (P,) int64 track of each box, -1 untracked (runs of tracking models)

    def __len__(self) -> int:
        return len(self.score)


def check_values(pred: Predictions, where: Callable[[int, str], str]) -> None:
    """Raise DataError for the first box whose values the format does not allow.

    ``where(row, field)`` names a box's field in the caller's terms (a JSON path, a table row).
    Every check runs over whole columns; only the message is built per box."""
    checks: list[tuple[str, np.ndarray, str]] = []
    for field in ("translation", "size", "rotation"):
        checks.append((field, ~np.isfinite(getattr(pred, field)).all(axis=1), "holds a NaN or infinite value"))
    checks += [
        ("size", ~(pred.size > 0).all(axis=1), "must be > 0 in every dimension"),
        ("rotation", ~(pred.rotation != 0).any(axis=1), "is the zero quaternion"),
        ("velocity", np.isinf(pred.velocity).any(axis=1),
         "is infinite (NaN is allowed for an unknown velocity, infinity is not)"),
        ("detection_score", np.isnan(pred.score), "must be a number"),
        ("detection_score", (pred.score < 0) | np.isinf(pred.score),
         ("must be finite and >= 0 (the official devkit crashes on negative scores: its interpolated confidence "
          "ends at 0, above them, and fails its 'descending' check); rescale the scores, e.g. with a sigmoid")),
    ]
    if pred.trajs is not None and pred.trajs_prob is not None:
        checks += [("trajs", ~np.isfinite(pred.trajs).all(axis=(1, 2, 3)), "holds a NaN or infinite value"),
                   ("trajs_prob", ~(np.isfinite(pred.trajs_prob) & (pred.trajs_prob >= 0)).all(axis=1),
                    "holds a probability that is not finite and >= 0")]
    bad = [(int(np.argmax(mask)), field, text) for field, mask, text in checks if mask.any()]
    if bad:
        row, field, text = min(bad, key=lambda b: b[0])
        raise DataError(f"{where(row, field)} {text}, found {_value(pred, row, field)}")


def _value(pred: Predictions, row: int, field: str) -> str:
    value = getattr(pred, "score" if field == "detection_score" else field)[row]
    text = repr(value.tolist() if isinstance(value, np.ndarray) else value.item())
    return text if len(text) <= 120 else text[:120] + "..."


def split_positions(pred: Predictions, split_tokens: list[str], source: object, split: str, gt_dir: object) -> np.ndarray:
    """The position (len(pred.sample_tokens),) of each of the run's samples among the ground
    truth's ``split_tokens``; a DataError naming ``source`` when a sample is not in the split."""
    index = {t: i for i, t in enumerate(split_tokens)}
    missing = [t for t in pred.sample_tokens if t not in index]
    if missing:
        raise DataError(f"{source}: {len(missing)} sample tokens of the detections are not samples of the "
                        f"ground truth's split ({split}, {gt_dir}; first: {missing[0]}); "
                        "run build-gt for the split the detections were made for")
    return np.array([index[t] for t in pred.sample_tokens], np.int64)
