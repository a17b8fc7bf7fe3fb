"""A plug-in forecaster for the tests: a small torch module behind ``factory(config)``.

``--model tests.predict.plugin_model:factory``. The module maps each box's velocity (NaN -> 0)
to M paths of T steps: mode k moves at ``speed[k]`` times the velocity (a linear layer whose
weights are set so; a checkpoint saved with ``torch.save(module.state_dict(), path)`` replaces
them). Test switches in the config: ``fail_at`` (raise at that sample index of a scene),
``bad_shape`` (one mode too few), ``nan`` (a NaN in the paths), ``drop_half`` (keep the first
half of the boxes), ``tensor`` (return torch tensors).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fsbench.predict import Frame, Output, load_checkpoint


class VelocityHead(torch.nn.Module):
    """(N, 2) velocities -> (N, M, T, 2) displacements."""

    def __init__(self, modes: int, steps: int, step_s: float = 0.5) -> None:
        super().__init__()
        self.modes, self.steps = modes, steps
        self.linear = torch.nn.Linear(2, modes * steps * 2, bias=False, dtype=torch.float64)
        speed = torch.linspace(1.0, 0.5, modes, dtype=torch.float64) if modes > 1 else torch.ones(1, dtype=torch.float64)
        t = step_s * torch.arange(1, steps + 1, dtype=torch.float64)
        w = torch.zeros(modes, steps, 2, 2, dtype=torch.float64)
        w[..., 0, 0] = speed[:, None] * t[None, :]
        w[..., 1, 1] = speed[:, None] * t[None, :]
        with torch.no_grad():
            self.linear.weight.copy_(w.reshape(-1, 2))

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return self.linear(v).reshape(-1, self.modes, self.steps, 2)


class TorchForecaster:
    def __init__(self, config: dict[str, Any]) -> None:
        self.config = {"modes": 2, "steps": 12} | config
        self.modes, self.steps = int(self.config["modes"]), int(self.config["steps"])
        self.head = VelocityHead(self.modes, self.steps).eval()
        if "checkpoint" in config:
            self.head.load_state_dict(load_checkpoint(config["checkpoint"]))
        self.calls: list[tuple[str, str, int]] = []

    def reset(self, scene_token: str) -> None:
        self.calls.append(("reset", scene_token, -1))

    def step(self, frame: Frame) -> Output:
        self.calls.append(("step", frame.sample_token, frame.index_in_scene))
        c = self.config
        if c.get("fail_at") is not None and frame.index_in_scene == c["fail_at"]:
            raise RuntimeError("the tracker lost its state")
        boxes = frame.boxes
        if c.get("drop_half"):
            boxes = boxes.take(np.arange(len(boxes) // 2))
        v = torch.tensor(np.nan_to_num(boxes.velocity, nan=0.0))  # the frame's arrays are read-only: copy
        with torch.no_grad():
            trajs = self.head(v) + torch.tensor(boxes.translation[:, None, None, :2])
        probs = torch.full((len(boxes), self.modes), 1.0 / self.modes, dtype=torch.float64)
        if c.get("bad_shape"):
            trajs, probs = trajs[:, :-1], probs[:, :-1]
        if c.get("nan") and len(boxes):
            trajs = trajs.clone()
            trajs[0, 0, 3, 1] = float("nan")
        if not c.get("tensor"):
            trajs, probs = trajs.numpy(), probs.numpy()
        return Output(trajs, probs, boxes if c.get("drop_half") else None)


def factory(config: dict[str, Any]) -> TorchForecaster:
    return TorchForecaster(config)


def broken_factory(config: dict[str, Any]) -> TorchForecaster:
    raise ValueError("no weights given")


def not_a_model(config: dict[str, Any]) -> object:
    return object()
