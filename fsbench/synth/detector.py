"""A simulated camera detector over the synthetic ground truth.

A box of sample k is made only from the annotations of sample k (and, for a temporal velocity
estimate, of sample k-1) and the random stream (seed, preset, scene, k): it never looks at the
future, and changing later samples never changes it.

What it models: recall falling with distance and occlusion; localisation error growing with
distance and larger along the viewing ray (camera depth); size, yaw (with 180-degree flips) and
velocity noise; confusion between similar classes; duplicates; false positives; low-score
background boxes; scores that rise with box quality; at most ``max_boxes_per_sample`` boxes.
"""

from __future__ import annotations

import dataclasses
from types import MappingProxyType
from typing import Final, Mapping

import numpy as np

from fsbench.nuscenes.categories import (
    CATEGORY_TO_DETECTION_CLASS,
    CLASS_ATTRIBUTES,
    DETECTION_CLASSES,
)
from fsbench.synth.agents import SIZE_PRIORS
from fsbench.synth.config import DetectorPreset
from fsbench.synth.tokens import stream_seed
from fsbench.synth.world import SceneData

CONFUSIONS: Final[Mapping[str, tuple[tuple[str, float], ...]]] = MappingProxyType(
    {
        "car": (("truck", 0.7), ("construction_vehicle", 0.1), ("bus", 0.2)),
        "truck": (("car", 0.45), ("construction_vehicle", 0.2), ("trailer", 0.2), ("bus", 0.15)),
        "bus": (("truck", 0.8), ("trailer", 0.2)),
        "trailer": (("truck", 0.8), ("construction_vehicle", 0.2)),
        "construction_vehicle": (("truck", 0.7), ("trailer", 0.3)),
        "pedestrian": (("bicycle", 0.5), ("motorcycle", 0.2), ("traffic_cone", 0.3)),
        "motorcycle": (("bicycle", 0.9), ("pedestrian", 0.1)),
        "bicycle": (("motorcycle", 0.8), ("pedestrian", 0.2)),
        "traffic_cone": (("barrier", 0.6), ("pedestrian", 0.4)),
        "barrier": (("traffic_cone", 1.0),),
    }
)
"""Predicted class when a box's class is confused, with relative probabilities."""

CLASS_FREQUENCY: Final[Mapping[str, float]] = MappingProxyType(
    {
        "car": 0.43, "pedestrian": 0.18, "barrier": 0.13, "traffic_cone": 0.08, "truck": 0.08,
        "trailer": 0.02, "bus": 0.014, "construction_vehicle": 0.013, "motorcycle": 0.011,
        "bicycle": 0.01,
    }
)
"""Approximate nuScenes class frequencies, used for false positives."""

CLASS_SIZE: Final[Mapping[str, tuple[float, float, float]]] = MappingProxyType(
    {
        "car": SIZE_PRIORS["vehicle.car"][0],
        "truck": SIZE_PRIORS["vehicle.truck"][0],
        "bus": SIZE_PRIORS["vehicle.bus.rigid"][0],
        "trailer": SIZE_PRIORS["vehicle.trailer"][0],
        "construction_vehicle": SIZE_PRIORS["vehicle.construction"][0],
        "pedestrian": SIZE_PRIORS["human.pedestrian.adult"][0],
        "motorcycle": SIZE_PRIORS["vehicle.motorcycle"][0],
        "bicycle": SIZE_PRIORS["vehicle.bicycle"][0],
        "traffic_cone": SIZE_PRIORS["movable_object.trafficcone"][0],
        "barrier": SIZE_PRIORS["movable_object.barrier"][0],
    }
)
FP_RANGE_M: Final[float] = 55.0


@dataclasses.dataclass
class Detections:
    """Boxes of one scene, sorted by (sample, score descending). Arrays of length B."""

    sample: np.ndarray  # (B,) sample index in the scene
    translation: np.ndarray  # (B, 3)
    size: np.ndarray  # (B, 3) (w, l, h)
    yaw: np.ndarray  # (B,)
    velocity: np.ndarray  # (B, 2)
    detection_name: np.ndarray  # (B,)
    score: np.ndarray  # (B,)
    attribute_name: np.ndarray  # (B,)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


_CLASS_INDEX: Final[Mapping[str, int]] = MappingProxyType({c: i for i, c in enumerate(DETECTION_CLASSES)})
_ATTR_NAMES: Final[tuple[str, ...]] = ("",) + tuple(sorted({a for v in CLASS_ATTRIBUTES.values() for a in v}))
_ATTR_INDEX: Final[Mapping[str, int]] = MappingProxyType({a: i for i, a in enumerate(_ATTR_NAMES)})


