"""The maps of a ground truth: the map expansion file of every location of the split's logs,
imported into lane graphs that ``fsbench build-gt`` writes beside the ground truth
(``WORK/gt/map/<location>/``, docs/formats.md "HD map").

A location is found as the devkit finds it: scene -> ``log_token`` -> ``log.location`` ->
``DATAROOT/maps/expansion/<location>.json``. A dataroot without a ``maps/expansion`` folder has
no maps (the ground truth is written without them); with the folder, every location of the
split needs its file.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Final

import pandas as pd

from fsbench.errors import DataError
from fsbench.map.expansion import read_expansion
from fsbench.map.graph import GraphConfig, LaneGraph, build_lane_graph, read_lane_graph

log = logging.getLogger(__name__)

EXPANSION_DIR: Final[tuple[str, str]] = ("maps", "expansion")


def expansion_path(dataroot: Path, location: str) -> Path:
    """DATAROOT/maps/expansion/<location>.json."""
    return Path(dataroot).joinpath(*EXPANSION_DIR, f"{location}.json")


def import_maps(dataroot: Path, scenes: pd.DataFrame, config: GraphConfig | None = None) -> dict[str, LaneGraph]:
    """The lane graph of every location of ``scenes`` (columns ``location``, ``log_token``), by
    location (sorted); {} when the dataroot has no ``maps/expansion`` folder. DataError naming the
    file and a log of that location when a file is missing."""
    folder = Path(dataroot).joinpath(*EXPANSION_DIR)
    if not folder.is_dir():
        log.info("%s does not exist: the ground truth has no HD map", folder)
        return {}
    by_location = scenes.groupby("location", sort=True)["log_token"].first()
    for location, log_token in by_location.items():
        path = expansion_path(dataroot, str(location))
        if not path.is_file():
            raise DataError(f"{path}: no map expansion file for location {location!r} of log {log_token} "
                            f"(nuScenes map expansion v1.3 or later; or remove {folder} to build without maps)")
    return {str(loc): build_lane_graph(read_expansion(expansion_path(dataroot, str(loc))), config)
            for loc in by_location.index}


def maps_meta(graphs: dict[str, LaneGraph], scenes: pd.DataFrame) -> dict[str, Any]:
    """The ``map`` entry of WORK/gt/meta.json: per location its map_meta row and the node, pose
    and edge counts, and the location of every scene of the split."""
    return {
        "locations": {loc: {**g.meta, "nodes": g.n_nodes, "poses": len(g.poses), "edges": len(g.edge_src)}
                      for loc, g in graphs.items()},
        "scene_location": {str(t): str(loc) for t, loc in zip(scenes["token"], scenes["location"])
                           if str(loc) in graphs},
    }


class MapStore:
    """The lane graphs of WORK/gt/map, read on first use per location (None for a scene whose
    location has none: a ground truth built without maps)."""

    def __init__(self, root: Path, meta: dict[str, Any]) -> None:
        self.root = root
        info = meta.get("map") or {}
        self.scene_location: dict[str, str] = dict(info.get("scene_location", {}))
        self.locations: list[str] = sorted(info.get("locations", {}))
        self.cache: dict[str, LaneGraph] = {}

    def for_location(self, location: str) -> LaneGraph | None:
        if location not in self.locations:
            return None
        if location not in self.cache:
            self.cache[location] = read_lane_graph(self.root / location)
        return self.cache[location]

    def for_scene(self, scene_token: str) -> LaneGraph | None:
        loc = self.scene_location.get(scene_token)
        return None if loc is None else self.for_location(loc)
