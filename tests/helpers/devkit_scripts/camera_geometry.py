"""Check rendered camera images and their masks against the devkit's geometry (devkit oracle script).

Usage::

    python camera_geometry.py DATAROOT VERSION OUT_JSON

For every key-frame camera image of every sample (its instance mask under
``DATAROOT/masks/<channel>/<image stem>.png``, value k + 1 for ``sample['anns'][k]``):

- the devkit's boxes in the camera frame (``get_sample_data(..., BoxVisibility.NONE)``) and their
  corners projected by ``view_points(..., normalize=True)``; for each mask pixel of a box whose 8
  corners are in front of the camera (depth > 0), how far the pixel's square [i, i + 1] x
  [j, j + 1] lies outside the 2-D box of the projected corners (0 when inside);
- an independent ray caster: the ray through each pixel centre, ``K^-1 (i + 0.5, j + 0.5, 1)``,
  against every devkit box (slab test in the box frame); the nearest box hit must be the mask's
  box. Bicycle racks are drawn as an open frame, so they never count as occluders, and a rack
  pixel of the mask must be hit by the rack with no other box nearer;
- per annotation, the number of pixels whose ray hits it (all cameras; racks excepted) and of
  mask pixels, for the visibility check;
- ``lidar2img``: intrinsic (padded to 4 x 4) times the devkit's ``transform_matrix`` chain
  camera <- ego (camera row) <- global <- ego (LIDAR_TOP row) <- LIDAR_TOP, and the box corners
  in the LIDAR_TOP frame (``get_sample_data(lidar token)``) with their pixels in this camera.

Writes a JSON object with ``images`` (per image: sample_data token, lidar2img, mismatches),
``worst_outside_px``, ``worst_centre_outside_px``, ``mask_pixels``, ``boxes_2d``,
``pixels_checked``, ``mismatches`` (total), ``annotations`` (token -> {"hit": int, "mask": int,
"category": str, "visibility": str}) and ``corners`` (per image and annotation: lidar-frame and
pixel corners). Runs inside the oracle virtual environment only.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np  # noqa: E402
from nuscenes import NuScenes  # noqa: E402
from nuscenes.utils.geometry_utils import BoxVisibility, transform_matrix, view_points  # noqa: E402
from PIL import Image  # noqa: E402
from pyquaternion import Quaternion  # noqa: E402

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
RACK = "static_object.bicycle_rack"


def pose(record: dict[str, Any], inverse: bool) -> np.ndarray:
    return transform_matrix(record["translation"], Quaternion(record["rotation"]), inverse=inverse)


def ray_hits(boxes: list, width: int, height: int, intrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry depth (B, H W) of the ray of every pixel into every box (inf where it misses)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.linalg.inv(intrinsic) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    rays = rays / rays[2:3]
    depth = np.full((len(boxes), u.size), np.inf)
    for b, box in enumerate(boxes):
        rot = box.rotation_matrix  # box -> camera
        half = np.array([box.wlh[1], box.wlh[0], box.wlh[2]]) / 2.0  # along the box's x (length), y, z
        origin = rot.T @ (-box.center)
        d = rot.T @ rays  # (3, P)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half[:, None] - origin[:, None]) / d
            t2 = (half[:, None] - origin[:, None]) / d
        t_in = np.nanmax(np.minimum(t1, t2), axis=0)
        t_out = np.nanmin(np.maximum(t1, t2), axis=0)
        hit = (t_in <= t_out) & (t_in > 0.05)
        depth[b, hit] = t_in[hit]
    return depth, rays


def check_image(nusc: NuScenes, root: Path, sample: dict, channel: str, stats: dict) -> dict:
    cam = nusc.get("sample_data", sample["data"][channel])
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    _, boxes, intrinsic = nusc.get_sample_data(cam["token"], box_vis_level=BoxVisibility.NONE)
    _, lidar_boxes, _ = nusc.get_sample_data(lidar["token"])
    cs_c, ep_c = nusc.get("calibrated_sensor", cam["calibrated_sensor_token"]), nusc.get("ego_pose", cam["ego_pose_token"])
    cs_l, ep_l = (nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"]),
                  nusc.get("ego_pose", lidar["ego_pose_token"]))
    viewpad = np.eye(4)
    viewpad[:3, :3] = intrinsic
    lidar2img = viewpad @ pose(cs_c, True) @ pose(ep_c, True) @ pose(ep_l, False) @ pose(cs_l, False)
    width, height = cam["width"], cam["height"]
    mask = np.asarray(Image.open(root / "masks" / channel / (Path(cam["filename"]).stem + ".png"))).astype(np.int64)
    assert mask.shape == (height, width), (mask.shape, width, height)
    anns = sample["anns"]
    cats = [nusc.get("sample_annotation", t)["category_name"] for t in anns]
    assert mask.max() <= len(anns)
    corners = {}
    flat = mask.ravel()
    jj, ii = np.divmod(np.arange(flat.size), width)
    for k, box in enumerate(boxes):
        pts = box.corners()
        uv = view_points(pts, intrinsic, normalize=True)[:2]
        corners[anns[k]] = {"lidar": lidar_boxes[k].corners().T.tolist(), "pixels": uv.T.tolist(),
                            "depth": pts[2].tolist()}
        sel = np.flatnonzero(flat == k + 1)
        if len(sel) == 0 or not (pts[2] > 0).all():
            continue
        umin, vmin = uv.min(axis=1)
        umax, vmax = uv.max(axis=1)
        i, j = ii[sel], jj[sel]
        outside = np.maximum.reduce([np.zeros(len(sel)), umin - (i + 1), i - umax, vmin - (j + 1), j - vmax])
        centre = np.maximum.reduce([np.zeros(len(sel)), umin - (i + 0.5), i + 0.5 - umax, vmin - (j + 0.5),
                                    j + 0.5 - vmax])
        stats["worst_outside_px"] = max(stats["worst_outside_px"], float(outside.max()))
        stats["worst_centre_outside_px"] = max(stats["worst_centre_outside_px"], float(centre.max()))
        stats["mask_pixels"] += len(sel)
        stats["boxes_2d"] += 1
    depth, _ = ray_hits(boxes, width, height, intrinsic)
    is_rack = np.array([c == RACK for c in cats], bool)
    solid = np.where(is_rack[:, None], np.inf, depth)
    nearest = np.where(np.isfinite(solid).any(axis=0), solid.argmin(axis=0) + 1, 0)
    expected = nearest.copy()
    # a rack pixel of the mask: the rack is hit and nothing solid is nearer
    rack_px = np.flatnonzero((flat > 0) & is_rack[np.maximum(flat - 1, 0)])
    rack_ok = np.isfinite(depth[flat[rack_px] - 1, rack_px]) & (depth[flat[rack_px] - 1, rack_px]
                                                                 <= solid[:, rack_px].min(axis=0))
    expected[rack_px[rack_ok]] = flat[rack_px[rack_ok]]
    bad = np.flatnonzero(expected != flat)
    stats["pixels_checked"] += flat.size
    stats["mismatches"] += len(bad)
    for k, token in enumerate(anns):
        entry = stats["annotations"].setdefault(token, {"hit": 0, "mask": 0, "category": cats[k]})
        entry["hit"] += int(np.isfinite(depth[k]).sum()) if not is_rack[k] else 0
        entry["mask"] += int((flat == k + 1).sum())
    return {"sample_data_token": cam["token"], "channel": channel, "lidar2img": lidar2img.tolist(),
            "mismatch_pixels": bad[:20].tolist(), "mismatch_mask": flat[bad[:20]].tolist(),
            "mismatch_expected": expected[bad[:20]].tolist(), "corners": corners}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataroot")
    parser.add_argument("version")
    parser.add_argument("out_json")
    args = parser.parse_args()
    root = Path(args.dataroot)
    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    stats: dict[str, Any] = {"worst_outside_px": 0.0, "worst_centre_outside_px": 0.0, "mask_pixels": 0,
                             "boxes_2d": 0, "pixels_checked": 0, "mismatches": 0, "annotations": {}}
    images = [check_image(nusc, root, sample, channel, stats) for sample in nusc.sample for channel in CAMERAS]
    for token, entry in stats["annotations"].items():
        ann = nusc.get("sample_annotation", token)
        entry["visibility"] = ann["visibility_token"]
    with open(args.out_json, "w", encoding="utf-8") as handle:
        json.dump({"images": images, **stats}, handle, allow_nan=False)


if __name__ == "__main__":
    main()
