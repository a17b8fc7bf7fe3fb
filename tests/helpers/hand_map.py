"""Hand-made nuScenes map expansion v1.3 documents for tests.

:func:`expansion_doc` turns a few lanes given as arcline paths into a complete file (every
top-level key, a rectangle polygon per lane, connectivity); :func:`straight` and :func:`arc`
make paths. :data:`HAND_MAP` is the map of tests/map: a straight lane A (0, 0) -> (10, 0), a left
quarter arc B and a right one C (connectors, radius 10, from A's end), D after B and E after C
(straight, 5 m, no successor), F parallel to A 3 m to its left ((-10, 3) -> (5, 3)), a
pedestrian crossing over x in [2.5, 4.5] and a stop line over x in [8.5, 9.5] of lane A.
"""

from __future__ import annotations

import math
from typing import Any

from fsbench.map.expansion import TOP_LEVEL_KEYS


def straight(x: float, y: float, yaw: float, length: float, shape: str = "LSR") -> dict[str, Any]:
    return {"start_pose": [x, y, yaw], "end_pose": [x + length * math.cos(yaw), y + length * math.sin(yaw), yaw],
            "shape": shape, "radius": 999.999, "segment_length": [0.0, length, 0.0]}


def arc(x: float, y: float, yaw: float, radius: float, angle: float) -> dict[str, Any]:
    """A circular arc turning by ``angle`` (> 0 left, < 0 right)."""
    return {"start_pose": [x, y, yaw], "end_pose": [0.0, 0.0, 0.0], "shape": "LSL" if angle > 0 else "RSR",
            "radius": radius, "segment_length": [radius * abs(angle), 0.0, 0.0]}


def _rect(doc: dict[str, Any], token: str, x0: float, y0: float, x1: float, y1: float) -> str:
    nodes = [f"{token}-n{i}" for i in range(4)]
    for t, (x, y) in zip(nodes, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]):
        doc["node"].append({"token": t, "x": x, "y": y})
    doc["polygon"].append({"token": f"{token}-poly", "exterior_node_tokens": nodes, "holes": []})
    return f"{token}-poly"


def expansion_doc(lanes: dict[str, list[dict]], connectors: dict[str, list[dict]] | None = None,
                  links: dict[str, list[str]] | None = None, *, ped_crossings: tuple = (),
                  stop_lines: tuple = ()) -> dict[str, Any]:
    """A v1.3 document: ``lanes`` / ``connectors`` token -> arcline paths, ``links`` token ->
    outgoing tokens (incoming lists derived), polygons given as (x0, y0, x1, y1) rectangles."""
    connectors = connectors or {}
    links = links or {}
    doc: dict[str, Any] = {k: [] for k in TOP_LEVEL_KEYS}
    doc.update(version="1.3", canvas_edge=[100.0, 100.0], arcline_path_3={}, connectivity={})
    for layer, group in (("lane", lanes), ("lane_connector", connectors)):
        for token, paths in group.items():
            xs = [p["start_pose"][0] for p in paths]
            ys = [p["start_pose"][1] for p in paths]
            poly = _rect(doc, token, min(xs) - 1, min(ys) - 1, max(xs) + 1, max(ys) + 1)
            rec: dict[str, Any] = {"token": token, "polygon_token": poly}
            if layer == "lane":
                rec |= {"lane_type": "CAR", "from_edge_line_token": f"{token}-from",
                        "to_edge_line_token": f"{token}-to",
                        "left_lane_divider_segments": [], "right_lane_divider_segments": []}
                doc["line"] += [{"token": f"{token}-from", "node_tokens": [f"{token}-n0", f"{token}-n1"]},
                                {"token": f"{token}-to", "node_tokens": [f"{token}-n2", f"{token}-n3"]}]
            doc[layer].append(rec)
            doc["arcline_path_3"][token] = paths
    tokens = list(lanes) + list(connectors)
    for token in tokens:
        doc["connectivity"][token] = {"incoming": [t for t in tokens if token in links.get(t, [])],
                                      "outgoing": list(links.get(token, []))}
    for layer, rects in (("ped_crossing", ped_crossings), ("stop_line", stop_lines)):
        for i, r in enumerate(rects):
            token = f"{layer}-{i}"
            rec = {"token": token, "polygon_token": _rect(doc, token, *r)}
            if layer == "stop_line":
                rec |= {"stop_line_type": "STOP_SIGN", "ped_crossing_tokens": [], "traffic_light_tokens": [],
                        "road_block_token": ""}
            else:
                rec["road_segment_token"] = None
            doc[layer].append(rec)
    return doc


HAND_MAP = expansion_doc(
    lanes={"A": [straight(0, 0, 0, 10)], "D": [straight(20, 10, math.pi / 2, 5)],
           "E": [straight(20, -10, -math.pi / 2, 5)], "F": [straight(-10, 3, 0, 15)]},
    connectors={"B": [arc(10, 0, 0, 10, math.pi / 2)], "C": [arc(10, 0, 0, 10, -math.pi / 2)]},
    links={"A": ["B", "C"], "B": ["D"], "C": ["E"]},
    ped_crossings=((2.5, -1, 4.5, 1),), stop_lines=((8.5, -1, 9.5, 1),))
