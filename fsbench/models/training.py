"""Model-agnostic training utilities shared by ForeSight (``fsbench.models.foresight.train``) and TF
(``fsbench.models.tf.train``): the learning-rate schedule, the per-step loss table and its plot, sha256 of the
input files, torch's generator and optimiser states as safetensors + JSON (never pickle) and the atomically
written checkpoint directory, read back by ``read_checkpoint_json`` / ``load_weights`` / ``read_optimizer``.

Layout of a model's ``out_dir`` (``Workspace.model(name)``): ``losses.parquet`` (one row per step),
``losses.png`` and ``checkpoint/`` (the last finished epoch, replaced in one rename): ``model.safetensors``,
``config.json`` (the model config's ``to_json()``), ``meta.json`` (written by the caller), ``optimizer.safetensors``
+ ``optimizer.json``, ``rng.safetensors``, ``scaler.json`` (a GradScaler state, ``{}`` without AMP) and
``losses.parquet`` (the table up to that epoch: what a resume continues).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import orjson
import pyarrow as pa
import torch
import torch.distributed as dist
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import Tensor

from fsbench.errors import ConfigError, DataError
from fsbench.io.atomic import atomic_directory, atomic_write_bytes
from fsbench.io.parquet import write_table

CHECKPOINT = "checkpoint"
"""The checkpoint directory inside a model's ``out_dir``."""
LOSSES = "losses.parquet"
"""The per-step loss table (in ``out_dir`` and in ``out_dir/checkpoint``)."""
LOSS_PLOT = "losses.png"
SMOOTH_STEPS = 50
"""The running-mean window of ``loss_plot``."""


class ScheduleConfig(Protocol):
    """What ``lr_schedule`` reads of a train config (ForeSight's ``TrainConfig``, TF's ``TFTrainConfig``)."""

    lr: float
    warmup_steps: int
    warmup_ratio: float
    min_lr_ratio: float


# ---------------------------------------------------------------------------- pure functions
def lr_schedule(step: np.ndarray, total: int, config: ScheduleConfig) -> np.ndarray:
    """The learning rate (S,) at the steps (S,) of a run of ``total`` steps: linear warm-up then cosine decay
    (mmcv CosineAnnealing + linear warm-up),

    lr(i) = cos(i) (1 - (1 - i / warmup_steps)(1 - warmup_ratio)) for i < warmup_steps, else cos(i), with
    cos(i) = lr_min + (lr - lr_min)(1 + cos(pi i / total)) / 2 and lr_min = min_lr_ratio lr."""
    i = np.asarray(step, np.float64)
    lo = config.lr * config.min_lr_ratio
    lr = lo + (config.lr - lo) * (1 + np.cos(np.pi * i / max(total, 1))) / 2
    if config.warmup_steps:
        k = (1 - i / config.warmup_steps) * (1 - config.warmup_ratio)
        lr = np.where(i < config.warmup_steps, lr * (1 - k), lr)
    return lr


def loss_table(rows: list[dict[str, float]]) -> pa.Table:
    """The per-step loss table: step, epoch (int64), lr and every other key of the rows (float64; the loss
    terms and grad_norm), in the first row's order."""
    if not rows:
        return pa.table({"step": pa.array([], pa.int64()), "epoch": pa.array([], pa.int64()),
                         "lr": pa.array([], pa.float64())})
    names = list(rows[0])
    cols = {n: pa.array([r[n] for r in rows], pa.int64() if n in ("step", "epoch") else pa.float64()) for n in names}
    return pa.table(cols)


def loss_plot(losses: pa.Table, name: str, *, title: str = "ForeSight training losses",
              terms: tuple[str, ...] = ("total", "det", "forecast")) -> bytes:
    """PNG of the loss-table columns ``terms`` (by default ForeSight's total, detection and forecast losses)
    against the step, each the running mean of the last ``SMOOTH_STEPS`` steps (fewer at the start)."""
    from fsbench.plots import loss_figure, png_bytes

    curves = {}
    for key in terms:
        if key in losses.column_names:
            v = np.asarray(losses.column(key).to_numpy(zero_copy_only=False), float)
            c = np.concatenate([[0.0], np.cumsum(v)])
            lo = np.maximum(np.arange(1, len(v) + 1) - SMOOTH_STEPS, 0)
            curves[key] = (c[1:] - c[lo]) / (np.arange(1, len(v) + 1) - lo)
    step = np.asarray(losses.column("step").to_numpy(zero_copy_only=False)) if losses.num_rows else np.zeros(0)
    return png_bytes(loss_figure(step, curves, f"{title}, {name}\n"
                                              f"(running mean of the last {SMOOTH_STEPS} steps)"))


