"""The anchors table that ``fsbench anchors`` writes (WORK/anchors/anchors.parquet and its meta.json),
read back for the forecasters that use it (the ``anchors`` built-in, ForeSight, TF)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fsbench.anchors.config import DEFAULT_GROUPS
from fsbench.errors import DataError
from fsbench.io.parquet import read_table


def load_anchor_table(path: Path, work: Path | None = None) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Anchors (G, M, T, 2), probabilities (G, M) and {group: index} from an anchors.parquet, in
    the file's group order; ``work``: the WORK the hints name (default: the file's, WORK/anchors/anchors.parquet)."""
    work = Path(work) if work is not None else path.parent.parent
    if not path.is_file():
        raise DataError(f"{path} does not exist: the anchors model needs k-means anchors; run "
                        f"`fsbench anchors --work {work}` first")
    table = read_table(path, hint=f"run `fsbench anchors --work {work}` again")
    for col in ("group", "mode", "frequency", "trajectory"):
        if col not in table.column_names:
            raise DataError(f"{path}: no column {col!r}; run `fsbench anchors --work {work}` again")
    groups = table.column("group").to_pylist()
    names = list(dict.fromkeys(groups))
    per = [groups.count(n) for n in names]
    if len(set(per)) != 1:
        raise DataError(f"{path}: groups with different numbers of modes {dict(zip(names, per))}")
    m = per[0]
    size = table.schema.field("trajectory").type.list_size
    traj = table.column("trajectory").combine_chunks().flatten().to_numpy().reshape(-1, size // 2, 2)
    mode = table.column("mode").to_numpy().astype(np.int64)
    freq = table.column("frequency").to_numpy().astype(np.float64)
    g_idx = np.array([names.index(x) for x in groups])
    anchors = np.zeros((len(names), m, size // 2, 2))
    probs = np.zeros((len(names), m))
    anchors[g_idx, mode] = traj
    probs[g_idx, mode] = freq
    probs[probs.sum(axis=1) <= 0] = 1.0 / m  # a group without trajectories: uniform
    return anchors, probs, {n: i for i, n in enumerate(names)}


def anchor_groups(path: Path) -> dict[str, list[str]]:
    """The class groups {group: [detection classes]} an anchors table was computed for: those of the
    meta.json beside ``path``, or :data:`~fsbench.anchors.config.DEFAULT_GROUPS` where it names none."""
    meta = Path(path).parent / "meta.json"
    groups = json.loads(meta.read_text()).get("config", {}).get("groups", {}) if meta.is_file() else {}
    return groups or {k: list(v) for k, v in DEFAULT_GROUPS.items()}
