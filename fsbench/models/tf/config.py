"""Frozen configuration of the tracking-based forecaster TF (ForeSight paper Table 3, "+ TF";
docs/foresight.md part G) and its JSON presets (``fsbench/models/tf/presets/NAME.json``).

``TFConfig``: ``history_frames`` T_h (the tracked positions fed to the history encoder, the current
one included), ``width`` D (the history feature H, the decoder's ``det_width``), ``gru_hidden``,
``position_scale_m`` (history offsets are divided by it before the GRU), ``frame`` (``agent``: each agent is
encoded and decoded alone in its own frame, centre at the origin and heading along +x, the usual frame of
trajectory predictors; ``ego``: all agents of a sample together in the ego frame), ``tracker`` (a preset name of
``fsbench.tracking`` or a tracker .json path, used by ``fsbench predict --model tf``), the
``forecast`` decoder section (``ForecastDecoderConfig`` with ``temporal_anchor`` false: M = kmeans_modes),
the ``loss`` weights and the ``train`` section (``TFTrainConfig``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from fsbench import presets
from fsbench.errors import ConfigError
from fsbench.models.foresight.config import ForecastDecoderConfig, LossConfig
from fsbench.tracking import load_tracker_config

FRAMES = ("agent", "ego")
"""Where TF works: ``agent`` each agent alone in its own frame (origin at its centre, +x its heading: history
offsets rotated by -yaw, the k-means anchors unrotated, the waypoints rotated back by yaw); ``ego`` every agent
of a sample together in the ego frame (the decoder's cross-attention sees the others)."""


def _integer(name: str, value: Any, lo: int, hint: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ConfigError(f"tf config: {name} must be an integer >= {lo} ({hint}), got {value!r}")
    return value


def _number(name: str, value: Any, lo: float, hi: float, hint: str, *, open_lo: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
        and (value > lo if open_lo else value >= lo) and value <= hi
    if not ok:
        bound = f"> {lo}" if open_lo else f">= {lo}"
        raise ConfigError(f"tf config: {name} must be a number {bound} and <= {hi} ({hint}), got {value!r}")
    return float(value)


@dataclasses.dataclass(frozen=True)
class TFTrainConfig:
    """Training on ground-truth histories: ``batch`` samples per step (every GT agent of a movable class
    with a valid future step, in the sample's ego frame), AdamW, linear warm-up then cosine decay
    (``fsbench.models.training.lr_schedule``'s formula), gradient clipping, ``seed``ed."""

    epochs: int = 20
    batch: int = 8
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    warmup_ratio: float = 1.0 / 3.0
    min_lr_ratio: float = 1e-3
    grad_clip: float = 10.0
    seed: int = 0
    device: str = "cpu"
    threads: int = 1

    def __post_init__(self) -> None:
        for name in ("epochs", "batch", "threads"):
            _integer(f"train.{name}", getattr(self, name), 1, "a count")
        _integer("train.warmup_steps", self.warmup_steps, 0, "0: no warm-up")
        _integer("train.seed", self.seed, 0, "any integer >= 0")
        _number("train.lr", self.lr, 0.0, 1.0, "1e-3 by default", open_lo=True)
        _number("train.grad_clip", self.grad_clip, 0.0, math.inf, "10 by default", open_lo=True)
        for name in ("weight_decay", "warmup_ratio", "min_lr_ratio"):
            _number(f"train.{name}", getattr(self, name), 0.0, 1.0, "a fraction")
        if self.device not in ("cpu", "cuda"):
            raise ConfigError(f"tf config: train.device must be cpu or cuda, got {self.device!r}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class TFLossConfig:
    """L = sum over decoder layers of ce_weight CE + ade_weight ADE + fde_weight FDE of the min-ADE mode
    (``fsbench.models.foresight.losses.forecast_loss``; UniAD's TrajLoss weights by default)."""

    ce_weight: float = 0.5
    ade_weight: float = 0.5
    fde_weight: float = 0.25

    def __post_init__(self) -> None:
        for name in ("ce_weight", "ade_weight", "fde_weight"):
            _number(f"loss.{name}", getattr(self, name), 0.0, math.inf, "a loss weight; 0 switches the term off")

    def loss_config(self) -> LossConfig:
        """The ``LossConfig`` that ``forecast_loss`` reads (its forecast weights)."""
        return LossConfig(forecast_ce_weight=self.ce_weight, forecast_ade_weight=self.ade_weight,
                          forecast_fde_weight=self.fde_weight)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _default_forecast() -> ForecastDecoderConfig:
    return ForecastDecoderConfig(width=64, heads=4, ffn=256, layers=2, modes=5, kmeans_modes=5, query_layout="per_mode",
                                 temporal_anchor=False, det_width=64, waypoint_pe_freqs=16, mode_pe_freqs=4)


@dataclasses.dataclass(frozen=True)
class TFConfig:
    """The TF model (see the module docstring)."""

    name: str = "custom"
    history_frames: int = 4          # T_h, the current position included
    width: int = 64                  # D of the history feature H (= forecast.det_width)
    gru_hidden: int = 64
    position_scale_m: float = 10.0   # history offsets (m) / this before the GRU
    tracker: str = "centerpoint"     # fsbench.tracking preset name or .json path (predict)
    frame: str = "agent"             # agent | ego: the frame TF encodes histories and decodes waypoints in
    forecast: ForecastDecoderConfig = dataclasses.field(default_factory=_default_forecast)
    loss: TFLossConfig = dataclasses.field(default_factory=TFLossConfig)
    train: TFTrainConfig = dataclasses.field(default_factory=TFTrainConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str):
            raise ConfigError(f"tf config: name must be a string, got {self.name!r}")
        _integer("history_frames", self.history_frames, 1, "T_h, 4 in the paper; 1 = the current position only")
        _integer("width", self.width, 1, "D, 64 in tf-small")
        _integer("gru_hidden", self.gru_hidden, 1, "the GRU's hidden size")
        _number("position_scale_m", self.position_scale_m, 0.0, 1e4, "10 m by default", open_lo=True)
        for name, kind in (("forecast", ForecastDecoderConfig), ("loss", TFLossConfig), ("train", TFTrainConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(f"tf config: {name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        f = self.forecast
        if f.temporal_anchor:
            raise ConfigError("tf config: forecast.temporal_anchor must be false (TF has no temporal anchor); set "
                              "\"temporal_anchor\": false and modes = kmeans_modes")
        if f.det_width != self.width:
            raise ConfigError(f"tf config: forecast.det_width ({f.det_width}) must equal width ({self.width}), the "
                              "history feature the decoder attends to; set both to the same value")
        if f.kmeans_modes < 1:
            raise ConfigError("tf config: forecast.kmeans_modes must be >= 1 (the modes come from the k-means anchors)")
        if self.frame not in FRAMES:
            raise ConfigError(f"tf config: frame must be one of {', '.join(FRAMES)} (agent: each agent in its own "
                              f"frame; ego: the sample's ego frame), got {self.frame!r}")
        if not isinstance(self.tracker, str) or not self.tracker:
            raise ConfigError(f"tf config: tracker must be a tracker preset name (e.g. centerpoint) or a .json path, "
                              f"got {self.tracker!r}")
        try:
            load_tracker_config(self.tracker)
        except ConfigError as exc:
            raise ConfigError(f"tf config: tracker: {exc}") from None

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "model": "tf", "history_frames": self.history_frames, "width": self.width,
                "gru_hidden": self.gru_hidden, "position_scale_m": self.position_scale_m, "tracker": self.tracker,
                "frame": self.frame, "forecast": self.forecast.to_json(), "loss": self.loss.to_json(), "train": self.train.to_json()}

    @classmethod
    def from_json(cls, raw: Any, source: str = "tf config") -> TFConfig:
        """From a dict as ``to_json`` writes it; missing keys take the defaults, unknown keys are refused.
        A ``model`` key, when present, must be ``tf``."""
        if not isinstance(raw, dict):
            raise ConfigError(f"{source}: expected a JSON object, got {type(raw).__name__}")
        raw = dict(raw)
        model = raw.pop("model", "tf")
        if model != "tf":
            raise ConfigError(f"{source}: a config of model {model!r}, not a TF config")
        scalars = ("name", "history_frames", "width", "gru_hidden", "position_scale_m", "tracker", "frame")
        sections = {"forecast": ForecastDecoderConfig, "loss": TFLossConfig, "train": TFTrainConfig}
        unknown = sorted(set(raw) - set(scalars) - set(sections))
        if unknown:
            raise ConfigError(f"{source}: unknown key {unknown[0]!r} (known: {', '.join([*scalars, *sections])})")
        values: dict[str, Any] = {k: raw[k] for k in scalars if k in raw}
        try:
            for name, kind in sections.items():
                defaults = _default_forecast().to_json() if name == "forecast" else None
                values[name] = presets.section(name, kind, raw.get(name, {}), source, defaults)
            return cls(**values)
        except ConfigError as exc:
            msg = str(exc)
            raise ConfigError(msg if msg.startswith(f"{source}: ") else f"{source}: {msg}") from None

    def with_train(self, overrides: dict[str, Any], source: str = "--config") -> TFConfig:
        """A copy with train-section fields replaced (``fsbench train --config / --epochs / --seed``)."""
        if not isinstance(overrides, dict):
            raise ConfigError(f"{source}: expected a JSON object of train settings, got {type(overrides).__name__}")
        known = {fl.name for fl in dataclasses.fields(TFTrainConfig)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise ConfigError(f"{source}: unknown train key {bad[0]!r} for model tf (known: {', '.join(sorted(known))})")
        try:
            return dataclasses.replace(self, train=dataclasses.replace(self.train, **overrides))
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None


def preset_names() -> list[str]:
    """Names of the shipped presets (``fsbench/models/tf/presets/<name>.json``)."""
    return presets.preset_names("fsbench.models.tf")


def load_preset(name_or_path: str | Path) -> TFConfig:
    """A shipped preset by name (``tf-small``) or a JSON file by path."""
    raw, source = presets.read_preset("fsbench.models.tf", name_or_path, "TF")
    return TFConfig.from_json(raw, source)


__all__ = ["TFConfig", "TFLossConfig", "TFTrainConfig", "load_preset", "preset_names"]
