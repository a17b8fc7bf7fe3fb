"""The filters and bins that the detection and the forecast evaluations share, defined once.

Rules are numbered as in docs/protocols.md ("nuScenes detection: the devkit's rules"): class ranges
(rule 4), bike racks (rule 6).
Shapes: N boxes.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Final

import numpy as np
import pyarrow as pa

from fsbench.geometry import points_in_group_boxes
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.typing import BoolArray, FloatArray, IntArray, StrArray

if TYPE_CHECKING:
    from fsbench.eval.ground_truth import EvalGroundTruth
    from fsbench.eval.profiles import ForecastConfig

CYCLE_CLASSES: Final[tuple[int, ...]] = (DETECTION_CLASSES.index("bicycle"), DETECTION_CLASSES.index("motorcycle"))
"""The detection classes the bike-rack filter applies to (rule 6)."""
DISTANCE_BINS_M: Final[tuple[tuple[float, float], ...]] = ((0, 20), (20, 30), (30, 40), (40, 50))
"""Ego-distance bins [lo, hi) of the breakdowns, in metres."""
VISIBILITY_BINS: Final[dict[str, str]] = {"1": "0-40", "2": "40-60", "3": "60-80", "4": "80-100"}
"""nuScenes visibility tokens and the share of the object visible in the camera images (%)."""


# ---------------------------------------------------------------------------- filters
def class_ranges(ranges: Mapping[str, float]) -> FloatArray:
    """The range (C,) of each of :data:`DETECTION_CLASSES` from a class name -> metres map."""
    return np.array([ranges[c] for c in DETECTION_CLASSES], dtype=np.float64)


def in_class_range(cls: IntArray, ego_dist: FloatArray, ranges: Mapping[str, float]) -> BoolArray:
    """Whether each box (N,) lies closer to the ego than the range of its class (rule 4):
    ``ego_dist < range[cls]``; a class -1 (not evaluated) reads the first class's range."""
    return ego_dist < class_ranges(ranges)[np.maximum(cls, 0)]


def outside_bike_racks(keep: BoolArray, cls: IntArray, sample: IntArray, xyz: FloatArray,
                       gt: EvalGroundTruth) -> BoolArray:
    """``keep`` (N,) without the bicycles and motorcycles whose centre ``xyz`` (N, 3) lies in a
    bike rack of their sample ``sample`` (N,) (rule 6, the devkit's ``points_in_box``); only the
    kept cycles are tested."""
    out = keep.copy()
    cyc = np.flatnonzero(keep & np.isin(cls, CYCLE_CLASSES))
    racks = np.flatnonzero(gt.is_rack)
    in_rack = points_in_group_boxes(sample[cyc], xyz[cyc], gt.sample[racks], gt.translation[racks], gt.size[racks],
                                    gt.rotation[racks])
    out[cyc[in_rack]] = False
    return out


def passes_gate(score: FloatArray, cfg: ForecastConfig) -> BoolArray:
    """A forecast profile's score gate (N,): ``score >= score_gate`` (``>`` unless
    ``score_gate_inclusive``); what the forecast metrics, EPA and the per-sample false positives
    see."""
    return (score >= cfg.score_gate) if cfg.score_gate_inclusive else (score > cfg.score_gate)


# ---------------------------------------------------------------------------- bins
def distance_bin_label(lo: float, hi: float) -> str:
    """The label of the ego-distance bin [lo, hi): '20-30m'."""
    return f"{lo:g}-{hi:g}m"


def distance_bins(ego_dist: FloatArray, bins: tuple[tuple[float, float], ...] = DISTANCE_BINS_M) -> StrArray:
    """The label (N,) of each distance's bin; '>=50m' beyond the last bin, the first bin below it."""
    labels = np.array([distance_bin_label(lo, hi) for lo, hi in bins] + [f">={bins[-1][1]:g}m"], dtype=object)
    edges = np.array([hi for _, hi in bins])
    return labels[np.searchsorted(edges, ego_dist, side="right")]


def relabel(values: np.ndarray, mapping: dict[str, str], keep: bool = False) -> StrArray:
    """Each label (N,) mapped through ``mapping`` as an object array: 'unknown' where the label
    is null, '' or (without ``keep``) has no entry; with ``keep`` other labels stay as they are.
    One lookup per distinct label (Arrow's dictionary encoding)."""
    enc = pa.array(values, pa.string()).dictionary_encode()
    names = enc.dictionary.to_pylist()
    table = np.array([mapping.get(n, n if keep and n else "unknown") for n in names] + ["unknown"], dtype=object)
    idx = enc.indices.fill_null(len(names)).to_numpy(zero_copy_only=False)
    return table[idx]
