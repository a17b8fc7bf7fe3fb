"""Pretrained weights for a module from a local file only: safetensors, or a torch state dict read
with ``torch.load(..., weights_only=True)`` (never unpickled code). Nothing is downloaded.

Every problem is a one-line :class:`~fsbench.errors.DataError` naming the file and the first
offending key: a missing file, a file that is neither format, a missing, unexpected or misshapen
key, a non-finite value.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Final

import torch
from torch import Tensor, nn

from fsbench.errors import DataError

IGNORED_PREFIXES: Final[tuple[str, ...]] = ("fc.",)
"""Keys dropped before matching: the classifier of a torchvision classification checkpoint, which
a detection backbone has no use for."""
_OPTIONAL_SUFFIX: Final[str] = "num_batches_tracked"
"""BatchNorm counters, absent from many exported checkpoints; a missing one keeps its value."""


def read_state_dict(path: Path) -> dict[str, Tensor]:
    """The tensors of a ``.safetensors`` file, or of a torch file holding a state dict (or a dict
    with a ``state_dict`` entry, as mmdet checkpoints), read with ``weights_only=True``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such weights file (give a local .safetensors or torch state-dict file)")
    with path.open("rb") as fh:
        head = fh.read(9)  # safetensors: an 8-byte header length, then the JSON header
    if path.suffix == ".safetensors" or head[8:9] == b"{":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return dict(load_file(str(path)))
        except (SafetensorError, OSError, ValueError) as exc:
            raise DataError(f"{path}: not a readable safetensors file ({_first_line(exc)})") from None
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for bad files
        raise DataError(f"{path}: not a safetensors file nor a torch state dict readable with weights_only=True "
                        f"({_first_line(exc)})") from None
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping) or not all(isinstance(k, str) and isinstance(v, Tensor) for k, v in obj.items()):
        raise DataError(f"{path}: expected a state dict (a mapping of names to tensors), got {type(obj).__name__}")
    return dict(obj)


def load_weights(module: nn.Module, path: Path, *, prefix: str = "") -> None:
    """Copy the weights of ``path`` (``read_state_dict``) into ``module``: the keys that start with
    ``prefix`` (stripped; e.g. ``img_backbone.`` for a StreamPETR checkpoint), less
    :data:`IGNORED_PREFIXES`, must be exactly ``module.state_dict()``'s (a missing BatchNorm
    ``num_batches_tracked`` excepted), with the same shapes and finite values. Validates everything
    before changing the module."""
    path = Path(path)
    raw = read_state_dict(path)
    state = {k[len(prefix):]: v for k, v in raw.items() if k.startswith(prefix)}
    if not state:
        raise DataError(f"{path}: no key starts with {prefix!r} (its first key is {next(iter(raw), None)!r})")
    state = {k: v for k, v in state.items() if not k.startswith(IGNORED_PREFIXES)}
    own = module.state_dict()
    missing = [k for k in own if k not in state and not k.endswith(_OPTIONAL_SUFFIX)]
    if missing:
        raise DataError(f"{path}: key {prefix + missing[0]!r} is missing ({len(missing)} missing in all; "
                        f"is it a checkpoint of this backbone?)")
    unexpected = [k for k in state if k not in own]
    if unexpected:
        raise DataError(f"{path}: unexpected key {prefix + unexpected[0]!r} ({len(unexpected)} unexpected in all; "
                        f"a prefix to strip, or another architecture?)")
    for k, v in state.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise DataError(f"{path}: key {prefix + k!r} has shape {tuple(v.shape)}, the module's is "
                            f"{tuple(own[k].shape)}")
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise DataError(f"{path}: key {prefix + k!r} has a non-finite value")
    module.load_state_dict(state, strict=False)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


__all__ = ["IGNORED_PREFIXES", "load_weights", "read_state_dict"]
