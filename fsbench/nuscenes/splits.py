"""Official and custom nuScenes splits, by scene name.

Official splits are the public scene-name lists of nuscenes-devkit 1.2.0
(``nuscenes/utils/splits.py``), shipped as ``fsbench/nuscenes/data/splits.json``. Custom splits
follow the devkit >= 1.1.11 convention: ``<dataroot>/<version>/splits.json`` maps split names to
lists of scene names; a custom split may not reuse an official split's name.
"""

from __future__ import annotations

import functools
import json
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Final, Mapping

import orjson
import pandas as pd

from fsbench.errors import DataError

VERSION_SPLITS: Final[Mapping[str, tuple[str, ...]]] = MappingProxyType(
    {
        "v1.0-trainval": ("train", "val", "train_detect", "train_track"),
        "v1.0-test": ("test",),
        "v1.0-mini": ("mini_train", "mini_val"),
    }
)
"""Official splits that each public version may be evaluated on (the devkit's ``load_gt`` rule)."""

CUSTOM_SPLITS_FILE: Final[str] = "splits.json"


def version_of_split(split: str) -> str:
    """The public version whose official splits include ``split`` (``mini_val``: v1.0-mini), else
    v1.0-trainval (its splits, ``all`` and custom splits)."""
    return next((v for v, splits in VERSION_SPLITS.items() if split in splits), "v1.0-trainval")


@functools.lru_cache(maxsize=1)
def official_splits() -> Mapping[str, tuple[str, ...]]:
    """Official split name -> scene names, in the devkit's order."""
    raw = resources.files("fsbench.nuscenes").joinpath("data/splits.json").read_bytes()
    data = json.loads(raw)["splits"]
    return MappingProxyType({k: tuple(v) for k, v in data.items()})


def custom_splits(table_root: Path) -> dict[str, tuple[str, ...]]:
    """Custom splits of ``<dataroot>/<version>/splits.json``; empty when that file is absent."""
    path = Path(table_root) / CUSTOM_SPLITS_FILE
    if not path.is_file():
        return {}
    try:
        data = orjson.loads(path.read_bytes())
    except orjson.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected an object mapping split names to lists of scene names")
    out: dict[str, tuple[str, ...]] = {}
    for name, scenes in data.items():
        if name in official_splits():
            raise DataError(
                f"{path}: custom split '{name}' has the name of an official split; rename it"
            )
        if not isinstance(scenes, list) or not all(isinstance(s, str) for s in scenes):
            raise DataError(f"{path}: split '{name}' must be a list of scene names")
        out[name] = tuple(scenes)
    return out


def known_splits(version: str, table_root: Path) -> dict[str, tuple[str, ...]]:
    """Splits usable with ``version``: its official splits (all of them for a non-public version
    name) followed by the custom ones."""
    official = official_splits()
    names = VERSION_SPLITS.get(version, tuple(official))
    out = {n: official[n] for n in names}
    out.update(custom_splits(table_root))
    return out


def split_scene_names(version: str, table_root: Path, split: str) -> tuple[str, ...]:
    """Scene names of ``split`` for ``version``; raises DataError listing the known splits."""
    splits = known_splits(version, table_root)
    if split not in splits:
        other = [v for v, names in VERSION_SPLITS.items() if split in names]
        why = f" (it belongs to {other[0]})" if other else ""
        raise DataError(
            f"split '{split}' is not available for {version}{why}; known splits: "
            f"{', '.join(splits)}"
        )
    return splits[split]


def select_split(scenes: pd.DataFrame, version: str, table_root: Path, split: str) -> pd.DataFrame:
    """Rows of the scene table that belong to ``split``; raises DataError when there are none."""
    names = split_scene_names(version, table_root, split)
    chosen = scenes[scenes["name"].isin(names)]
    if chosen.empty:
        sample = ", ".join(scenes["name"].head(3))
        raise DataError(
            f"split '{split}' selects none of the {len(scenes)} scenes in {table_root} "
            f"(they are named {sample}...); choose a split that names them or add a custom split "
            f"to {Path(table_root) / CUSTOM_SPLITS_FILE}"
        )
    return chosen


__all__ = [
    "CUSTOM_SPLITS_FILE",
    "VERSION_SPLITS",
    "custom_splits",
    "known_splits",
    "official_splits",
    "select_split",
    "split_scene_names",
]
