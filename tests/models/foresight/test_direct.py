"""The DP ablation (``propagation: direct_static | direct_velocity``): the memory entry (box extrapolation,
detection feature at every step), the box-motion read of ``forecast_to_now``, the config checks, a 3-frame
stream with the forecast decoder on and off, and a detection-only DP model trained and run by
``fsbench predict --model foresight`` (constant-velocity paths of its own boxes)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from fsbench.anchors.build import run_anchors
from fsbench.anchors.config import AnchorConfig
from fsbench.errors import ConfigError
from fsbench.io.parquet import read_table
from fsbench.models.foresight.config import MemoryConfig
from fsbench.models.foresight.memory import forecast_to_now, step_of_age
from fsbench.models.foresight.model import ForeSight, direct_entry, direct_waypoints
from fsbench.models.foresight.train import TrainConfig, train
from fsbench.predict.runner import run_predict
from fsbench.runs import read_predictions
from fsbench.synth.config import SynthConfig
from tests.models.foresight import test_train
from tests.models.foresight.test_model import (
    T_F,
    T_H,
    C,
    D,
    K,
    N,
    anchor_table,
    frames,
    step,
    tiny_config,
)


def _code(centre: list[list[float]], yaw: list[float], velocity: list[list[float]]) -> torch.Tensor:
    """Box codes (1, A, 10) with size (1, 2, 3) m."""
    a = len(yaw)
    out = torch.zeros(1, a, 10)
    out[0, :, :3] = torch.tensor(centre)
    out[0, :, 3:6] = torch.tensor([1.0, 2.0, 3.0]).log()
    out[0, :, 6], out[0, :, 7] = torch.tensor(yaw).sin(), torch.tensor(yaw).cos()
    out[0, :, 8:10] = torch.tensor(velocity)
    return out


@pytest.mark.parametrize("moving", [False, True])
def test_direct_entry_by_hand(moving: bool) -> None:
    # Three queries, scores sigmoid(0) < sigmoid(2) > sigmoid(1): the top 2 are queries 1 then 2.
    code = _code([[0.0, 0.0, 0.0], [1.0, 2.0, -0.5], [-3.0, 4.0, 0.25]], [0.0, math.pi, 0.5],
                 [[9.0, 9.0], [2.0, -1.0], [0.0, 4.0]])
    logits = torch.tensor([[[0.0, -5.0], [-5.0, 2.0], [1.0, -5.0]]])
    features = torch.arange(3 * 4, dtype=torch.float32).view(1, 3, 4)
    e = direct_entry(code, logits, features, k=2, steps=3, step_dt_s=0.5, moving=moving)
    assert e.feat.shape == (1, 2, 3, 4) and e.traj.shape == (1, 2, 4, 3)
    # the same detection feature at every step
    torch.testing.assert_close(e.feat[0, 0], torch.tensor([4.0, 5.0, 6.0, 7.0]).expand(3, 4))
    torch.testing.assert_close(e.feat[0, 1], torch.tensor([8.0, 9.0, 10.0, 11.0]).expand(3, 4))
    if moving:   # direct_velocity: centre + v tau 0.5 s, z constant
        want0 = [[1.0, 2.0, -0.5], [2.0, 1.5, -0.5], [3.0, 1.0, -0.5], [4.0, 0.5, -0.5]]
        want1 = [[-3.0, 4.0, 0.25], [-3.0, 6.0, 0.25], [-3.0, 8.0, 0.25], [-3.0, 10.0, 0.25]]
    else:        # direct_static: the centre at every step
        want0, want1 = [[1.0, 2.0, -0.5]] * 4, [[-3.0, 4.0, 0.25]] * 4
    torch.testing.assert_close(e.traj[0], torch.tensor([want0, want1]), atol=1e-6, rtol=0)
    # the box: size, (sin, cos) yaw, velocity of the kept queries
    torch.testing.assert_close(e.box[0, 0], torch.tensor([1.0, 2.0, 3.0, 0.0, -1.0, 2.0, -1.0]), atol=1e-6,
                               rtol=0)
    torch.testing.assert_close(e.score[0], torch.tensor([2.0, 1.0]).sigmoid())
    assert e.valid.all() and not e.traj.requires_grad


def test_direct_waypoints_constant_velocity_matches_hand() -> None:
    wp = direct_waypoints(torch.tensor([[[1.0, -1.0]]]), torch.tensor([[[0.5, 2.0]]]), 2, 0.5, moving=True)
    torch.testing.assert_close(wp, torch.tensor([[[[1.25, 0.0], [1.5, 1.0]]]]))
    still = direct_waypoints(torch.tensor([[[1.0, -1.0]]]), torch.tensor([[[0.5, 2.0]]]), 2, 0.5, moving=False)
    torch.testing.assert_close(still, torch.tensor([[[[1.0, -1.0], [1.0, -1.0]]]]))


def test_forecast_to_now_box_motion_reads_the_stored_yaw_and_velocity() -> None:
    # One entry (a = 1, tau = 1), two queries; T_f = 2. Query 0 is static at (5, 0) with a stored heading of
    # 90 deg and velocity (0, 3) (direct_static keeps the detector's velocity); query 1 moves +1 m in x per step
    # but is stored reversing (heading 180 deg, velocity (-2, 0)).
    traj = torch.zeros(1, 1, 2, 3, 3)
    traj[0, 0, 0, :, 0] = 5.0
    traj[0, 0, 1, :, 0] = torch.arange(3.0)
    feat = torch.ones(1, 1, 2, 2, 4)
    box = torch.tensor([[[[1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 3.0], [1.0, 2.0, 3.0, 0.0, -1.0, -2.0, 0.0]]]])
    cls, score = torch.zeros(1, 1, 2, C), torch.full((1, 1, 2), 0.5)
    valid = torch.ones(1, 1, 2, dtype=torch.bool)
    tau = step_of_age(1, 0.5, 0.5)
    tok = forecast_to_now(traj, feat, box, cls, score, valid, tau, 0.6, 0.5, 0.1, box_motion=True)
    torch.testing.assert_close(tok.centre[0], torch.tensor([[5.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    torch.testing.assert_close(tok.yaw[0], torch.tensor([[1.0, 0.0], [0.0, -1.0]]))
    torch.testing.assert_close(tok.velocity[0], torch.tensor([[0.0, 3.0], [-2.0, 0.0]]))
    # without the switch: the tangent (query 0 static: stored yaw, velocity 0; query 1: yaw 0, 2 m/s)
    ref = forecast_to_now(traj, feat, box, cls, score, valid, tau, 0.6, 0.5, 0.1)
    torch.testing.assert_close(ref.yaw[0], torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
    torch.testing.assert_close(ref.velocity[0], torch.tensor([[0.0, 0.0], [2.0, 0.0]]))
    torch.testing.assert_close(tok.centre, ref.centre)
    torch.testing.assert_close(tok.feat, ref.feat)


def test_direct_config_checks() -> None:
    for prop in ("direct_static", "direct_velocity"):
        for enabled in (True, False):
            config = tiny_config(propagation=prop, forecast_enabled=enabled)
            assert config.uses_memory and config.direct
        with pytest.raises(ConfigError, match=f"propagation {prop} needs memory.history_frames >= 1"):
            tiny_config(propagation=prop, memory=MemoryConfig(history_frames=0, temporal_queries=K,
                                                              future_steps=T_F))
        with pytest.raises(ConfigError, match="must equal memory.temporal_queries.*set both"):
            tiny_config(propagation=prop, forecast_enabled=False,
                        memory=MemoryConfig(history_frames=T_H, temporal_queries=K + 1, future_steps=T_F))
    with pytest.raises(ConfigError, match="propagation forecast needs forecast.enabled true"):
        tiny_config(propagation="forecast", forecast_enabled=False)
    assert not tiny_config(propagation="none").uses_memory and tiny_config().uses_memory
    assert not tiny_config().direct
    round_trip = tiny_config(propagation="direct_velocity", forecast_enabled=False)
    assert type(round_trip).from_json(round_trip.to_json()) == round_trip


@pytest.mark.parametrize("prop", ["direct_static", "direct_velocity"])
@pytest.mark.parametrize("enabled", [True, False])
def test_three_frame_direct_stream(prop: str, enabled: bool) -> None:
    config = tiny_config(propagation=prop, forecast_enabled=enabled)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = ForeSight(config, anchor_table() if enabled else None).eval()
    b, q = 2, N + K
    with torch.no_grad():
        for t, frame in enumerate(frames(b, 3, seed=4)):
            out = step(model, frame, t, [t == 0] * b)
            assert out.boxes.shape == (b, 2, q, 10) and torch.isfinite(out.boxes).all()
            if enabled:
                assert out.waypoints is not None and out.waypoints.shape == (b, 2, q, 3, T_F, 2)
                assert torch.isfinite(out.waypoints).all()
            else:
                assert out.waypoints is None and out.forecast is None
            memory = model.memory
            assert memory is not None and memory.box_motion
            assert memory.data["valid"].all(-1).tolist() == [[a <= t for a in range(T_H)]] * b
            assert bool(out.detection.from_memory[:, N:].any()) == (t > 0)
            # the newest entry: the kept queries' final detection features at every step
            kept = memory.data["feat"][:, 0]
            assert kept.shape == (b, K, T_F, D) and torch.equal(kept, kept[:, :, :1].expand_as(kept))
            feats = out.detection.features
            assert all(bool((feats[i] == kept[i, j, 0]).all(-1).any()) for i in range(b) for j in range(K))
            traj = memory.data["traj"][:, 0]
            if prop == "direct_static":
                assert torch.equal(traj, traj[:, :, :1].expand_as(traj))
            else:
                v = memory.data["box"][:, 0, :, 5:7]
                torch.testing.assert_close(traj[:, :, 2, :2] - traj[:, :, 1, :2], 0.5 * v, atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------- train + predict (4-frame DP)
WORLD = SynthConfig(train_scenes=1, val_scenes=1, samples_per_scene=5, seed=9, detector_presets=("strong",))


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, synth_world) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("foresight_dp")
    w = synth_world(WORLD)
    data, work = w.data, w.work("val", root / "work")
    run_anchors(work, AnchorConfig(modes=test_train.M_KM, seed=0, full_future_only=False), progress=False)
    return work, data / "detections" / "strong_val.json", work / "anchors" / "anchors.parquet"


def test_detection_only_dp_trains_and_predicts(world, tmp_path) -> None:
    work, det, anchors = world
    config = dataclasses.replace(test_train.tiny_config(), propagation="direct_velocity", forecast_enabled=False)
    cfg = TrainConfig(epochs=2, batch=2, seq_split=1, lr=1e-2, warmup_steps=1, seed=0, max_boxes=test_train.P)
    res = train(work, det, anchors, config, cfg, tmp_path / "m", progress=False)
    t = read_table(tmp_path / "m" / "losses.parquet").to_pandas()
    assert len(t) == res.steps and np.isfinite(t["total"]).all() and (t["forecast"] == 0).all()
    run_predict(work, det, "foresight", "dp", {"checkpoint": str(tmp_path / "m")}, progress=False)
    pred, _ = read_predictions(work / "runs" / "dp" / "predictions.parquet", 500)
    queries = config.detection.queries + config.detection.temporal_queries
    assert np.bincount(pred.sample).tolist() == [queries] * len(pred.sample_tokens)
    assert pred.trajs.shape[1:] == (1, 12, 2) and np.all(pred.trajs_prob == 1.0)
    # each box moves on at its own (global) velocity: step k at xy + v k 0.5 s
    steps = 0.5 * np.arange(1, 13)
    want = pred.translation[:, None, None, :2] + pred.velocity[:, None, None, :] * steps[None, None, :, None]
    np.testing.assert_allclose(pred.trajs, want, atol=1e-6)
