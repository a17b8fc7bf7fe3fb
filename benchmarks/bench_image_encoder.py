"""Benchmark the image scene encoder's forward pass on the CPU: one frame of N camera images.

Usage::

    python benchmarks/bench_image_encoder.py [--backbone resnet18 --height 198 --width 352]
        [--cameras 6] [--dim 256] [--repeats 7] [--threads 2] [--train] [--channels-last]

Prints the minimum and median wall and the minimum process-CPU time per frame of the whole encoder (``ImageSceneEncoder``:
normalisation, ResNet, neck, PETR position embedding, tokens), and, timed in the same run on the
same input, its parts: the ResNet trunk alone (the anchor: the cost any image detector pays),
the neck, and the position embedding (frustum lifting in float64 and the MLP). ``--train``
times forward + backward in training mode instead of an inference forward; ``--channels-last``
runs the backbone in the NHWC memory format.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from fsbench.cameras.geometry import camera_rotation, intrinsic_4x4, invert_pose, pose_matrix
from fsbench.models.foresight.backbone import count_parameters
from fsbench.models.foresight.image_encoder import CameraFrame, ImageEncoderConfig, ImageSceneEncoder
from fsbench.models.foresight.scene_encoder import normalise_points


def _camera(height: int, width: int, cameras: int) -> torch.Tensor:
    """ego2img (1, N, 4, 4) of N level cameras 1.5 m up, evenly spaced in yaw, f = 0.8 W px."""
    f = 0.8 * width
    k = np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    yaw = 2 * np.pi * np.arange(cameras) / cameras
    cam2ego = pose_matrix(np.tile([0.0, 0.0, 1.5], (cameras, 1)), camera_rotation(yaw))
    return torch.from_numpy(intrinsic_4x4(k) @ invert_pose(cam2ego))[None]


def _time(fn, repeats: int) -> tuple[float, float, float]:
    """(min wall, median wall, min CPU) seconds of ``repeats`` calls after a warm-up: on a shared
    machine the minimum is the least disturbed run."""
    fn()
    walls, cpus = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return min(walls), statistics.median(walls), min(cpus)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--height", type=int, default=198)
    ap.add_argument("--width", type=int, default=352)
    ap.add_argument("--cameras", type=int, default=6)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--channels-last", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = ImageEncoderConfig(backbone=args.backbone, width=args.dim, channels_last=args.channels_last)
    enc = ImageSceneEncoder(cfg).train(args.train)
    images = torch.randint(0, 256, (1, args.cameras, 3, args.height, args.width), dtype=torch.uint8)
    frame = CameraFrame(images, _camera(args.height, args.width, args.cameras))
    x = (images.flatten(0, 1).float() - enc.pixel_mean) / enc.pixel_std
    if args.channels_last:
        x = x.contiguous(memory_format=torch.channels_last)

    def whole() -> None:
        if args.train:
            enc.zero_grad(set_to_none=True)
            enc(frame).tokens.square().mean().backward()
        else:
            with torch.no_grad():
                enc(frame)

    with torch.no_grad():
        c4, c5 = enc.backbone(x)
        feat = enc.neck(c4, c5)
    h, w = feat.shape[-2:]
    feat_cells = feat.reshape(1, args.cameras, args.dim, h, w).permute(0, 1, 3, 4, 2)

    def pe() -> None:
        with torch.no_grad():
            unit = normalise_points(enc.frustum(frame.ego2img, h, w), cfg.position_range_m)
            enc.position(unit, feat_cells)

    def trunk() -> None:
        with torch.no_grad():
            enc.backbone(x)

    def neck() -> None:
        with torch.no_grad():
            enc.neck(c4, c5)

    print(f"{args.backbone}, D {args.dim}, {args.cameras} x {args.height} x {args.width} px -> {args.cameras} x {h} x {w} "
          f"= {args.cameras * h * w} tokens; {count_parameters(enc) / 1e6:.1f} M parameters "
          f"({count_parameters(enc.backbone) / 1e6:.1f} M backbone); {args.threads} threads, "
          f"{'forward + backward (train)' if args.train else 'inference forward'}"
          f"{', channels_last' if args.channels_last else ''}")
    for name, fn in (("encoder", whole), ("ResNet trunk (anchor)", trunk), ("neck", neck),
                     ("position embedding", pe)):
        best, median, cpu = _time(fn, args.repeats)
        print(f"  {name:24s} {best * 1e3:8.1f} ms wall (median {median * 1e3:8.1f})  {cpu * 1e3:8.1f} ms CPU per frame")


if __name__ == "__main__":
    main()