def _tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cumulative confusion probabilities (C, C), valid attributes (C, A) and their count (C,)."""
    c = len(DETECTION_CLASSES)
    conf = np.zeros((c, c))
    for cls, options in CONFUSIONS.items():
        for target, p in options:
            conf[_CLASS_INDEX[cls], _CLASS_INDEX[target]] = p
    conf = np.cumsum(conf / conf.sum(axis=1, keepdims=True), axis=1)
    valid = np.zeros((c, len(_ATTR_NAMES)), dtype=bool)
    for cls, attrs in CLASS_ATTRIBUTES.items():
        for a in attrs:
            valid[_CLASS_INDEX[cls], _ATTR_INDEX[a]] = True
    return conf, valid, valid.sum(axis=1)


_CONFUSION_CDF, _VALID_ATTR, _N_ATTR = _tables()


def _confuse(u: np.ndarray, cls: np.ndarray) -> np.ndarray:
    """Confused class index for every class index in ``cls`` (N,), from uniforms ``u`` (N,)."""
    return np.minimum((u[:, None] > _CONFUSION_CDF[cls]).sum(axis=1), len(DETECTION_CLASSES) - 1)


def _attributes(u_pick: np.ndarray, u_err: np.ndarray, cls: np.ndarray, gt_attr: np.ndarray,
                error_prob: float) -> np.ndarray:
    """Attribute index per box: the GT one when it suits the predicted class, else (and with
    probability ``error_prob``) a random attribute of the class; 0 ('') for cones and barriers."""
    n_valid = _N_ATTR[cls]
    pick = (u_pick * np.maximum(n_valid, 1)).astype(np.int64)
    ranks = np.cumsum(_VALID_ATTR[cls], axis=1) - 1  # the pick-th valid attribute of the class
    random_attr = np.argmax((ranks == pick[:, None]) & _VALID_ATTR[cls], axis=1)
    keep = _VALID_ATTR[cls, gt_attr] & (u_err >= error_prob)
    return np.where(n_valid == 0, 0, np.where(keep, gt_attr, random_attr))


_CLASS_SIZE: Final[np.ndarray] = np.array([CLASS_SIZE[c] for c in DETECTION_CLASSES])
_CLASS_CDF: Final[np.ndarray] = np.cumsum([CLASS_FREQUENCY[c] for c in DETECTION_CLASSES]) / sum(
    CLASS_FREQUENCY.values())
N_UNIFORM: Final[int] = 8
N_NORMAL: Final[int] = 12


def _draws(seed: int, preset: str, scene: int, counts: np.ndarray, fp_rate: float, bg_rate: float):
    """Per-sample random blocks: each sample k has its own stream (seed, preset, scene, k).

    Returns uniforms (N, 8) and normals (N, 12) for the N annotation rows (sample order), the
    false-positive and background counts per sample, and uniforms (F, 8) / normals (F, 12) for
    the F = sum of those counts random boxes (sample order, false positives first).
    """
    blocks = []
    for k, n in enumerate(counts):
        rng = np.random.default_rng(stream_seed(seed, "detector", preset, scene, k))
        u, z = rng.random((n, N_UNIFORM)), rng.standard_normal((n, N_NORMAL))
        a, b = int(rng.poisson(fp_rate)), int(rng.poisson(bg_rate))
        blocks.append((u, z, a, b, rng.random((a + b, N_UNIFORM)), rng.standard_normal((a + b, N_NORMAL))))
    u, z, n_fp, n_bg, fu, fz = zip(*blocks)
    return (np.concatenate(u), np.concatenate(z), np.array(n_fp), np.array(n_bg),
            np.concatenate(fu), np.concatenate(fz))


def detect_scene(scene: SceneData, preset: DetectorPreset, seed: int) -> Detections:
    """Run the simulated detector on every sample of ``scene``.

    Vectorised over the scene's boxes; the boxes of sample k use only the annotations of
    samples k and k-1 and the random stream of sample k.
    """
    n_samples = len(scene.sample_time_s)
    det_class = np.array([_CLASS_INDEX.get(CATEGORY_TO_DETECTION_CLASS.get(c, ""), -1)
                          for c in scene.category], dtype=np.int64)
    same_prev = np.zeros(len(scene.agent), dtype=bool)
    same_prev[1:] = (scene.agent[1:] == scene.agent[:-1]) & (scene.sample[1:] == scene.sample[:-1] + 1)
    order = np.lexsort((scene.agent, scene.sample))
    rows = order[det_class[order] >= 0]
    k = scene.sample[rows]
    counts = np.bincount(k, minlength=n_samples)
    U, Z, n_fp, n_bg, FU, FZ = _draws(seed, preset.name, scene.index, counts,
                                      preset.false_positives_per_sample, preset.background_boxes_per_sample)
    rel = scene.translation[rows, :2] - scene.ego_xy[k]
    dist = np.maximum(np.linalg.norm(rel, axis=1), 0.5)
    vis = scene.camera_visible[rows]
    p_det = (preset.max_recall * _sigmoid((vis - preset.visibility_mid) / preset.visibility_scale)
             * _sigmoid((preset.range_mid_m - dist) / preset.range_scale_m))
    hit = U[:, 0] < p_det
    rows, rel, dist, vis, k, U, Z = rows[hit], rel[hit], dist[hit], vis[hit], k[hit], U[hit], Z[hit]
    ray = rel / dist[:, None]
    perp = np.stack([-ray[:, 1], ray[:, 0]], 1)
    depth_err = Z[:, 0] * (preset.depth_sigma_m + preset.depth_sigma_per_m * dist)
    lat_err = Z[:, 1] * (preset.lateral_sigma_m + preset.lateral_sigma_per_m * dist)
    err = ray * depth_err[:, None] + perp * lat_err[:, None]
    trans = scene.translation[rows].copy()
    trans[:, :2] += err
    trans[:, 2] += Z[:, 2] * (0.08 + 0.004 * dist)
    size = scene.size[rows] * np.exp(Z[:, 3:6] * preset.size_log_sigma)
    gt_cls = det_class[rows]
    is_ped = gt_cls == _CLASS_INDEX["pedestrian"]
    flip = U[:, 1] < preset.yaw_flip_prob
    yaw = scene.yaw[rows] + Z[:, 6] * preset.yaw_sigma_rad * np.where(is_ped, 3.0, 1.0) + np.pi * flip
    # temporal velocity: backward difference to the previous sample (never the next one)
    has_prev = same_prev[rows]
    vel = np.zeros((len(rows), 2))
    p = rows[has_prev]
    dt = scene.sample_time_s[scene.sample[p]] - scene.sample_time_s[scene.sample[p - 1]]
    vel[has_prev] = (scene.translation[p, :2] - scene.translation[p - 1, :2]) / dt[:, None]
    sig_v = (preset.velocity_sigma_mps + preset.velocity_sigma_per_m * dist) * np.where(has_prev, 1.0, 2.0)
    vel += Z[:, 7:9] * sig_v[:, None]
    confused = U[:, 2] < preset.class_confusion_prob
    cls = np.where(confused, _confuse(U[:, 3], gt_cls), gt_cls)
    gt_attr = np.array([_ATTR_INDEX.get(a, 0) for a in scene.attribute[rows]], dtype=np.int64)
    attrs = _attributes(U[:, 4], U[:, 5], cls, gt_attr, preset.attribute_error_prob)
    quality = np.exp(-((np.linalg.norm(err, axis=1) / (0.3 + 0.03 * dist)) ** 2))
    logit = (1.0 + 2.2 * (quality - 0.5) + 2.0 * (vis - 0.6) - 1.2 * dist / 50.0
             - 1.0 * confused - 0.6 * flip + Z[:, 9] * preset.score_noise)
    score = _sigmoid(logit)
    # duplicates of true detections, displaced and with a lower score
    dup = np.flatnonzero(U[:, 6] < preset.duplicate_prob)
    d_trans = trans[dup].copy()
    d_trans[:, :2] += Z[dup, 10:12] * 0.6
    d_score = score[dup] * (0.2 + 0.5 * U[dup, 7])
    # false positives (plausible scores) and background boxes (very low scores), per sample
    fk = np.repeat(np.arange(n_samples), n_fp + n_bg)
    # per sample: its false positives, then its background boxes
    is_bg = np.repeat(np.tile([False, True], n_samples), np.column_stack([n_fp, n_bg]).ravel())
    fcls = np.minimum(np.searchsorted(_CLASS_CDF, FU[:, 0], side="right"), len(DETECTION_CLASSES) - 1)
    r = FP_RANGE_M * np.sqrt(FU[:, 1])
    ang = np.pi * (2 * FU[:, 2] - 1)
    fxy = scene.ego_xy[fk] + np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
    fsize = _CLASS_SIZE[fcls] * np.exp(FZ[:, 0:3] * 0.15)
    ftrans = np.column_stack([fxy, fsize[:, 2] * 0.5 + FZ[:, 3] * 0.2])
    fyaw = np.pi * (2 * FU[:, 3] - 1)
    fscore = np.where(is_bg, (0.001 + 0.059 * FU[:, 4]) ** 1.5, _sigmoid(-1.6 + 0.8 * FZ[:, 4]))
    fattr = _attributes(FU[:, 5], np.zeros(len(fk)), fcls, np.zeros(len(fk), dtype=np.int64), 1.0)
    parts = [
        (k, trans, size, yaw, vel, cls, score, attrs),
        (k[dup], d_trans, size[dup], yaw[dup], vel[dup], cls[dup], d_score, attrs[dup]),
        (fk, ftrans, fsize, fyaw, FZ[:, 5:7], fcls, fscore, fattr),
    ]
    cols = [np.concatenate([part[i] for part in parts]) for i in range(8)]
    order = np.lexsort((-cols[6], cols[0]))  # by sample, then score descending
    cols = [c[order] for c in cols]
    # at most max_boxes_per_sample per sample: the rank of each box within its sample
    starts = np.searchsorted(cols[0], cols[0], side="left")
    keep = (np.arange(len(order)) - starts) < preset.max_boxes_per_sample
    cols = [c[keep] for c in cols]
    return Detections(sample=cols[0], translation=cols[1], size=cols[2],
                      yaw=np.angle(np.exp(1j * cols[3])), velocity=cols[4],
                      detection_name=np.array(DETECTION_CLASSES, dtype=object)[cols[5]],
                      score=cols[6], attribute_name=np.array(_ATTR_NAMES, dtype=object)[cols[7]])
