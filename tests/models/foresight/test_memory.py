"""The joint streaming memory queue: Eq. 1, FIFO and resets, forecast-to-now, top-K selection."""

from __future__ import annotations

import math

import pytest
import torch

from fsbench.models.foresight.config import MemoryConfig
from fsbench.models.foresight.memory import (
    MemoryEntry,
    StreamingMemory,
    ego_motion,
    forecast_to_now,
    pose_matrix,
    rotate_xy,
    rotate_yaw_pairs,
    select_top_k,
    step_of_age,
    transform_points,
)

BATCHES = (1, 2, 3)


def yaw_pose(x: float, y: float, z: float, yaw: float) -> torch.Tensor:
    """A 4x4 ego -> global pose with a rotation about +z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, z], [0, 0, 0, 1]], dtype=torch.float64)


def quat_yaw(yaw: float) -> torch.Tensor:
    return torch.tensor([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], dtype=torch.float64)


@pytest.mark.parametrize("b", BATCHES)
def test_eq1_against_a_hand_computed_pose_pair(b: int) -> None:
    # Previous ego at (10, 0, 0) facing +x; current ego at (12, 1, 0.5) facing +y (yaw 90 deg).
    # p_prev = (3, 0, 1) -> global (13, 0, 1) -> minus t_cur = (1, -1, 0.5) -> R(-90 deg) (x, y) = (y, -x)
    # -> (-1, -1, 0.5). Heading yaw 0 becomes yaw -90 deg: (sin, cos) = (-1, 0); velocity (2, 0) -> (0, -2).
    prev = yaw_pose(10, 0, 0, 0.0).expand(b, 4, 4)
    cur = yaw_pose(12, 1, 0.5, math.pi / 2).expand(b, 4, 4)
    t = ego_motion(prev, cur)
    pts = torch.tensor([3.0, 0.0, 1.0]).expand(b, 5, 3)
    torch.testing.assert_close(transform_points(t, pts), torch.tensor([-1.0, -1.0, 0.5]).expand(b, 5, 3))
    torch.testing.assert_close(rotate_yaw_pairs(t, torch.tensor([0.0, 1.0]).expand(b, 2)),
                               torch.tensor([-1.0, 0.0]).expand(b, 2), atol=1e-7, rtol=0)
    torch.testing.assert_close(rotate_xy(t, torch.tensor([2.0, 0.0]).expand(b, 2)),
                               torch.tensor([0.0, -2.0]).expand(b, 2), atol=1e-7, rtol=0)
    # The (translation, quaternion) form is the same pose.
    q = pose_matrix(torch.tensor([12.0, 1.0, 0.5]).expand(b, 3), quat_yaw(math.pi / 2).expand(b, 4))
    torch.testing.assert_close(q, cur)


def make_entry(b: int, k: int, t_f: int, d: int, c: int, score: float, valid: bool = True) -> MemoryEntry:
    return MemoryEntry(feat=torch.full((b, k, t_f, d), score), traj=torch.zeros(b, k, t_f + 1, 3),
                       box=torch.tensor([2.0, 4.0, 1.5, 0.0, 1.0, 0.0, 0.0]).expand(b, k, 7).clone(),
                       cls=torch.zeros(b, k, c), score=torch.full((b, k), score),
                       valid=torch.full((b, k), valid))


def still(b: int) -> torch.Tensor:
    return torch.eye(4, dtype=torch.float64).expand(b, 4, 4)


@pytest.mark.parametrize("b", BATCHES)
def test_fifo_newest_first_and_resets(b: int) -> None:
    cfg = MemoryConfig(history_frames=3, temporal_queries=2, future_steps=4, conf_decay=1.0)
    mem = StreamingMemory(cfg, batch=b, width=3, classes=2)
    no = torch.zeros(b, dtype=torch.bool)
    # First frame: reset, nothing valid.
    assert mem.pre_update(still(b), torch.zeros(b), no).all()
    assert not mem.temporal_tokens().valid.any()
    for i in range(1, 6):
        mem.push(make_entry(b, 2, 4, 3, 2, score=float(i) / 10))
        assert not mem.pre_update(still(b), torch.full((b,), 0.5 * i), no).any()
    # Five pushes into three slots: newest first 0.5, 0.4, 0.3; tokens age-major (a - 1) * K + k.
    torch.testing.assert_close(mem.data["score"][:, :, 0], torch.tensor([0.5, 0.4, 0.3]).expand(b, 3))
    tok = mem.temporal_tokens()
    assert tok.age[0].tolist() == [1, 1, 2, 2, 3, 3] and tok.slot[0].tolist() == [0, 1] * 3
    assert tok.valid.all()
    # A gap of exactly 2 s keeps the memory; 2.5 s resets it.
    assert not mem.pre_update(still(b), torch.full((b,), 4.5), no).any()
    assert mem.pre_update(still(b), torch.full((b,), 7.0), no).all()
    assert not mem.data["valid"].any()
    # A new scene resets only the flagged slot.
    mem.push(make_entry(b, 2, 4, 3, 2, score=0.9))
    flag = torch.zeros(b, dtype=torch.bool)
    flag[-1] = True
    assert mem.pre_update(still(b), torch.full((b,), 7.5), flag).tolist() == flag.tolist()
    assert mem.data["valid"][:, 0].all(-1).tolist() == (~flag).tolist()
    # Stored tensors are detached.
    x = torch.ones(b, 2, requires_grad=True)
    e = make_entry(b, 2, 4, 3, 2, 0.5)
    mem.push(MemoryEntry(e.feat, e.traj, e.box, e.cls, x * 0.5, e.valid))
    assert not mem.data["score"].requires_grad


@pytest.mark.parametrize("b", BATCHES)
def test_pre_update_moves_the_stored_geometry(b: int) -> None:
    cfg = MemoryConfig(history_frames=2, temporal_queries=1, future_steps=2)
    mem = StreamingMemory(cfg, batch=b, width=1, classes=1)
    no = torch.zeros(b, dtype=torch.bool)
    mem.pre_update(yaw_pose(10, 0, 0, 0.0).expand(b, 4, 4), torch.zeros(b), no)
    e = make_entry(b, 1, 2, 1, 1, 0.5)
    traj = torch.tensor([[3.0, 0.0, 1.0], [4.0, 0.0, 1.0], [5.0, 0.0, 1.0]]).expand(b, 1, 3, 3)
    box = torch.tensor([2.0, 4.0, 1.5, 0.0, 1.0, 2.0, 0.0]).expand(b, 1, 7)
    mem.push(MemoryEntry(e.feat, traj, box, e.cls, e.score, e.valid))
    mem.pre_update((torch.tensor([12.0, 1.0, 0.5]).expand(b, 3), quat_yaw(math.pi / 2).expand(b, 4)),
                   torch.full((b,), 0.5), no)
    # Hand-worked as in the Eq. 1 test: (3,0,1) -> (-1,-1,0.5), (4,0,1) -> (-1,-2,0.5), (5,0,1) -> (-1,-3,0.5).
    want = torch.tensor([[-1.0, -1.0, 0.5], [-1.0, -2.0, 0.5], [-1.0, -3.0, 0.5]]).expand(b, 3, 3)
    torch.testing.assert_close(mem.data["traj"][:, 0, 0], want, atol=1e-6, rtol=0)
    want_box = torch.tensor([2.0, 4.0, 1.5, -1.0, 0.0, 0.0, -2.0]).expand(b, 7)
    torch.testing.assert_close(mem.data["box"][:, 0, 0], want_box, atol=1e-6, rtol=0)
    assert not mem.data["valid"][:, 1].any()


def stored(b: int, t_h: int, k: int, t_f: int, d: int) -> dict[str, torch.Tensor]:
    """Every stored query moves +1 m in x per step from x = 10 * k; feature of step s is s (all D)."""
    steps = torch.arange(t_f + 1, dtype=torch.float32)
    traj = torch.zeros(b, t_h, k, t_f + 1, 3)
    traj[..., 0] = steps + 10 * torch.arange(k, dtype=torch.float32).view(1, 1, k, 1)
    feat = torch.arange(1, t_f + 1, dtype=torch.float32).view(1, 1, 1, t_f, 1).expand(b, t_h, k, t_f, d).clone()
    box = torch.tensor([2.0, 4.0, 1.5, 0.6, 0.8, 0.0, 0.0]).expand(b, t_h, k, 7).clone()
    return {"traj": traj, "feat": feat, "box": box, "cls": torch.zeros(b, t_h, k, 3),
            "score": torch.full((b, t_h, k), 0.5), "valid": torch.ones(b, t_h, k, dtype=torch.bool)}


@pytest.mark.parametrize("b", BATCHES)
def test_forecast_to_now_interpolates_and_invalidates(b: int) -> None:
    # 4 Hz frames, 0.5 s steps: tau = 0.5, 1.0, 1.5, 2.0, 2.5 for a = 1..5; T_f = 2 -> a = 5 invalid.
    tau = step_of_age(5, 0.25, 0.5)
    torch.testing.assert_close(tau, torch.tensor([0.5, 1.0, 1.5, 2.0, 2.5], dtype=torch.float64))
    s = stored(b, 5, 1, 2, 2)
    tok = forecast_to_now(s["traj"], s["feat"], s["box"], s["cls"], s["score"], s["valid"], tau, 0.6, 0.5, 0.1)
    # centre x = tau (1 m per step); features: tau 0.5 -> step 1 (no feature at 0), 1.5 -> 1.5, 2 -> 2.
    torch.testing.assert_close(tok.centre[:, :4, 0], torch.tensor([0.5, 1.0, 1.5, 2.0]).expand(b, 4))
    torch.testing.assert_close(tok.feat[:, :4, 0], torch.tensor([1.0, 1.0, 1.5, 2.0]).expand(b, 4))
    assert tok.valid.tolist() == [[True, True, True, True, False]] * b
    # Tangent (1, 0) per 0.5 s: yaw 0 -> (sin, cos) = (0, 1), velocity 2 m/s; size stored.
    torch.testing.assert_close(tok.yaw[:, :4], torch.tensor([0.0, 1.0]).expand(b, 4, 2))
    torch.testing.assert_close(tok.velocity[:, :4], torch.tensor([2.0, 0.0]).expand(b, 4, 2))
    torch.testing.assert_close(tok.size[:, 0], torch.tensor([2.0, 4.0, 1.5]).expand(b, 3))
    # Score 0.5 * 0.6^(a-1).
    torch.testing.assert_close(tok.score[:, :3], torch.tensor([0.5, 0.3, 0.18]).expand(b, 3))


@pytest.mark.parametrize("b", BATCHES)
def test_forecast_to_now_yaw_from_tangent_or_stored(b: int) -> None:
    s = stored(b, 2, 2, 2, 1)
    # Query 0 moves (0, 1) per step -> yaw 90 deg; query 1 moves (0.05, 0) -> under 0.1 m, stored (0.6, 0.8).
    s["traj"][:, :, 0, :, 0] = 0.0
    s["traj"][:, :, 0, :, 1] = torch.arange(3.0)
    s["traj"][:, :, 1, :, 0] = 0.05 * torch.arange(3.0)
    tok = forecast_to_now(s["traj"], s["feat"], s["box"], s["cls"], s["score"], s["valid"],
                          step_of_age(2, 0.5, 0.5), 0.6, 0.5, 0.1)
    torch.testing.assert_close(tok.yaw[:, 0], torch.tensor([1.0, 0.0]).expand(b, 2), atol=1e-7, rtol=0)
    torch.testing.assert_close(tok.yaw[:, 1], torch.tensor([0.6, 0.8]).expand(b, 2))
    torch.testing.assert_close(tok.velocity[:, 1], torch.tensor([0.1, 0.0]).expand(b, 2))


@pytest.mark.parametrize("b", BATCHES)
def test_top_k_across_frames_and_last_frame(b: int) -> None:
    cfg = MemoryConfig(history_frames=3, temporal_queries=2, future_steps=4, conf_decay=0.5)
    mem = StreamingMemory(cfg, batch=b, width=1, classes=1)
    no = torch.zeros(b, dtype=torch.bool)
    mem.pre_update(still(b), torch.zeros(b), no)
    # Pushed oldest to newest: (0.9, 0.1), (0.2, 0.7), (0.3, 0.4) with the second one invalid at slot 1.
    for t, (s0, s1) in enumerate([(0.9, 0.1), (0.2, 0.7), (0.3, 0.4)]):
        e = make_entry(b, 2, 4, 1, 1, 0.0)
        valid = torch.ones(b, 2, dtype=torch.bool)
        if t == 1:
            valid[:, 0] = False
        mem.push(MemoryEntry(e.feat, e.traj, e.box, e.cls, torch.tensor([s0, s1]).expand(b, 2), valid))
        mem.pre_update(still(b), torch.full((b,), 0.5 * (t + 1)), no)
    # Decayed: a=1 (0.3, 0.4); a=2 (0.2 invalid, 0.35); a=3 (0.9*0.25=0.225, 0.025).
    # Top-2: 0.4 (a=1,k=1), 0.35 (a=2,k=1), across frames.
    sel = mem.select()
    assert sel.age.tolist() == [[1, 2]] * b and sel.slot.tolist() == [[1, 1]] * b
    torch.testing.assert_close(sel.score, torch.tensor([0.4, 0.35]).expand(b, 2))
    mem_last = StreamingMemory(MemoryConfig(history_frames=3, temporal_queries=2, future_steps=4, conf_decay=0.5,
                                            temporal_select="last_frame"), batch=b, width=1, classes=1)
    mem_last.data = mem.data
    sel = mem_last.select()
    assert sel.age.tolist() == [[1, 1]] * b and sel.slot.tolist() == [[1, 0]] * b


def test_select_top_k_ties_and_invalid_last() -> None:
    score = torch.tensor([[0.5, 0.9, 0.5, 0.7]])
    valid = torch.tensor([[True, False, True, True]])
    assert select_top_k(score, valid, 4, 2, False).tolist() == [[3, 0, 2, 1]]
    assert select_top_k(score, valid, 2, 2, True).tolist() == [[0, 1]]
