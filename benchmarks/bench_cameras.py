"""Benchmark the rendered cameras of ``fsbench synth --cameras``.

Usage::

    python benchmarks/bench_cameras.py per-core [--scenes 4] [--scale 0.22 0.2 0.5]
    python benchmarks/bench_cameras.py world [--train-scenes 100 --val-scenes 30] [--workers 2] [--scale 0.22]

``per-core``: one process renders every image of ``--scenes`` scenes (40 samples x 6 cameras
each) at each scale and prints images per second of wall time and of the process's CPU time
(rendering, JPEG encoding, the scene's ground raster and camera set-up; not the traffic
simulation), with the split between ray casting and the rest: on a shared machine the CPU time
is the figure per core. ``world``: ``write_world`` of the same world without and with cameras, back to back,
in ``--workers`` processes: wall time, images per second, peak memory, size on disk.
"""

from __future__ import annotations

import argparse
import io
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from fsbench.cameras import render
from fsbench.cameras.config import CameraConfig
from fsbench.cameras.geometry import invert_pose
from fsbench.synth.config import SynthConfig
from fsbench.synth.world import generate_scene
from fsbench.synth.writer import WorldWriter, default_workers, network, render_cameras, write_world


# the six faces of a box as quads of its corners (render._SIGNS order: x, y, z signs +, - nested)
_FACES = np.array([[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]])


def painter(camera: render.CameraModel, ego2global: np.ndarray, boxes: render.Boxes) -> np.ndarray:
    """The anchor: the boxes' faces drawn far to near as flat Pillow polygons (the painter's
    algorithm, the spec's suggestion) on a flat background; boxes crossing the near plane are
    skipped rather than clipped, so it does a little less than the ray caster."""
    from PIL import Image, ImageDraw

    world2cam = invert_pose(ego2global @ camera.camera2ego)
    local = render._SIGNS[None] * boxes.half[:, None, :]
    corners = boxes.centre[:, None, :] + np.einsum("nij,nkj->nki", boxes.rotation, local)
    cam = corners @ world2cam[:3, :3].T + world2cam[:3, 3]
    front = np.flatnonzero((cam[..., 2] > render.NEAR_M).all(axis=1))
    homo = cam[front] @ camera.intrinsic.T
    uv = homo[..., :2] / homo[..., 2:3]
    quads = uv[:, _FACES]  # (B, 6, 4, 2)
    depth = cam[front][:, _FACES, 2].mean(axis=2)  # (B, 6)
    image = Image.new("RGB", (camera.width, camera.height), (120, 120, 120))
    draw = ImageDraw.Draw(image)
    shade = 0.6 + 0.08 * np.arange(6)  # a flat shade per face
    colour = np.clip(boxes.colours[front, 0][:, None, :] * shade[None, :, None], 0, 255).astype(int)
    for flat in np.argsort(-depth, axis=None):
        b, f = divmod(int(flat), 6)
        draw.polygon([tuple(p) for p in quads[b, f].tolist()], fill=tuple(colour[b, f].tolist()))
    return np.asarray(image)


def per_core(scenes: int, scales: list[float]) -> None:
    # one-off costs out of the first timing: imports, the coarse map rasters, the camera rays
    warm = SynthConfig(scenes=1, samples_per_scene=2, cameras=CameraConfig(scale=scales[0]))
    warm_writer = WorldWriter(warm)
    net = network(warm.seed, warm_writer.location_of_scene(0))
    render_cameras(warm_writer, generate_scene(warm, 0, net), net)
    for scale in scales:
        config = SynthConfig(scenes=scenes, cameras=CameraConfig(scale=scale))
        writer = WorldWriter(config)
        total, cpu, images = 0.0, 0.0, 0
        original = render.render_image
        timed = [0.0]
        views = []  # what each image saw, for the anchor

        def traced(camera, ego2global, boxes, *args, **kwargs):  # the ray casting and colouring alone (CPU time)
            start = time.process_time()
            out = original(camera, ego2global, boxes, *args, **kwargs)
            timed[0] += time.process_time() - start
            views.append((camera, ego2global, boxes))
            return out

        render.render_image = traced
        try:
            for k in writer.scene_indices:
                net = network(config.seed, writer.location_of_scene(k))
                scene = generate_scene(config, k, net)
                start, start_cpu = time.perf_counter(), time.process_time()
                rendered = render_cameras(writer, scene, net)
                total += time.perf_counter() - start
                cpu += time.process_time() - start_cpu
                images += sum(name.startswith("samples/") for name, _ in rendered.files)
        finally:
            render.render_image = original
        probe = np.zeros((config.cameras.height, config.cameras.width, 3), np.uint8) + 90
        start = time.perf_counter()
        from PIL import Image

        for _ in range(50):
            Image.fromarray(probe).save(io.BytesIO(), format="JPEG", quality=config.cameras.jpeg_quality)
        encode = (time.perf_counter() - start) / 50
        start = time.process_time()
        for view in views:
            painter(*view)
        anchor = (time.process_time() - start) / len(views)
        print(f"scale {scale} ({config.cameras.width} x {config.cameras.height}): {images} images in {total:.1f} s wall, "
              f"{cpu:.1f} s CPU = {images / total:.1f} images/s wall, {images / cpu:.1f} per CPU second (one process, "
              f"one thread); per image: ray casting and colouring {timed[0] / images * 1e3:.1f} ms CPU, the rest "
              f"(JPEG and PNG encoding, ground raster, set-up) {(cpu - timed[0]) / images * 1e3:.1f} ms CPU; JPEG of a "
              f"flat image {encode * 1e3:.2f} ms wall; anchor (Pillow painter's algorithm, flat faces, no ground) "
              f"{anchor * 1e3:.1f} ms CPU per image; load average {os.getloadavg()[0]:.1f}")


def world(train: int, val: int, workers: int, scale: float) -> None:
    base = dict(train_scenes=train, val_scenes=val)
    for cameras in (None, CameraConfig(scale=scale)):
        config = SynthConfig(**base, cameras=cameras)
        out = Path(tempfile.mkdtemp(prefix="fsbench-bench-cameras-")) / "world"
        start = time.perf_counter()
        meta = write_world(config, out, progress=False, workers=workers)
        wall = time.perf_counter() - start
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2**20
        images = meta.get("cameras", {}).get("images", 0)
        rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        label = "without cameras" if cameras is None else f"with cameras at {scale} ({cameras.width} x {cameras.height})"
        rate = f", {images} images, {images / wall:.1f} images/s" if images else ""
        print(f"{train} train + {val} val scenes {label}: wall {wall:.1f} s{rate}; {size:.0f} MiB on disk; "
              f"largest worker {rss:.0f} MiB")
        shutil.rmtree(out.parent)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    one = sub.add_parser("per-core")
    one.add_argument("--scenes", type=int, default=4)
    one.add_argument("--scale", type=float, nargs="+", default=[0.22])
    many = sub.add_parser("world")
    many.add_argument("--train-scenes", type=int, default=100)
    many.add_argument("--val-scenes", type=int, default=30)
    many.add_argument("--workers", type=int, default=default_workers())
    many.add_argument("--scale", type=float, default=0.22)
    args = parser.parse_args()
    if args.what == "per-core":
        per_core(args.scenes, args.scale)
    else:
        world(args.train_scenes, args.val_scenes, args.workers, args.scale)


if __name__ == "__main__":
    main()
