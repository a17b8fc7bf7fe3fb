"""``fsbench anchors``: k-means forecast anchors per class group from WORK/gt.

Trajectories are agent-centric: translated to the box's current centre and rotated by minus its
current yaw, so +x points along the heading and +y to its left (metres).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import warnings
from pathlib import Path
from typing import Any, Final

import numpy as np
import orjson
import pyarrow as pa
import torch
from tqdm import tqdm

from fsbench.version import __version__
from fsbench.anchors.config import AnchorConfig
from fsbench.anchors.kmeans import kmeans
from fsbench.geometry import rotate_2d
from fsbench.gt.build import fixed_list
from fsbench.io.atomic import atomic_directory, atomic_write_bytes
from fsbench.io.parquet import read_table, write_table
from fsbench.runs.workspace import Workspace, workspace

log = logging.getLogger(__name__)

FALLBACK_NOTE: Final[str] = (
    "fewer trajectories than modes: every trajectory is its own anchor and the remaining modes "
    "are the stationary trajectory (all zeros) with count 0")


class FewTrajectoriesWarning(UserWarning):
    """A class group has fewer trajectories than modes (see :data:`FALLBACK_NOTE`)."""


@dataclasses.dataclass
class Anchors:
    table: pa.Table  # group, mode, count, frequency, fallback, trajectory (T*2)
    meta: dict[str, Any]
    trajectories: dict[str, np.ndarray]  # group -> (M, T, 2)


def agent_centric(future_xy: np.ndarray, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Futures (N, T, 2) in each agent's frame at t0: ``R(-yaw) (p - p0)``."""
    return rotate_2d(future_xy - xy[:, None, :], -yaw[:, None])


def compute_anchors(boxes: pa.Table, config: AnchorConfig, device: torch.device | None = None, *,
                    progress: bool = False) -> Anchors:
    """k-means anchors of every class group (in the config's group order) from a boxes table
    (a progress bar over the groups with ``progress``)."""
    device = device or torch.device("cuda" if torch.cuda.is_available() else "cpu")
    steps = boxes.schema.field("future_valid").type.list_size
    cls = boxes.column("detection_class").to_numpy(zero_copy_only=False)
    n_future = boxes.column("num_future").to_numpy()
    valid = boxes.column("future_valid").combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(-1, steps)
    rows_out: list[dict[str, Any]] = []
    trajectories: dict[str, np.ndarray] = {}
    group_meta: dict[str, Any] = {}
    bar = tqdm(config.groups.items(), desc="anchors k-means", unit="group", disable=None if progress else True,
               leave=False)  # on a terminal only
    for g, (group, classes) in enumerate(bar):
        bar.set_postfix_str(group)
        in_group = np.isin(cls, list(classes))
        keep = in_group & ((n_future == steps) if config.full_future_only else valid.any(axis=1))
        rows = np.flatnonzero(keep)
        fut = boxes.column("future_xy").take(pa.array(rows)).combine_chunks().flatten().to_numpy().reshape(-1, steps, 2)
        xy = np.stack([boxes.column("translation_x").to_numpy()[rows], boxes.column("translation_y").to_numpy()[rows]], 1)
        yaw = boxes.column("yaw").to_numpy()[rows]
        traj = agent_centric(fut, xy, yaw)
        if not config.full_future_only:  # pad a short future with its last position
            idx = np.maximum.accumulate(np.where(valid[rows], np.arange(steps), 0), axis=1)
            traj = np.take_along_axis(traj, idx[..., None].repeat(2, axis=2), axis=1)
        n = len(traj)
        fallback = n < config.modes
        if fallback:
            warnings.warn(f"anchors: group {group!r} has {n} trajectories for {config.modes} modes; "
                          f"{FALLBACK_NOTE}", FewTrajectoriesWarning, stacklevel=2)
            centers = np.zeros((config.modes, steps, 2))
            centers[:n] = traj
            counts = np.zeros(config.modes, dtype=np.int64)
            counts[:n] = 1
            inertia, iterations = 0.0, 0
        else:
            x = torch.from_numpy(traj.reshape(n, -1)).to(device=device, dtype=torch.float64)
            res = kmeans(x, config.modes, seed=config.seed + g, n_init=config.n_init, max_iter=config.max_iter,
                         tol=config.tol)
            centers = res.centers.cpu().numpy().reshape(config.modes, steps, 2)
            counts = np.bincount(res.labels.cpu().numpy(), minlength=config.modes)
            inertia, iterations = res.inertia, res.iterations
        # modes by decreasing count (ties: by the end point's distance, then x, y) for a stable order
        end = centers[:, -1]
        order = np.lexsort((end[:, 1], end[:, 0], np.hypot(end[:, 0], end[:, 1]), -counts))
        centers, counts = centers[order], counts[order]
        trajectories[group] = centers
        for m in range(config.modes):
            rows_out.append({"group": group, "mode": m, "count": int(counts[m]),
                             "frequency": float(counts[m] / max(n, 1)), "fallback": fallback,
                             "trajectory": centers[m]})
        group_meta[group] = {"classes": list(classes), "trajectories": int(n), "fallback": fallback,
                             "inertia": inertia, "iterations": iterations,
                             "mean_squared_error_m2": inertia / max(n, 1) / steps}
    table = pa.table({
        "group": pa.array([r["group"] for r in rows_out], pa.string()),
        "mode": pa.array([r["mode"] for r in rows_out], pa.int16()),
        "count": pa.array([r["count"] for r in rows_out], pa.int64()),
        "frequency": pa.array([r["frequency"] for r in rows_out], pa.float64()),
        "fallback": pa.array([r["fallback"] for r in rows_out], pa.bool_()),
        "trajectory": fixed_list(np.stack([r["trajectory"] for r in rows_out]), pa.float64()),
    })
    meta = {
        "fsbench_version": __version__,
        "config": config.to_json(),
        "steps": int(steps),
        "groups": group_meta,
        "frame": "agent-centric at t0: x along the heading, y to its left, metres",
        "fallback_rule": FALLBACK_NOTE,
        "device": device.type,
    }
    return Anchors(table=table, meta=meta, trajectories=trajectories)