# ---------------------------------------------------------------------------- files and inputs
def sha256(path: Path) -> str:
    """The hex sha256 of a file's bytes (what a checkpoint's ``meta.json`` ``inputs`` record)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def check_inputs(checkpoint: Path, meta: dict[str, Any], current: dict[str, dict[str, str]]) -> None:
    """DataError naming the first input whose sha256 differs from the one the checkpoint was trained on."""
    for name, now in current.items():
        was = meta.get("inputs", {}).get(name, {}).get("sha256")
        if was != now["sha256"]:
            raise DataError(f"{checkpoint}: trained with {name} sha256 {str(was)[:12]}, but {now['path']} has "
                            f"{now['sha256'][:12]}; use the same {name} file or train a new model")


def read_checkpoint_json(path: Path, kind: str = "ForeSight", hint: str = "") -> Any:
    """A checkpoint's JSON file; a missing or invalid one is a DataError naming the file (``kind``: the
    checkpoint's model in the message, ``hint``: what writes one)."""
    if not path.is_file():
        raise DataError(f"{path} does not exist: not a complete {kind} checkpoint{hint}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None


# ---------------------------------------------------------------------------- processes and generator states
def world_size() -> int:
    """W: the processes of this run (``torch.distributed``'s group when joined, else torchrun's ``WORLD_SIZE``)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return int(os.environ.get("WORLD_SIZE", "1"))


def _gather(x: Tensor, world: int, device: torch.device) -> list[Tensor]:
    """Every rank's copy of ``x`` (same shape on all ranks), on the CPU; a collective call."""
    y = x.to(device)
    out = [torch.empty_like(y) for _ in range(world)]
    dist.all_gather(out, y)
    return [o.cpu() for o in out]


def rng_tensors(world: int = 1, device: torch.device | None = None) -> dict[str, Tensor]:
    """torch's generator states: ``cpu`` (and ``cuda{i}``); under W > 1 processes (a collective call) also
    each rank's ``cpu.rank{r}`` (and ``cuda.rank{r}`` of its device), ``cpu`` being rank 0's."""
    out = {"cpu": torch.get_rng_state()}
    if world > 1 and device is not None:
        out = {f"cpu.rank{r}": t for r, t in enumerate(_gather(torch.get_rng_state(), world, device))}
        out["cpu"] = out["cpu.rank0"].clone()
        if device.type == "cuda":
            out |= {f"cuda.rank{r}": t for r, t in enumerate(_gather(torch.cuda.get_rng_state(device), world,
                                                                      device))}
    elif torch.cuda.is_available():
        out |= {f"cuda{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())}
    return out


def set_rng(rng: dict[str, Tensor], rank: int = 0, world: int = 1, device: torch.device | None = None) -> None:
    """Restore the generator states ``rng_tensors`` returned (rank ``rank``'s under W > 1 processes)."""
    device = torch.device("cpu") if device is None else device
    if world > 1:
        torch.set_rng_state(rng[f"cpu.rank{rank}"])
        if device.type == "cuda" and f"cuda.rank{rank}" in rng:
            torch.cuda.set_rng_state(rng[f"cuda.rank{rank}"], device)
        return
    torch.set_rng_state(rng["cpu"])
    if device.type == "cuda" and "cuda0" in rng:
        torch.cuda.set_rng_state_all([rng[f"cuda{i}"] for i in range(torch.cuda.device_count()) if f"cuda{i}" in rng])


# ---------------------------------------------------------------------------- optimiser state
def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """(tensors, meta) of an optimiser's state dict: the per-parameter tensors as ``"{index}.{key}"`` (for
    safetensors) and the JSON rest (param_groups, each index's state keys)."""
    sd = opt.state_dict()
    tensors = {f"{i}.{k}": v.detach().cpu().contiguous() for i, st in sd["state"].items() for k, v in st.items()}
    return tensors, {"param_groups": sd["param_groups"], "state": {str(i): sorted(st) for i, st in sd["state"].items()}}


def optimizer_state(tensors: dict[str, Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    """The optimiser state dict of ``optimizer_tensors``' (tensors, meta), for ``load_state_dict``."""
    state = {int(i): {k: tensors[f"{i}.{k}"] for k in keys} for i, keys in meta["state"].items()}
    return {"state": state, "param_groups": meta["param_groups"]}


# ---------------------------------------------------------------------------- checkpoints
def write_checkpoint(out_dir: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, meta: dict[str, Any],
                     losses: pa.Table, *, rng: dict[str, Tensor] | None = None,
                     scaler: dict[str, Any] | None = None, plot_title: str = "ForeSight training losses",
                     plot_terms: tuple[str, ...] = ("total", "det", "forecast")) -> Path:
    """``out_dir/checkpoint/`` (see the module docstring), replaced atomically; then ``out_dir/losses.parquet``
    and its plot ``out_dir/losses.png``. ``model``: a module with a ``config`` holding ``to_json()`` and
    ``name`` (ForeSight, or TF's ``TrackingForecaster``).
    ``rng``: the generator states to keep (default: this process's); ``scaler``: the GradScaler state;
    ``plot_title`` / ``plot_terms``: the loss plot's title and the loss-table columns it draws."""
    opt_tensors, opt_meta = optimizer_tensors(opt)
    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    dump = orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS
    with atomic_directory(Path(out_dir) / CHECKPOINT, overwrite=True) as tmp:
        (tmp / "model.safetensors").write_bytes(st_save(weights))
        (tmp / "optimizer.safetensors").write_bytes(st_save(opt_tensors))
        (tmp / "optimizer.json").write_bytes(orjson.dumps(opt_meta, option=dump))
        (tmp / "rng.safetensors").write_bytes(st_save(rng_tensors() if rng is None else rng))
        (tmp / "scaler.json").write_bytes(orjson.dumps(scaler or {}, option=dump))
        (tmp / "config.json").write_bytes(orjson.dumps(model.config.to_json(), option=dump))
        (tmp / "meta.json").write_bytes(orjson.dumps(meta, option=dump))
        write_table(losses, tmp / LOSSES)
    write_table(losses, Path(out_dir) / LOSSES)
    name = model.config.name or Path(out_dir).name
    atomic_write_bytes(Path(out_dir) / LOSS_PLOT, loss_plot(losses, name, title=plot_title, terms=plot_terms))
    return Path(out_dir) / CHECKPOINT


def check_format(checkpoint: Path, meta: Any, expected: str, kind: str, hint: str) -> None:
    """ConfigError unless ``checkpoint/meta.json``'s ``format`` is ``expected`` (what fsbench's trainer of
    ``kind`` writes; ``hint``: the command that does)."""
    fmt = meta.get("format") if isinstance(meta, dict) else None
    if fmt != expected:
        other = ("ForeSight" if isinstance(fmt, str) and fmt.startswith("fsbench-foresight") else
                 "TF" if isinstance(fmt, str) and fmt.startswith("fsbench-tf") else None)
        fix = (f"a checkpoint of {other}: use --model {other.lower()}, or a checkpoint of `{hint}`" if other
               else f"use a checkpoint of `{hint}`")
        raise ConfigError(f"{Path(checkpoint) / 'meta.json'}: format {fmt!r}: {f'a {other}' if other else 'not an fsbench'}"
                          f" checkpoint, not of {kind} ({expected}); {fix}")


def load_weights(model: torch.nn.Module, checkpoint: Path, kind: str = "ForeSight") -> None:
    """Load ``checkpoint/model.safetensors`` into ``model`` (read only as safetensors, never unpickled); a
    missing, unreadable or ill-fitting file, or weights that are not finite (a diverged training), is a
    DataError naming it (``kind``: the model in the message) and the first keys that do not fit."""
    weights = Path(checkpoint) / "model.safetensors"
    try:
        state = st_load(weights.read_bytes())
    except FileNotFoundError:
        raise DataError(f"{weights} does not exist: not a complete {kind} checkpoint") from None
    except (SafetensorError, ValueError) as exc:
        raise DataError(f"{weights} is not a safetensors file ({exc}); pickles are never loaded") from None
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [k for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k].shape)]
    if missing or unexpected or shapes:
        parts = [f"{len(missing)} missing (first {missing[0]} {tuple(expected[missing[0]].shape)})" if missing else "",
                 f"{len(unexpected)} unexpected (first {unexpected[0]} {tuple(state[unexpected[0]].shape)})"
                 if unexpected else "",
                 f"{len(shapes)} of another shape (first {shapes[0]}: {tuple(state[shapes[0]].shape)} in the file, "
                 f"{tuple(expected[shapes[0]].shape)} in the model)" if shapes else ""]
        raise DataError(f"{weights} does not fit {Path(checkpoint) / 'config.json'}: keys "
                        + "; ".join(p for p in parts if p))
    bad = next((k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())), None)
    if bad is not None:
        share = float((~torch.isfinite(state[bad])).float().mean())
        raise DataError(f"{weights}: weight {bad} holds NaN or infinite values ({share:.0%} of it): the training "
                        "diverged; train again (e.g. with a lower lr or grad_clip) or use an earlier checkpoint")
    model.load_state_dict(state)


def read_optimizer(checkpoint: Path, kind: str = "ForeSight", hint: str = "") -> dict[str, Any]:
    """The optimiser state dict of ``checkpoint/optimizer.safetensors`` + ``optimizer.json``."""
    return optimizer_state(st_load((Path(checkpoint) / "optimizer.safetensors").read_bytes()),
                           read_checkpoint_json(Path(checkpoint) / "optimizer.json", kind, hint))


def read_rng(checkpoint: Path) -> dict[str, Tensor]:
    """The generator states of ``checkpoint/rng.safetensors`` (for ``set_rng``)."""
    return st_load((Path(checkpoint) / "rng.safetensors").read_bytes())


__all__ = ["CHECKPOINT", "LOSSES", "LOSS_PLOT", "SMOOTH_STEPS", "ScheduleConfig", "check_format", "check_inputs",
           "load_weights", "loss_plot", "loss_table", "lr_schedule", "optimizer_state", "optimizer_tensors", "read_checkpoint_json",
           "read_optimizer", "read_rng", "rng_tensors", "set_rng", "sha256", "world_size", "write_checkpoint"]
