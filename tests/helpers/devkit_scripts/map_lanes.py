"""Dump what the official devkit reads from map expansion files (devkit oracle script).

Usage::

    python map_lanes.py DATAROOT OUT_JSON RESOLUTION [RESOLUTION ...]

For every ``DATAROOT/maps/expansion/<location>.json`` (sorted), loads ``NuScenesMap(DATAROOT,
location)`` and writes a JSON object::

    {location: {
      "version": str, "n_lane": int, "n_lane_connector": int, "layer_counts": {layer: int},
      "lanes": [token, ...],              # lane tokens then lane-connector tokens, file order
      "poses": {"RES": {token: [[x, y, yaw], ...]}},   # NuScenesMap.discretize_lanes
      "outgoing": {token: [token, ...]}, "incoming": {token: [token, ...]},  # [] where ValueError
      "discretize_s": {"RES": seconds}    # the time of discretize_lanes over every lane
    }}

Runs inside the oracle virtual environment only.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from nuscenes.map_expansion.map_api import NuScenesMap


def connected(nmap: NuScenesMap, token: str, outgoing: bool) -> list[str]:
    try:
        return list(nmap.get_outgoing_lane_ids(token) if outgoing else nmap.get_incoming_lane_ids(token))
    except ValueError:
        return []


def main() -> None:
    dataroot, out = sys.argv[1], sys.argv[2]
    resolutions = [float(r) for r in sys.argv[3:]]
    dump = {}
    for path in sorted((Path(dataroot) / "maps" / "expansion").glob("*.json")):
        nmap = NuScenesMap(dataroot, path.stem)
        tokens = [r["token"] for r in nmap.lane] + [r["token"] for r in nmap.lane_connector]
        poses, times = {}, {}
        for res in resolutions:
            t0 = time.perf_counter()
            lanes = nmap.discretize_lanes(tokens, res)
            times[repr(res)] = time.perf_counter() - t0
            poses[repr(res)] = {t: [list(p) for p in v] for t, v in lanes.items()}
        dump[path.stem] = {
            "version": nmap.version, "n_lane": len(nmap.lane), "n_lane_connector": len(nmap.lane_connector),
            "layer_counts": {layer: len(getattr(nmap, layer)) for layer in nmap.layer_names},
            "lanes": tokens, "poses": poses, "discretize_s": times,
            "outgoing": {t: connected(nmap, t, True) for t in tokens},
            "incoming": {t: connected(nmap, t, False) for t in tokens},
        }
    Path(out).write_text(json.dumps(dump))


if __name__ == "__main__":
    main()
