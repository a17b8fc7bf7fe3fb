"""Training TF on ground-truth histories (docs/foresight.md G): per-sample batches of the GT agents
(``data.GTAgents``), ``forecast_loss`` summed over the decoder layers, AdamW with linear warm-up then
cosine decay (``fsbench.models.training.lr_schedule``), gradient clipping, seeded; a per-step loss table, its
plot and safetensors checkpoints written atomically after each epoch (``fsbench.models.training.write_checkpoint``).

Layout of ``out_dir`` (``Workspace.model(name)``), as ForeSight's: ``losses.parquet``, ``losses.png`` and
``checkpoint/`` with ``model.safetensors``, ``config.json`` (the resolved ``TFConfig``, its ``model`` key
``tf``), ``meta.json`` (``format`` ``fsbench-tf-checkpoint/1``, epoch, step, the sha256 of gt/boxes.parquet,
gt/samples.parquet and the anchors file), ``optimizer.safetensors`` + ``optimizer.json``,
``rng.safetensors`` and ``losses.parquet`` (what ``resume`` continues). One process; no AMP.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch
from tqdm import tqdm

from fsbench.errors import ConfigError, DataError
from fsbench.io.parquet import read_table
from fsbench.models.foresight.anchors import load_anchors
from fsbench.models.foresight.forecast_decoder import ForecastOutput
from fsbench.models.foresight.losses import forecast_loss
from fsbench.models.tf.config import TFConfig
from fsbench.models.tf.data import GTAgents, TFBatch
from fsbench.models.tf.model import TrackingForecaster
from fsbench.models.training import (
    CHECKPOINT,
    LOSSES,
    check_format,
    check_inputs,
    load_weights,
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

log = logging.getLogger(__name__)

FORMAT = "fsbench-tf-checkpoint/1"
"""``meta.json`` ``format`` of a TF checkpoint (ForeSight's is ``fsbench-foresight-checkpoint/1``)."""
LOSS_TERMS = ("total", "ce", "ade", "fde")


@dataclasses.dataclass(frozen=True)
class TFTrainResult:
    out_dir: Path
    epochs: int
    steps: int
    losses: pa.Table
    model: TrackingForecaster
    samples: int = 0          # samples trained on in this call
    seconds: float = 0.0      # wall time of this call's training loop (reading the data excluded)

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.seconds if self.seconds > 0 else float("nan")


def tf_loss(out: ForecastOutput, batch: TFBatch, config: TFConfig) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """(loss, terms): ``forecast_loss`` of every decoder layer towards the GT future displacements, summed
    over the layers; terms ``total`` and the last layer's ``ce``, ``ade``, ``fde`` and ``agents``."""
    lc = config.loss.loss_config()
    disp = out.displacements()
    total = disp.new_zeros(())
    last: dict[str, torch.Tensor] = {}
    for layer in range(disp.shape[1]):
        last = forecast_loss(disp[:, layer], out.logits[:, layer], batch.future.to(disp.device),
                             batch.future_valid.to(disp.device), batch.inputs.agent_valid.to(disp.device), lc)
        total = total + last["loss"]
    return total, {"total": total, "ce": last["ce"], "ade": last["ade"], "fde": last["fde"],
                   "agents": last["agents"].to(total.dtype)}


def inputs_of(work: Path, anchors_file: Path) -> dict[str, dict[str, str]]:
    """{name: {path, sha256}} of the files training reads (gt boxes and samples, the anchors)."""
    ws = workspace(work)
    ws.require_gt()
    if not Path(anchors_file).is_file():
        raise DataError(f"{anchors_file} does not exist: run `fsbench anchors --work {ws.root}` first or pass the "
                        "anchors file")
    return {name: {"path": str(p), "sha256": sha256(p)} for name, p in
            (("gt_boxes", ws.gt_boxes), ("gt_samples", ws.gt_samples), ("anchors", Path(anchors_file)))}


def _read_json(path: Path) -> Any:
    return read_checkpoint_json(path, "TF", " (`fsbench train --model tf` writes one)")


def load_checkpoint(checkpoint: Path, anchors_file: Path, *, inputs: dict[str, dict[str, str]] | None = None,
                    device: str = "cpu") -> tuple[TrackingForecaster, dict[str, Any]]:
    """(model, meta) of a TF ``checkpoint/`` directory: meta.json's format must be TF's (a ForeSight checkpoint
    is refused by name), config.json through ``TFConfig.from_json``, the anchors' sha256 (and every entry of
    ``inputs``) must equal the one trained with; weights read only as safetensors."""
    checkpoint = Path(checkpoint)
    meta = _read_json(checkpoint / "meta.json")
    check_format(checkpoint, meta, FORMAT, "TF", "fsbench train --model tf")
    config = TFConfig.from_json(_read_json(checkpoint / "config.json"), str(checkpoint / "config.json"))
    if not Path(anchors_file).is_file():
        raise DataError(f"anchors file {anchors_file} does not exist; pass the anchors the model was trained with "
                        "or run `fsbench anchors`")
    current = inputs or {"anchors": {"path": str(anchors_file), "sha256": sha256(anchors_file)}}
    check_inputs(checkpoint, meta, current)
    model = TrackingForecaster(config, load_anchors(anchors_file, config))  # type: ignore[arg-type]
    load_weights(model, checkpoint, "TF")
    return model.to(device), meta


def _free(config: TFConfig) -> TFConfig:
    """The config with the settings a resume may change (train.device, train.threads) at their defaults."""
    return dataclasses.replace(config, train=dataclasses.replace(config.train, device="cpu", threads=1))


def train(work: Path, anchors_file: Path, config: TFConfig, out_dir: Path, progress: bool = True, *,
          resume: bool = False, stop_after_epoch: int | None = None) -> TFTrainResult:
    """Train TF on WORK's split (see the module docstring).

    Seeded: ``torch.manual_seed(seed)`` before building the model (and so dropout), epoch e's batches from
    ``default_rng((seed, e))``. ``resume``: continue ``out_dir/checkpoint`` (same config, device and threads
    aside; same inputs by sha256). ``stop_after_epoch``: stop after that epoch as an interruption would."""
    tc = config.train
    if world_size() > 1:
        raise ConfigError("model tf trains in one process; run `fsbench train --model tf` without torchrun")
    if tc.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device cuda asked for, but torch sees no CUDA device (use --device cpu)")
    threads = torch.get_num_threads()
    torch.set_num_threads(tc.threads)
    try:
        return _train(work, anchors_file, config, Path(out_dir), progress, resume, stop_after_epoch)
    finally:
        torch.set_num_threads(threads)


def _train(work: Path, anchors_file: Path, config: TFConfig, out_dir: Path, progress: bool, resume: bool,
           stop_after_epoch: int | None) -> TFTrainResult:
    tc, device = config.train, torch.device(config.train.device)
    ckpt = out_dir / CHECKPOINT
    if not resume and ckpt.exists():
        raise ConfigError(f"{ckpt} exists: continue it with resume (--resume) or train under another name")
    inputs = inputs_of(work, anchors_file)
    agents = GTAgents(work, config.history_frames, config.forecast.xy_range, config.forecast.future_steps)
    if len(agents) == 0:
        raise DataError(f"{workspace(work).gt_boxes}: no agent of a movable class with a future to train on")
    with_agents = len(agents.samples_with_agents)
    if tc.batch > with_agents:
        log.warning("train.batch %d is larger than the split's %d samples with agents: each step takes all %d",
                    tc.batch, with_agents, with_agents)
    schedules = [agents.schedule(tc.batch, tc.seed, e) for e in range(tc.epochs)]
    total = sum(len(s) for s in schedules)
    lrs = lr_schedule(np.arange(total), total, tc)
    torch.manual_seed(tc.seed)
    model = TrackingForecaster(config, load_anchors(anchors_file, config)).to(device)  # type: ignore[arg-type]
    opt = torch.optim.AdamW(model.parameters(), lr=float(lrs[0]), weight_decay=tc.weight_decay)
    rows: list[dict[str, float]] = []
    start_epoch = step = 0
    if resume:
        if not ckpt.is_dir():
            raise DataError(f"{ckpt} does not exist: nothing to resume; train without --resume first")
        model, meta = load_checkpoint(ckpt, anchors_file, inputs=inputs, device=str(device))
        if _free(model.config) != _free(config):
            raise ConfigError(f"{ckpt / 'config.json'}: the checkpoint's config differs from the one given; resume "
                              "with the same preset and train settings (device and threads may change)")
        opt = torch.optim.AdamW(model.parameters(), lr=float(lrs[0]), weight_decay=tc.weight_decay)
        opt.load_state_dict(read_optimizer(ckpt, "TF", " (`fsbench train --model tf` writes one)"))
        set_rng(read_rng(ckpt), 0, 1, device)
        start_epoch, step = int(meta["epoch"]), int(meta["step"])
        rows = read_table(ckpt / LOSSES).to_pylist()
    last = tc.epochs if stop_after_epoch is None else min(tc.epochs, stop_after_epoch)
    model.train()
    seen, started = 0, time.perf_counter()
    bar = tqdm(total=total, initial=step, desc="train tf", unit="step", disable=not progress)
    running: dict[str, float] = {}
    try:
        for epoch in range(start_epoch, last):
            for samples in schedules[epoch]:
                batch = agents.batch(samples)
                for group in opt.param_groups:
                    group["lr"] = float(lrs[step])
                out = model(batch.inputs.to(device))
                loss, terms = tf_loss(out, batch, config)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                norm = torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
                opt.step()
                values = torch.stack([v.detach().float() for v in terms.values()] + [norm.detach().float()]).tolist()
                row = {"step": step, "epoch": epoch, "lr": float(lrs[step])} | dict(zip([*terms, "grad_norm"], values))
                rows.append(row)
                running = {k: 0.9 * running.get(k, row[k]) + 0.1 * row[k] for k in LOSS_TERMS}
                bar.set_postfix({k: f"{v:.3f}" for k, v in running.items()}, refresh=False)
                bar.update(1)
                step += 1
                seen += len(samples)
            meta = {"format": FORMAT, "model": "tf", "epoch": epoch + 1, "step": step, "epochs": tc.epochs,
                    "train": tc.to_json(), "inputs": inputs}
            write_checkpoint(out_dir, model, opt, meta, loss_table(rows), rng=rng_tensors(),
                             plot_title="TF training losses", plot_terms=LOSS_TERMS)
    finally:
        bar.close()
    return TFTrainResult(out_dir, last, step, loss_table(rows), model, seen, time.perf_counter() - started)


__all__ = ["FORMAT", "TFTrainResult", "inputs_of", "load_checkpoint", "tf_loss", "train"]
