"""Training ForeSight on one split (docs/foresight.md part E): streaming clips (StreamPETR seq_mode),
AdamW with linear warm-up then cosine decay, gradient clipping, a per-step loss table and safetensors
checkpoints (weights, optimiser state as tensors + JSON; never pickle) written atomically after each epoch.

Layout of ``out_dir`` (``Workspace.model(name)``): ``losses.parquet`` (one row per step) and
``checkpoint/`` (the last finished epoch, replaced in one rename): ``model.safetensors``,
``config.json`` (the resolved ``ForeSightConfig``), ``meta.json`` (epoch, step, the train config, the
sha256 of gt/boxes.parquet, the anchors file and the detections), ``optimizer.safetensors`` +
``optimizer.json``, ``rng.safetensors`` (torch's generator states; under W > 1 processes every rank's as
``cpu.rank{r}``), ``scaler.json`` (the CUDA fp16 GradScaler state, ``{}`` without AMP) and ``losses.parquet``
(the table up to that epoch: what ``resume`` continues); written by ``fsbench.models.training.write_checkpoint``.

Scale-out (docs/foresight.md H): launched by ``torchrun`` (``WORLD_SIZE`` > 1) ``train`` joins the process group
(gloo on CPU, nccl on CUDA), wraps the model in ``DistributedDataParallel`` and deals the slots of the
same seeded global schedule (``TrainConfig.batch`` B = W x b slots) so that rank r walks slots
[r b, (r + 1) b); W = 1 is the single-process loop unchanged. Only rank 0 writes files or a progress bar.
"""

from __future__ import annotations

import dataclasses
import os
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch
import torch.distributed as dist
from torch import Tensor
from tqdm import tqdm

from fsbench.errors import ConfigError, DataError
from fsbench.io.parquet import read_table
from fsbench.models.foresight.anchors import load_anchors
from fsbench.models.foresight.camera_data import CameraStreams
from fsbench.models.foresight.data import SceneStreams, StreamBatch
from fsbench.models.foresight.denoising import DenoisingQueries, make_denoising
from fsbench.models.foresight.loss import FrameTargets, frame_loss
from fsbench.models.foresight.image_encoder import CameraFrame
from fsbench.models.foresight.model import ForeSight, ForeSightConfig, ForeSightOutput
from fsbench.models.foresight.scene_encoder import PerceptionFrame
from fsbench.models.training import (
    CHECKPOINT,
    LOSS_PLOT,
    LOSSES,
    SMOOTH_STEPS,
    check_format,
    check_inputs,
    load_weights,
    loss_plot,
    loss_table,
    lr_schedule,
    read_checkpoint_json,
    read_optimizer,
    read_rng,
    rng_tensors,
    set_rng,
    sha256,
    world_size,
    write_checkpoint,
)
from fsbench.runs.workspace import workspace


