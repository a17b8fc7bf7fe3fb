"""Built-in forecasters and the loading of plug-in ones.

Built-ins (``--model NAME``; configuration keys in brackets, ``--config '{"key": value}'``):

- ``cv``: constant velocity, the paper's StreamPETR + CV baseline. Each box moves on with its
  detected velocity (a NaN velocity counts as 0): step k at ``xy + v * k * step_s``; 1 mode,
  probability 1. [steps, step_s]
- ``stationary``: the box stays where it is; 1 mode, probability 1. [steps]
- ``anchors``: the k-means anchors of ``fsbench anchors`` (WORK/anchors/anchors.parquet): the
  anchors of the box's class group, rotated by the box's yaw and placed at its centre (they are
  agent-centric: +x along the heading, +y to its left), the anchor frequencies as probabilities
  (uniform where a group has no trajectories). Classes in no group (barrier, traffic_cone by
  default) get the stationary path in every mode, probability 1 on mode 0 and 0 on the others.
  With ``speed_scale`` (off by default), every anchor whose mean speed is at least
  ``min_speed_mps`` is stretched along its path so that its mean speed equals the detection's
  speed, for boxes whose detected speed is at least ``min_speed_mps``: the anchors then give
  shapes (straight, turns, lane changes) at the detected speed. [anchors, speed_scale,
  min_speed_mps]
- ``foresight``: the trained ForeSight model (``fsbench train``; ``fsbench.models.foresight.forecaster``):
  its own detections (they replace the upstream boxes, which are its perception input) with
  M_km + 1 modes x T_f steps and softmax mode probabilities (a detection-only checkpoint: 1 mode, the
  constant-velocity path of each of its boxes). [checkpoint (required; or
  ``--checkpoint``), anchors, device, score_threshold, max_boxes, threads]

- ``tf``: the tracking-based baseline TF (``fsbench train --model tf``; ``fsbench.models.tf.forecaster``):
  a greedy centre-distance tracker over the detections, each track's T_h-step history through a GRU
  encoder and the ForeSight forecast decoder (no temporal attention, no temporal anchor); every box
  unchanged with M_km modes x T_f steps, softmax probabilities and its track id (the run's
  ``track_id`` column, -1 untracked). [checkpoint (required; or ``--checkpoint``), anchors, tracker,
  device, threads]

Plug-ins: ``--model pkg.module:factory``, where ``factory(config: dict) -> Forecaster`` (the
``--config`` object, ``{}`` without one). The module is imported from ``sys.path`` with the
current directory first. A plug-in that loads weights should do so safely:
:func:`load_checkpoint` reads a ``.safetensors`` file (when the package is installed) or a torch
file with ``torch.load(..., weights_only=True)``, which never runs code from the file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import inspect
import json
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import numpy as np

import fsbench.bounds as bounds
from fsbench.anchors.table import anchor_groups, load_anchor_table
from fsbench.errors import ConfigError, DataError
from fsbench.nuscenes.categories import DETECTION_CLASSES
from fsbench.predict.protocol import STEP_S, Forecaster, Frame, ModelContext, Output
from fsbench.runs.predictions import MAX_MODES, MAX_STEPS
from fsbench.runs.workspace import Workspace

log = logging.getLogger(__name__)


class ConstantVelocity:
    """Constant velocity (see the module docstring)."""

    modes = 1

    def __init__(self, steps: int, step_s: float = STEP_S) -> None:
        self.steps, self.step_s = steps, step_s
        self._t = step_s * np.arange(1, steps + 1, dtype=np.float64)  # (T,) seconds after the sample

    def reset(self, scene_token: str) -> None:
        pass

    def step(self, frame: Frame) -> Output:
        b = frame.boxes
        v = np.nan_to_num(b.velocity, nan=0.0)
        trajs = b.translation[:, None, None, :2] + v[:, None, None, :] * self._t[None, None, :, None]
        return Output(trajs, np.ones((len(b), 1)))


class Stationary:
    """Every box stays where it is (see the module docstring)."""

    modes = 1

    def __init__(self, steps: int) -> None:
        self.steps = steps

    def reset(self, scene_token: str) -> None:
        pass

    def step(self, frame: Frame) -> Output:
        b = frame.boxes
        trajs = np.broadcast_to(b.translation[:, None, None, :2], (len(b), 1, self.steps, 2))
        return Output(trajs, np.ones((len(b), 1)))


class AnchorForecaster:
    """k-means anchors per class group (see the module docstring).

    ``anchors`` (G, M, T, 2) agent-centric, ``probs`` (G, M), ``class_group`` (10,) the group
    index of each detection class, -1 for none.
    """

    def __init__(self, anchors: np.ndarray, probs: np.ndarray, class_group: np.ndarray, *,
                 speed_scale: bool = False, min_speed_mps: float = 1.0) -> None:
        g, self.modes, self.steps = anchors.shape[:3]
        # one extra group: the stationary path, probability 1 on mode 0
        self._anchors = np.concatenate([anchors, np.zeros((1, self.modes, self.steps, 2))])
        still = np.zeros((1, self.modes))
        still[0, 0] = 1.0
        self._probs = np.concatenate([probs, still])
        self._group = np.where(class_group < 0, g, class_group).astype(np.int64)
        self.speed_scale, self.min_speed = speed_scale, min_speed_mps
        horizon = self.steps * STEP_S
        # mean speed of each anchor: its path length over the horizon
        seg = np.diff(self._anchors, axis=2, prepend=0.0)
        self._speed = np.hypot(seg[..., 0], seg[..., 1]).sum(axis=2) / horizon  # (G + 1, M)

    def reset(self, scene_token: str) -> None:
        pass

    def step(self, frame: Frame) -> Output:
        b = frame.boxes
        g = self._group[b.detection_class]
        local = self._anchors[g]  # (N, M, T, 2)
        if self.speed_scale:
            speed = np.hypot(b.velocity[:, 0], b.velocity[:, 1])
            moving = np.isfinite(speed) & (speed >= self.min_speed)
            a_speed = self._speed[g]  # (N, M)
            scale = np.where(moving[:, None] & (a_speed >= self.min_speed),
                             np.where(moving, speed, 0.0)[:, None] / np.maximum(a_speed, 1e-9), 1.0)
            local = local * scale[:, :, None, None]
        yaw = b.yaw
        c, s = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
        x, y = local[..., 0], local[..., 1]
        trajs = np.stack([c * x - s * y, s * x + c * y], axis=-1) + b.translation[:, None, None, :2]
        return Output(trajs, self._probs[g])


# ---------------------------------------------------------------------------- configuration
def _options(name: str, config: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(config) - set(defaults))
    if unknown:
        raise ConfigError(f"model {name}: unknown configuration keys {unknown}; known: {', '.join(defaults)}")
    return defaults | config


MAX_STEP_S: Final[float] = 10.0
"""The longest step between forecast positions an option may ask for (s)."""


def _cv(config: dict[str, Any], ctx: ModelContext) -> tuple[Forecaster, dict[str, Any], dict[str, Any]]:
    o = _options("cv", config, {"steps": ctx.steps, "step_s": STEP_S})
    o = {"steps": bounds.integer(o["steps"], "model cv: steps", 1, MAX_STEPS, "forecast steps"),
         "step_s": bounds.number(o["step_s"], "model cv: step_s", 0.0, MAX_STEP_S, lo_open=True, hint="seconds")}
    return ConstantVelocity(o["steps"], o["step_s"]), o, {}


def _stationary(config: dict[str, Any], ctx: ModelContext) -> tuple[Forecaster, dict[str, Any], dict[str, Any]]:
    o = _options("stationary", config, {"steps": ctx.steps})
    o = {"steps": bounds.integer(o["steps"], "model stationary: steps", 1, MAX_STEPS, "forecast steps")}
    return Stationary(o["steps"]), o, {}


def _anchors(config: dict[str, Any], ctx: ModelContext) -> tuple[Forecaster, dict[str, Any], dict[str, Any]]:
    o = _options("anchors", config, {"anchors": str(Workspace(ctx.work).anchors_file), "speed_scale": False,
                                     "min_speed_mps": 1.0})
    path = Path(o["anchors"])
    if not isinstance(o["speed_scale"], bool):
        raise ConfigError(f"model anchors: speed_scale must be true or false, got {o['speed_scale']!r}")
    min_speed = bounds.number(o["min_speed_mps"], "model anchors: min_speed_mps", 0.0, 100.0, lo_open=True, hint="m/s")
    anchors, probs, group_index = load_anchor_table(path, ctx.work)
    groups = anchor_groups(path)
    class_group = np.full(len(DETECTION_CLASSES), -1, np.int64)
    for group, classes in groups.items():
        if group in group_index:
            class_group[[DETECTION_CLASSES.index(c) for c in classes]] = group_index[group]
    model = AnchorForecaster(anchors, probs, class_group, speed_scale=o["speed_scale"], min_speed_mps=min_speed)
    resolved = {"anchors": str(path), "speed_scale": o["speed_scale"], "min_speed_mps": min_speed,
                "groups": {g: c for g, c in groups.items() if g in group_index},
                "modes": model.modes, "steps": model.steps}
    inputs = {"anchors": {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}}
    return model, resolved, inputs


def _foresight(config: dict[str, Any], ctx: ModelContext) -> tuple[Forecaster, dict[str, Any], dict[str, Any]]:
    from fsbench.models.foresight.forecaster import build  # torch only for this model

    return build(config, ctx)


def _tf(config: dict[str, Any], ctx: ModelContext) -> tuple[Forecaster, dict[str, Any], dict[str, Any]]:
    from fsbench.models.tf.forecaster import build  # torch only for this model

    return build(config, ctx)


BUILTINS: Final[dict[str, Callable[[dict[str, Any], ModelContext], tuple[Forecaster, dict[str, Any], dict[str, Any]]]]] = {
    "cv": _cv, "stationary": _stationary, "anchors": _anchors, "foresight": _foresight,
    "tf": _tf}
"""Built-in model name -> builder(config, context) -> (model, resolved config, inputs)."""


@dataclasses.dataclass
class LoadedModel:
    spec: str  # what --model said
    kind: str  # "builtin" or "plugin"
    model: Forecaster
    config: dict[str, Any]  # resolved configuration
    inputs: dict[str, Any]  # files it read: {name: {path, sha256}}

    def to_json(self) -> dict[str, Any]:
        return {"name": self.spec, "kind": self.kind, "config": self.config, "modes": int(self.model.modes),
                "steps": int(self.model.steps)}


def _known() -> str:
    return ", ".join(sorted(BUILTINS)) + ", or a plug-in pkg.module:factory"


def load_model(spec: str, config: dict[str, Any], ctx: ModelContext) -> LoadedModel:
    """The model ``spec`` names (a built-in or ``pkg.module:factory``), built with ``config``."""
    if not isinstance(config, dict):
        raise ConfigError(f"model {spec}: the configuration must be a JSON object, got {type(config).__name__}")
    if spec in BUILTINS:
        model, resolved, inputs = BUILTINS[spec](dict(config), ctx)
        loaded = LoadedModel(spec, "builtin", model, resolved, inputs)
    elif ":" in spec:
        loaded = _load_plugin(spec, config)
    else:
        raise ConfigError(f"unknown model {spec!r}; known: {_known()}")
    _check_model(loaded)
    return loaded


def _load_plugin(spec: str, config: dict[str, Any]) -> LoadedModel:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ConfigError(f"model {spec!r}: a plug-in is named pkg.module:factory; known built-ins: "
                          f"{', '.join(sorted(BUILTINS))}")
    cwd = os.getcwd()
    if cwd not in sys.path:
        sys.path.insert(0, cwd)
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"model {spec}: cannot import module {module_name!r} ({exc}); known: {_known()}") from exc
    except Exception as exc:  # the plug-in's own code failed while it was imported
        raise ConfigError(f"model {spec}: importing module {module_name!r} raised {type(exc).__name__}: {exc}") \
            from exc
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ConfigError(f"model {spec}: module {module_name} has no callable {attr!r} (the factory(config) "
                          "that returns the forecaster)")
    try:
        model = factory(dict(config))
    except Exception as exc:
        raise DataError(f"model {spec}: the factory raised {type(exc).__name__}: {exc}") from exc
    resolved = getattr(model, "config", None)
    inputs = getattr(model, "inputs", None)
    return LoadedModel(spec, "plugin", model, dict(resolved) if isinstance(resolved, dict) else dict(config),
                       dict(inputs) if isinstance(inputs, dict) else {})


def _check_model(loaded: LoadedModel) -> None:
    m = loaded.model
    missing = [a for a in ("modes", "steps", "reset", "step") if not hasattr(m, a)]
    if missing or not callable(m.reset) or not callable(m.step):
        raise DataError(f"model {loaded.spec}: {type(m).__name__} is not a Forecaster (needs attributes modes and "
                        f"steps and methods reset(scene_token) and step(frame); missing: {', '.join(missing) or 'none'})")
    for key, most in (("modes", MAX_MODES), ("steps", MAX_STEPS)):
        v = getattr(m, key)
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 1 <= v <= most:
            raise DataError(f"model {loaded.spec}: {key} must be an integer in [1, {most}] (what a forecast holds), "
                            f"got {v!r}")
    try:
        inspect.signature(m.step).bind(None)
    except (TypeError, ValueError):
        raise DataError(f"model {loaded.spec}: step must take one argument (the frame)") from None


def parse_config(value: str | None) -> dict[str, Any]:
    """``--config``: a JSON object, or the path of a .json file holding one."""
    if value is None or value == "":
        return {}
    text = value
    if not value.lstrip().startswith("{"):
        path = Path(value)
        if not path.is_file():
            raise ConfigError(f"--config {value!r}: neither a JSON object nor an existing .json file")
        text = path.read_text()
    try:
        config = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--config: not valid JSON ({exc})") from None
    if not isinstance(config, dict):
        raise ConfigError(f"--config must be a JSON object, got {type(config).__name__}")
    return config


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A state dict from a checkpoint, loaded without running code from the file: ``.safetensors``
    through the safetensors package (when installed), anything else through
    ``torch.load(path, map_location="cpu", weights_only=True)``."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise DataError(f"checkpoint {path} does not exist")
    if path.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file
        except ImportError:
            raise ConfigError(f"{path}: reading .safetensors needs the safetensors package (pip install "
                              "safetensors), or save the weights with torch.save") from None
        return dict(load_file(str(path), device="cpu"))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle refuses anything but tensors and plain containers
        raise DataError(f"checkpoint {path}: not loadable with weights_only=True ({exc})") from exc
    if not isinstance(state, dict):
        raise DataError(f"checkpoint {path}: expected a state dict, found a {type(state).__name__}")
    return state