def anchors_png(anchors: Anchors) -> bytes:
    """anchors.png: every group's anchors in the agent frame, with the trajectories per mode."""
    import fsbench.plots as plots

    t = anchors.table
    group, count = t.column("group").to_pylist(), t.column("count").to_numpy()
    counts = {g: count[np.array(group) == g] for g in anchors.trajectories}
    k = anchors.meta["config"]
    title = f"Forecast anchors: k-means of ground-truth futures per class group (seed {k.get('seed')})"
    return plots.png_bytes(plots.anchors_figure(anchors.trajectories, counts, title))


def run_anchors(work: Path | Workspace, config: AnchorConfig, *, progress: bool = True) -> Anchors:
    """Read WORK/gt/boxes.parquet, compute the anchors, write WORK/anchors/ atomically."""
    ws = workspace(work)
    ws.require_gt()
    boxes_path = ws.gt_boxes
    needed = ["detection_class", "num_future", "future_valid", "future_xy", "translation_x",
              "translation_y", "yaw"]
    boxes = read_table(boxes_path, hint=f"run fsbench build-gt --work {ws.root}", columns=needed)
    anchors = compute_anchors(boxes, config, progress=progress)
    anchors.meta["gt"] = {"path": str(boxes_path),
                          "sha256": hashlib.sha256(boxes_path.read_bytes()).hexdigest()}
    with atomic_directory(ws.anchors, overwrite=True) as tmp:
        write_table(anchors.table, tmp / ws.anchors_file.name, dictionary=["group"])
        atomic_write_bytes(tmp / "meta.json", orjson.dumps(anchors.meta, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS))
        atomic_write_bytes(tmp / "anchors.png", anchors_png(anchors))
    log.info("anchors: %s", {g: m["trajectories"] for g, m in anchors.meta["groups"].items()})
    return anchors
