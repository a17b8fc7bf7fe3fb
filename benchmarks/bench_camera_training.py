"""Benchmark a training step and an inference frame of an image ForeSight preset on the CPU.

Usage::

    python benchmarks/bench_camera_training.py [--preset foresight-cam-small] [--batch 1] [--boxes 20]
        [--repeats 5] [--threads 1]

One training step = forward of B frames of six random images at the preset's input size (with
denoising), ``frame_loss``, backward and an AdamW update; one inference frame = a forward under
``no_grad`` with the memory warm. Timed in the same run on the same input, the anchor is the image
encoder's forward + backward alone (the part any image detector pays). Prints the minimum and median
wall and the minimum process-CPU time of ``repeats`` runs after a warm-up.
"""

from __future__ import annotations

import argparse

import torch

from benchmarks.bench_image_encoder import _camera, _time
from fsbench.models.foresight.denoising import make_denoising
from fsbench.models.foresight.image_encoder import CameraFrame
from fsbench.models.foresight.loss import FrameTargets, frame_loss
from fsbench.models.foresight.model import ForeSight, load_preset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="foresight-cam-small")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--boxes", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    c = load_preset(args.preset)
    if c.augment is None:
        raise SystemExit(f"{args.preset} is not an image preset")
    a, b, g = c.augment, args.batch, args.boxes
    model = ForeSight(c, torch.randn(c.detection.classes, c.forecast.kmeans_modes, c.forecast.future_steps, 2)).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    images = torch.randint(0, 256, (b, 6, 3, a.final_height_px, a.final_width_px), dtype=torch.uint8)
    frame = CameraFrame(images, _camera(a.final_height_px, a.final_width_px, 6).expand(b, -1, -1, -1))
    code = torch.zeros(b, g, 10)
    code[..., :2] = torch.rand(b, g, 2) * 60 - 30
    code[..., 7] = 1.0
    gt = FrameTargets(labels=torch.randint(0, c.detection.classes, (b, g)), code=code,
                      future=code[:, :, None, :2].expand(-1, -1, c.forecast.future_steps, -1).clone(),
                      future_valid=torch.ones(b, g, c.forecast.future_steps, dtype=torch.bool),
                      mask=torch.ones(b, g, dtype=torch.bool))
    pose = torch.eye(4, dtype=torch.float64)[None].expand(b, -1, -1)
    clock = [0.0]

    def inputs() -> tuple[torch.Tensor, torch.Tensor]:
        clock[0] += 0.5
        return torch.full((b,), clock[0], dtype=torch.float64), torch.zeros(b, dtype=torch.bool)

    def step() -> None:
        dn = make_denoising(gt.labels, gt.code, gt.mask, c.detection.classes, c.dn, future=gt.future,
                            future_valid=gt.future_valid)
        loss, _ = frame_loss(model(frame, pose, *inputs(), dn), gt, c.loss, dn, c.dn)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def encoder() -> None:
        model.encoder.zero_grad(set_to_none=True)
        model.encoder(frame).tokens.square().mean().backward()

    def infer() -> None:
        with torch.no_grad():
            model(frame, pose, *inputs())

    for name, fn in (("training step", step), ("encoder fwd+bwd (anchor)", encoder)):
        wall, med, cpu = _time(fn, args.repeats)
        print(f"{name}: B {b}, 6 x {a.final_width_px} x {a.final_height_px}: wall {wall:.3f} s (median {med:.3f}), "
              f"CPU {cpu:.3f} s")
    model.eval()
    wall, med, cpu = _time(infer, args.repeats)
    print(f"inference frame: wall {wall:.3f} s (median {med:.3f}), CPU {cpu:.3f} s, {1 / wall:.1f} frames/s")


if __name__ == "__main__":
    main()