FORMAT = "fsbench-foresight-checkpoint/1"
"""``meta.json`` ``format`` of a ForeSight checkpoint (TF's is ``fsbench-tf-checkpoint/1``)."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The schedule of docs/foresight.md E (defaults: the paper's; the batch is 16 there).

    lr(i) = cos(i) (1 - (1 - i / warmup_steps)(1 - warmup_ratio)) for i < warmup_steps, else cos(i), with
    cos(i) = lr_min + (lr - lr_min)(1 + cos(pi i / total)) / 2 and lr_min = min_lr_ratio lr (mmcv
    CosineAnnealing + linear warm-up). ``max_boxes``: the P detections kept per sample. ``batch``: the
    global batch (all processes together; W processes take B / W slots each). ``amp``: CUDA mixed
    precision (fp16 autocast + GradScaler, docs/foresight.md E); ignored on CPU. ``threads``: torch's intra-op
    threads while training (restored after); with ``device`` it may change on resume.
    """

    epochs: int = 20
    batch: int = 16
    seq_split: int = 2
    lr: float = 4e-4
    weight_decay: float = 0.01
    warmup_steps: int = 500
    warmup_ratio: float = 1.0 / 3.0
    min_lr_ratio: float = 1e-3
    grad_clip: float = 35.0
    seed: int = 0
    max_boxes: int = 200
    device: str = "cpu"
    amp: bool = True
    threads: int = 1    # torch intra-op threads per process (CPU): small matrices, 1 is fastest (docs/benchmarks.md)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch", "seq_split", "max_boxes", "threads"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ConfigError(f"train config: {name} must be an integer >= 1, got {getattr(self, name)!r}")
        if not isinstance(self.warmup_steps, int) or self.warmup_steps < 0:
            raise ConfigError(f"train config: warmup_steps must be an integer >= 0, got {self.warmup_steps!r}")
        for name in ("lr", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"train config: {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("weight_decay", "warmup_ratio", "min_lr_ratio"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"train config: {name} must be in [0, 1], got {getattr(self, name)!r}")
        if not isinstance(self.amp, bool):
            raise ConfigError(f"train config: amp must be true or false, got {self.amp!r}")
        if self.device not in ("cpu", "cuda"):
            raise ConfigError(f"train config: device must be cpu or cuda, got {self.device!r}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    RESUME_FREE = ("device", "threads")
    """Fields a resumed training may change."""

    def resumable(self, trained: dict[str, Any]) -> dict[str, Any] | None:
        """None when a checkpoint trained with the train config ``trained`` (its meta.json ``train``; missing
        keys: the defaults) continues under this one (equal but for :attr:`RESUME_FREE`), else the checkpoint's
        config without those fields (for the message)."""
        was = {k: v for k, v in (TrainConfig().to_json() | trained).items() if k not in self.RESUME_FREE}
        return None if was == {k: v for k, v in self.to_json().items() if k not in self.RESUME_FREE} else was

    @classmethod
    def from_json(cls, raw: Any, source: str = "train config") -> TrainConfig:
        """From a dict of field values (missing: the defaults); unknown keys are refused."""
        if not isinstance(raw, dict):
            raise ConfigError(f"{source}: expected a JSON object, got {type(raw).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(raw) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
        return cls(**raw)


@dataclasses.dataclass(frozen=True)
class TrainResult:
    out_dir: Path
    epochs: int
    steps: int
    losses: pa.Table
    model: ForeSight
    samples: int = 0          # frames trained on in this call (every rank's active slots)
    seconds: float = 0.0      # wall time of this call's training loop (reading the data and building excluded)

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.seconds if self.seconds > 0 else float("nan")


# ---------------------------------------------------------------------------- pure functions
def batch_inputs(batch: StreamBatch, device: torch.device | str = "cpu"
                 ) -> tuple[PerceptionFrame | CameraFrame, Tensor, Tensor, Tensor, FrameTargets | None]:
    """(frame, ego_pose, stamp_s, new_scene, targets) of one ``StreamBatch`` for ``ForeSight.forward`` and
    ``frame_loss``, on ``device``. frame: the batch's cameras when it has them, else its perception tokens. targets: labels = gt_class (padding -> 0, masked), code = gt_boxes,
    future = gt centre_xy + gt_future (absolute future centres, current ego frame), future_valid,
    mask = gt_valid (B, G); None for a batch without targets."""
    p = batch.perception
    frame: PerceptionFrame | CameraFrame = PerceptionFrame(p.boxes.to(device), p.scores.to(device), p.valid.to(device))
    if batch.cameras is not None:
        frame = CameraFrame(batch.cameras.images.to(device), batch.cameras.ego2img.to(device))
    pose, stamp, new = batch.ego_pose.to(device), batch.stamp_s.to(device), batch.new_scene.to(device)
    if batch.gt_boxes is None or batch.gt_class is None or batch.gt_valid is None or batch.gt_future is None \
            or batch.gt_future_valid is None:
        return frame, pose, stamp, new, None
    code = batch.gt_boxes.to(device)
    targets = FrameTargets(labels=batch.gt_class.clamp(min=0).to(device), code=code,
                           future=batch.gt_future.to(device) + code[:, :, None, :2],
                           future_valid=batch.gt_future_valid.to(device), mask=batch.gt_valid.to(device))
    return frame, pose, stamp, new, targets


def active_rows(output: ForeSightOutput, targets: FrameTargets, active: Tensor, dn: DenoisingQueries | None = None
                ) -> tuple[ForeSightOutput, FrameTargets, DenoisingQueries | None]:
    """The outputs, targets and denoising queries of the active slots only (idle slots carry padding, no
    loss)."""
    def pick(x: Tensor | None) -> Tensor | None:
        return None if x is None else x[active]

    det = dataclasses.replace(output.detection, dn_boxes=pick(output.detection.dn_boxes),
                              dn_logits=pick(output.detection.dn_logits), dn_features=pick(output.detection.dn_features))
    out = dataclasses.replace(output, boxes=output.boxes[active], logits=output.logits[active],
                              waypoints=pick(output.waypoints), mode_logits=pick(output.mode_logits),
                              centre=output.centre[active], detection=det, dn_waypoints=pick(output.dn_waypoints),
                              dn_centre=pick(output.dn_centre))
    gt = FrameTargets(*(getattr(targets, f.name)[active] for f in dataclasses.fields(FrameTargets)))
    return out, gt, None if dn is None else dn.rows(active)


# ---------------------------------------------------------------------------- files
def _inputs(work: Path, detections: Path | None, anchors_file: Path) -> dict[str, dict[str, str]]:
    """{name: {path, sha256}} of the files a training reads (an image model reads no detections)."""
    ws = workspace(work)
    ws.require_gt()
    gt = ws.gt_boxes
    hints = [(Path(anchors_file), f"run `fsbench anchors --work {ws.root}` first or pass the anchors file")]
    files = [("gt_boxes", gt), ("anchors", Path(anchors_file))]
    if detections is not None:
        hints.append((Path(detections), "pass the detections of the gt split"))
        files.append(("detections", Path(detections)))
    for path, hint in hints:
        if not path.is_file():
            raise DataError(f"{path} does not exist: {hint}")
    return {name: {"path": str(p), "sha256": sha256(p)} for name, p in files}


def load_checkpoint(checkpoint: Path, anchors_file: Path, *, inputs: dict[str, dict[str, str]] | None = None,
                    device: str = "cpu") -> tuple[ForeSight, dict[str, Any]]:
    """(model, meta) from a ``checkpoint/`` directory: config.json through ``ForeSightConfig.from_json``;
    the anchors file's sha256 must equal the one trained with (and every entry of ``inputs`` {name: {path,
    sha256}} when given); weights read only as safetensors (never unpickled) and fitted to the config."""
    checkpoint = Path(checkpoint)
    meta = read_checkpoint_json(checkpoint / "meta.json")
    check_format(checkpoint, meta, FORMAT, "ForeSight", "fsbench train")
    config = ForeSightConfig.from_json(read_checkpoint_json(checkpoint / "config.json"), str(checkpoint / "config.json"))
    if config.forecast_enabled and not Path(anchors_file).is_file():
        raise DataError(f"anchors file {anchors_file} does not exist; pass the anchors the model was trained with "
                        "or run `fsbench anchors`")
    current = inputs or {"anchors": {"path": str(anchors_file), "sha256": sha256(anchors_file)}}
    check_inputs(checkpoint, meta, current)
    model = ForeSight(config, load_anchors(anchors_file, config) if config.forecast_enabled else None)
    load_weights(model, checkpoint)
    return model.to(device), meta


# ---------------------------------------------------------------------------- the loop
def _device(name: str, local_rank: int = 0, world: int = 1) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device cuda asked for, but torch sees no CUDA device (use --device cpu)")
    if name == "cuda" and world > 1:
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device(name)


def _join(device: str, world: int, batch: int) -> tuple[int, bool]:
    """(rank, whether this call started the process group) of a run of ``world`` processes."""
    if world > 1 and batch % world:
        raise ConfigError(f"train config: batch {batch} is the global batch of {world} processes; make it a "
                          f"multiple of {world} (each process walks batch / {world} slots)")
    if world <= 1:
        return 0, False
    if not dist.is_available():
        raise ConfigError(f"WORLD_SIZE {world}, but this torch has no torch.distributed; run one process")
    if dist.is_initialized():
        return dist.get_rank(), False
    dist.init_process_group("nccl" if device == "cuda" else "gloo")
    return dist.get_rank(), True


def _derived_seed(seed: int, rank: int) -> int:
    """Rank r's torch seed after the (shared) initialisation: dropout differs between ranks, reproducibly."""
    return int(np.random.SeedSequence((seed, rank)).generate_state(1)[0])


def train(work: Path, detections: Path | None, anchors_file: Path, model_config: ForeSightConfig,
          train_config: TrainConfig, out_dir: Path, progress: bool = True, *, resume: bool = False,
          stop_after_epoch: int | None = None, dataroot: Path | None = None) -> TrainResult:
    """Train ForeSight on WORK's split (docs/foresight.md E); see the module docstring for what is written.

    Seeded: ``torch.manual_seed(seed)`` before building the model, the clip schedule of epoch e from
    ``(seed, e)``. One step = one frame per batch slot; the memory persists across steps (its pushes are
    detached), resets at clip starts and at each epoch start; idle slots take no loss. ``resume``: continue
    from ``out_dir/checkpoint`` (same model and train config, device aside; same input files by sha256).
    ``stop_after_epoch``: stop after that epoch as an interruption would (the schedule stays the full run's).
    ``scene_encoder: images``: the camera images of ``dataroot`` (``CameraStreams``) in place of ``detections``
    (None), the image augmentation of step i of epoch e drawn from ``default_rng((seed, e, i))``.

    Under W > 1 processes (torchrun): rank r takes slots [r b, (r + 1) b) of the global schedule (b = B / W),
    then reseeds torch with SeedSequence((seed, r)) (dropout); DistributedDataParallel averages the gradients
    over the W ranks (a rank without an active slot contributes zeros); the loss table holds the mean of each
    term over the ranks with an active slot; rank 0 alone writes. CUDA with ``amp``: fp16 autocast + GradScaler.
    """
    tc = train_config
    images = model_config.scene_encoder == "images"
    if images and dataroot is None:
        raise ConfigError("scene_encoder images trains from camera images: pass the dataroot (--dataroot)")
    if not images and detections is None:
        raise ConfigError("scene_encoder boxes trains from an upstream detector's boxes: pass the detections")
    world = world_size()
    device = _device(tc.device, int(os.environ.get("LOCAL_RANK", "0")), world)  # before nccl joins
    rank, owned = _join(tc.device, world, tc.batch)
    threads = torch.get_num_threads()
    torch.set_num_threads(tc.threads)
    try:
        return _train(work, detections if not images else None, anchors_file, model_config, tc, Path(out_dir),
                      progress, resume, stop_after_epoch, rank, world, device, dataroot if images else None)
    finally:
        torch.set_num_threads(threads)
        if owned:
            dist.destroy_process_group()


def _train(work: Path, detections: Path | None, anchors_file: Path, model_config: ForeSightConfig, tc: TrainConfig,
           out_dir: Path, progress: bool, resume: bool, stop_after_epoch: int | None, rank: int, world: int,
           device: torch.device, dataroot: Path | None = None) -> TrainResult:
    inputs = _inputs(work, detections, anchors_file)
    streams: SceneStreams
    if dataroot is not None and model_config.augment is not None:
        streams = CameraStreams(work, Path(dataroot), model_config.augment, map_config=model_config.map)
    elif detections is not None:
        streams = SceneStreams(work, detections, max_boxes=tc.max_boxes, map_config=model_config.map)
    else:
        raise ConfigError("training needs the detections (boxes) or a dataroot (images)")
    if len(streams) == 0:
        raise DataError(f"{workspace(work).gt_samples}: the split has no samples to train on")
    if tc.batch > len(streams):
        raise ConfigError(f"train config: batch {tc.batch} is larger than the split ({len(streams)} samples in "
                          f"{workspace(work).gt_samples}): no step could fill its slots; use a batch <= {len(streams)}")
    schedules = [streams.schedule(tc.batch, tc.seq_split, tc.seed, e) for e in range(tc.epochs)]
    total = sum(len(s.sample) for s in schedules)
    lrs = lr_schedule(np.arange(total), total, tc)
    per = tc.batch // world
    slots = slice(rank * per, (rank + 1) * per)
    torch.manual_seed(tc.seed)
    model = ForeSight(model_config, load_anchors(anchors_file, model_config) if model_config.forecast_enabled
                      else None).to(device)
    if world > 1:
        torch.manual_seed(_derived_seed(tc.seed, rank))
    opt = torch.optim.AdamW(model.parameters(), lr=float(lrs[0]), weight_decay=tc.weight_decay)
    amp = tc.amp and device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    rows: list[dict[str, float]] = []
    start_epoch = step = 0
    ckpt = out_dir / CHECKPOINT
    if not resume and ckpt.exists():
        raise ConfigError(f"{ckpt} exists: continue it with resume (--resume) or train under another name")
    if resume:
        if not ckpt.is_dir():
            raise DataError(f"{ckpt} does not exist: nothing to resume; train without --resume first")
        model, meta = load_checkpoint(ckpt, anchors_file, inputs=inputs, device=str(device))
        if model.config != model_config:
            raise ConfigError(f"{ckpt / 'config.json'}: the checkpoint's model config differs from the one given")
        if (was := tc.resumable(meta["train"])) is not None:
            raise ConfigError(f"{ckpt / 'meta.json'}: trained with train config {was}; resume with the same one")
        if int(meta.get("world_size", 1)) != world:
            raise ConfigError(f"{ckpt / 'meta.json'}: trained by {meta.get('world_size', 1)} processes, resumed by "
                              f"{world}; resume with the same count (torchrun --nproc_per_node)")
        opt = torch.optim.AdamW(model.parameters(), lr=float(lrs[0]), weight_decay=tc.weight_decay)
        opt.load_state_dict(read_optimizer(ckpt))
        set_rng(read_rng(ckpt), rank, world, device)
        if amp and (ckpt / "scaler.json").is_file() and (state := read_checkpoint_json(ckpt / "scaler.json")):
            scaler.load_state_dict(state)
        start_epoch, step = int(meta["epoch"]), int(meta["step"])
        rows = read_table(ckpt / LOSSES).to_pylist()
    last = tc.epochs if stop_after_epoch is None else min(tc.epochs, stop_after_epoch)
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    net: torch.nn.Module = model
    if world > 1:  # the memory is a plain attribute, not a buffer: nothing to broadcast
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, forward_sync_buffers=False)
    seen, started = 0, time.perf_counter()
    bar = tqdm(total=total, initial=step, desc="train foresight", unit="step", disable=not progress or rank != 0)
    running: dict[str, float] = {}
    try:
        for epoch in range(start_epoch, last):
            model.reset_memory()
            sched = schedules[epoch]
            for rows_b, new_b in zip(sched.sample[:, slots], sched.new_scene[:, slots]):
                if isinstance(streams, CameraStreams):
                    batch = streams.frames(rows_b, new_b, rng=np.random.default_rng((tc.seed, epoch, step)))
                else:
                    batch = streams.frames(rows_b, new_b)
                frame, pose, stamp, new, gt = batch_inputs(batch, device)
                if gt is None:
                    raise DataError(f"{workspace(work).gt_boxes}: no ground truth read for training")
                for group in opt.param_groups:
                    group["lr"] = float(lrs[step])
                active = batch.active.to(device)
                has = bool(active.any())  # always True for W = 1; an idle rank takes a zero loss of row 0
                pick = active if has else torch.arange(len(active), device=device) == 0
                gt = gt.within(model.config.detection.pc_range)
                dn = make_denoising(gt.labels, gt.code, gt.mask & pick[:, None], model.config.detection.classes,
                                    model.config.dn, future=gt.future, future_valid=gt.future_valid)
                with torch.autocast("cuda", dtype=torch.float16) if amp else nullcontext():
                    lanes = None if batch.lanes is None else batch.lanes.to(device, streams.dtype)
                    out = net(frame, pose, stamp, new, dn, lanes)
                    out, gt, dn = active_rows(out, gt, pick, dn)
                    loss, terms = frame_loss(out, gt, model.config.loss, dn, model.config.dn)
                if world > 1:  # every parameter in the graph on every rank: DDP needs no find_unused_parameters
                    loss = (loss if has else loss.new_zeros(())) + 0.0 * sum(p.sum() for p in params)
                opt.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scaler.unscale_(opt)
                norm = torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
                scaler.step(opt)
                scaler.update()
                values = torch.stack([v.detach().float() for v in terms.values()] + [norm.detach().float()])
                if world > 1:  # the mean over the ranks with an active slot
                    w = torch.tensor([float(has)], device=values.device)
                    both = torch.cat([values if has else torch.zeros_like(values), w])
                    dist.all_reduce(both)
                    values = both[:-1] / both[-1]
                row = {"step": step, "epoch": epoch, "lr": float(lrs[step])} | dict(
                    zip([*terms, "grad_norm"], values.tolist()))
                rows.append(row)
                running = {k: 0.9 * running.get(k, row[k]) + 0.1 * row[k] for k in ("total", "det", "forecast")}
                bar.set_postfix({k: f"{v:.3f}" for k, v in running.items()}, refresh=False)
                bar.update(1)
                step += 1
            seen += int((sched.sample >= 0).sum())  # every rank's frames of the epoch
            meta = {"epoch": epoch + 1, "step": step, "epochs": tc.epochs, "train": tc.to_json(), "inputs": inputs,
                    "format": FORMAT}
            if world > 1:
                meta["world_size"] = world
            rng = rng_tensors(world, device)
            if rank == 0:
                write_checkpoint(out_dir, model, opt, meta, loss_table(rows), rng=rng, scaler=scaler.state_dict())
            if world > 1:
                dist.barrier()  # the epoch's checkpoint exists before any rank goes on
    finally:
        bar.close()
    return TrainResult(out_dir, last, step, loss_table(rows), model, seen, time.perf_counter() - started)


# The model-agnostic helpers live in fsbench.models.training (load_anchors in fsbench.models.foresight.anchors);
# they stay importable from here.
__all__ = ["CHECKPOINT", "LOSSES", "LOSS_PLOT", "SMOOTH_STEPS", "TrainConfig", "TrainResult", "active_rows",
           "batch_inputs", "check_inputs", "load_anchors", "load_checkpoint", "loss_plot", "loss_table", "lr_schedule",
           "read_checkpoint_json", "sha256", "train", "world_size", "write_checkpoint"]
