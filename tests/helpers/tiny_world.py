"""A hand-made, minimal nuScenes dataroot for table-layer tests.

One scene (``scene-0103``, in the official ``mini_val`` split) of 3 samples half a second apart,
a car seen in all 3 (its last annotation has two attributes), a pedestrian in the first 2 and an
animal (not an evaluated class) in the last one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

BASE_US = 1_533_000_000_000_000


def tiny_tables() -> dict[str, list[dict[str, Any]]]:
    """The tables of the tiny world as Python records (edit them to make bad inputs)."""
    samples = [f"sample-{i}" for i in range(3)]

    def chain(tokens: list[str], i: int) -> tuple[str, str]:
        return (tokens[i - 1] if i > 0 else "", tokens[i + 1] if i + 1 < len(tokens) else "")

    sample = [
        {"token": t, "timestamp": BASE_US + 500_000 * i, "prev": chain(samples, i)[0],
         "next": chain(samples, i)[1], "scene_token": "scene-a"}
        for i, t in enumerate(samples)
    ]
    sample_data = [
        {"token": f"sd-{i}", "sample_token": t, "ego_pose_token": f"ego-{i}",
         "calibrated_sensor_token": "cs-lidar", "timestamp": BASE_US + 500_000 * i,
         "fileformat": "pcd", "is_key_frame": True, "height": 0, "width": 0,
         "filename": f"samples/LIDAR_TOP/x__LIDAR_TOP__{i}.pcd.bin",
         "prev": f"sd-{i - 1}" if i else "", "next": f"sd-{i + 1}" if i < 2 else ""}
        for i, t in enumerate(samples)
    ]
    ego_pose = [
        {"token": f"ego-{i}", "timestamp": BASE_US + 500_000 * i,
         "translation": [100.0 + 2.0 * i, 200.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
        for i in range(3)
    ]
    car = [f"ann-car-{i}" for i in range(3)]
    ped = [f"ann-ped-{i}" for i in range(2)]

    def ann(token: str, tokens: list[str], i: int, sample_i: int, inst: str, xy: tuple[float, float],
            attrs: list[str], vis: str, lidar: int) -> dict[str, Any]:
        prev, nxt = chain(tokens, i)
        return {"token": token, "sample_token": samples[sample_i], "instance_token": inst,
                "visibility_token": vis, "attribute_tokens": attrs,
                "translation": [xy[0], xy[1], 0.9], "size": [1.9, 4.5, 1.7],
                "rotation": [1.0, 0.0, 0.0, 0.0], "prev": prev, "next": nxt,
                "num_lidar_pts": lidar, "num_radar_pts": 1}

    annotations = [
        ann(car[0], car, 0, 0, "inst-car", (110.0, 201.0), ["attr-moving"], "4", 120),
        ann(car[1], car, 1, 1, "inst-car", (115.0, 201.0), ["attr-moving"], "3", 90),
        ann(car[2], car, 2, 2, "inst-car", (120.0, 201.0), ["attr-moving", "attr-parked"], "2", 0),
        ann(ped[0], ped, 0, 0, "inst-ped", (105.0, 195.0), ["attr-walking"], "1", 5),
        ann(ped[1], ped, 1, 1, "inst-ped", (105.5, 195.0), [], "", 4),
        ann("ann-animal-0", ["ann-animal-0"], 0, 2, "inst-animal", (130.0, 190.0), [], "4", 2),
    ]
    return {
        "category": [
            {"token": "cat-car", "name": "vehicle.car", "description": ""},
            {"token": "cat-ped", "name": "human.pedestrian.adult", "description": ""},
            {"token": "cat-animal", "name": "animal", "description": ""},
        ],
        "attribute": [
            {"token": "attr-moving", "name": "vehicle.moving", "description": ""},
            {"token": "attr-parked", "name": "vehicle.parked", "description": ""},
            {"token": "attr-walking", "name": "pedestrian.moving", "description": ""},
        ],
        "visibility": [{"token": t, "level": lv, "description": ""}
                       for t, lv in (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))],
        "instance": [
            {"token": "inst-car", "category_token": "cat-car", "nbr_annotations": 3,
             "first_annotation_token": car[0], "last_annotation_token": car[2]},
            {"token": "inst-ped", "category_token": "cat-ped", "nbr_annotations": 2,
             "first_annotation_token": ped[0], "last_annotation_token": ped[1]},
            {"token": "inst-animal", "category_token": "cat-animal", "nbr_annotations": 1,
             "first_annotation_token": "ann-animal-0", "last_annotation_token": "ann-animal-0"},
        ],
        "sensor": [{"token": "sensor-lidar", "channel": "LIDAR_TOP", "modality": "lidar"}],
        "calibrated_sensor": [{"token": "cs-lidar", "sensor_token": "sensor-lidar",
                               "translation": [0.94, 0.0, 1.84], "rotation": [0.7071, 0.0, 0.0, -0.7071],
                               "camera_intrinsic": []}],
        "ego_pose": ego_pose,
        "log": [{"token": "log-a", "logfile": "n008-tiny", "vehicle": "n008", "date_captured": "2018-08-01",
                 "location": "boston-seaport"}],
        "scene": [{"token": "scene-a", "log_token": "log-a", "nbr_samples": 3,
                   "first_sample_token": samples[0], "last_sample_token": samples[-1],
                   "name": "scene-0103", "description": "tiny"}],
        "sample": sample,
        "sample_data": sample_data,
        "sample_annotation": annotations,
        "map": [{"token": "map-a", "log_tokens": ["log-a"], "category": "semantic_prior",
                 "filename": "maps/map-a.png"}],
    }


def write_tiny_dataroot(root: Path, version: str = "v1.0-mini",
                        tables: dict[str, list[dict[str, Any]]] | None = None) -> Path:
    """Write the tiny world (or ``tables``) under ``root/version``; returns ``root``."""
    folder = root / version
    folder.mkdir(parents=True, exist_ok=True)
    for name, records in (tables or tiny_tables()).items():
        (folder / f"{name}.json").write_text(json.dumps(records, indent=0))
    return root
