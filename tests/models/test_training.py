"""The model-agnostic training utilities (fsbench.models.training) and the shared config-section parser."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch

from fsbench import presets
from fsbench.errors import ConfigError, DataError
from fsbench.models.foresight.train import TrainConfig
from fsbench.models.tf.config import TFTrainConfig
from fsbench.models.training import (
    CHECKPOINT,
    LOSSES,
    check_inputs,
    load_weights,
    loss_plot,
    loss_table,
    lr_schedule,
    optimizer_state,
    optimizer_tensors,
    read_checkpoint_json,
    read_optimizer,
    read_rng,
    rng_tensors,
    set_rng,
    sha256,
    write_checkpoint,
)


def test_lr_schedule_hand_values() -> None:
    c = TrainConfig(lr=1.0, warmup_steps=2, warmup_ratio=0.5, min_lr_ratio=0.0)
    lr = lr_schedule(np.arange(5), 4, c)
    # cosine (1 + cos(pi i / 4)) / 2; warm-up factor 1 - (1 - i / 2) * 0.5 for i < 2
    assert lr[0] == pytest.approx(0.5)
    assert lr[1] == pytest.approx((1 + np.cos(np.pi / 4)) / 2 * 0.75)
    assert lr[2] == pytest.approx(0.5) and lr[4] == pytest.approx(0.0)


def test_lr_schedule_reads_any_train_config() -> None:
    tf = TFTrainConfig(lr=3e-3, warmup_steps=7, warmup_ratio=0.2, min_lr_ratio=0.01)
    fs = TrainConfig(lr=3e-3, warmup_steps=7, warmup_ratio=0.2, min_lr_ratio=0.01)
    np.testing.assert_array_equal(lr_schedule(np.arange(50), 50, tf), lr_schedule(np.arange(50), 50, fs))


def test_loss_plot_smooths_each_term(monkeypatch) -> None:
    from fsbench import plots

    seen = {}

    def spy(step, losses, title):
        seen.update(step=step, losses=losses, title=title)
        return real(step, losses, title)

    real = plots.loss_figure
    monkeypatch.setattr(plots, "loss_figure", spy)
    n = 60
    table = pa.table({"step": np.arange(n), "total": np.arange(n, dtype=float), "det": np.ones(n),
                      "forecast": np.zeros(n)})
    assert loss_plot(table, "tiny")[:4] == b"\x89PNG"
    # running mean of the last 50 steps: step 0 -> 0, step 9 -> mean(0..9) = 4.5, step 59 -> mean(10..59) = 34.5
    np.testing.assert_allclose(seen["losses"]["total"][[0, 9, 59]], [0.0, 4.5, 34.5])
    assert set(seen["losses"]) == {"total", "det", "forecast"} and "tiny" in seen["title"]
    np.testing.assert_allclose(seen["losses"]["det"], 1.0)


def test_loss_table_types() -> None:
    t = loss_table([{"step": 0, "epoch": 0, "lr": 0.1, "ce": 1}, {"step": 1, "epoch": 0, "lr": 0.2, "ce": 2}])
    assert t.column_names == ["step", "epoch", "lr", "ce"]
    assert t.schema.field("step").type == pa.int64() and t.schema.field("ce").type == pa.float64()
    assert loss_table([]).column_names == ["step", "epoch", "lr"]


@dataclasses.dataclass(frozen=True)
class _Config:
    name: str = "tiny"

    def to_json(self) -> dict:
        return {"name": self.name}


class _Net(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(3, 2)
        self.config = _Config()


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = _Net()
    opt = torch.optim.AdamW(net.parameters(), lr=0.1)
    net.lin(torch.randn(4, 3)).sum().backward()
    opt.step()
    rows = [{"step": 0, "epoch": 0, "lr": 0.1, "total": 1.0}]
    ckpt = write_checkpoint(tmp_path, net, opt, {"epoch": 1, "inputs": {}}, loss_table(rows), plot_terms=("total",))
    assert ckpt == tmp_path / CHECKPOINT and (tmp_path / LOSSES).is_file() and (tmp_path / "losses.png").is_file()
    assert sorted(p.name for p in ckpt.iterdir()) == ["config.json", "losses.parquet", "meta.json", "model.safetensors",
                                                      "optimizer.json", "optimizer.safetensors", "rng.safetensors",
                                                      "scaler.json"]
    assert read_checkpoint_json(ckpt / "meta.json") == {"epoch": 1, "inputs": {}}
    other = _Net()
    load_weights(other, ckpt)
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), other.state_dict().values()))
    opt2 = torch.optim.AdamW(other.parameters(), lr=0.1)
    opt2.load_state_dict(read_optimizer(ckpt))
    assert torch.equal(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    tensors, meta = optimizer_tensors(opt)
    assert optimizer_state(tensors, meta)["param_groups"] == opt.state_dict()["param_groups"]
    was = rng_tensors()
    a = torch.rand(3)
    set_rng(read_rng(ckpt) | {"cpu": was["cpu"]})
    assert torch.equal(torch.rand(3), a)


def test_checkpoint_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist: not a complete TF checkpoint"):
        read_checkpoint_json(tmp_path / "meta.json", "TF")
    (tmp_path / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(DataError, match="is not a safetensors file"):
        load_weights(_Net(), tmp_path)
    with pytest.raises(DataError, match="model.safetensors does not exist"):
        load_weights(_Net(), tmp_path / "none")


def test_check_inputs_and_sha256(tmp_path: Path) -> None:
    f = tmp_path / "a.bin"
    f.write_bytes(b"abc")
    assert sha256(f) == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    meta = {"inputs": {"anchors": {"sha256": sha256(f)}}}
    check_inputs(tmp_path, meta, {"anchors": {"path": str(f), "sha256": sha256(f)}})
    with pytest.raises(DataError, match="trained with anchors sha256 ba7816bf8f01, but"):
        check_inputs(tmp_path, meta, {"anchors": {"path": str(f), "sha256": "0" * 64}})


@dataclasses.dataclass(frozen=True)
class _Section:
    a: int = 1
    box: tuple[float, ...] = (0.0, 1.0)


def test_section_parser() -> None:
    assert presets.section("s", _Section, {"box": [2, 3]}, "src") == _Section(box=(2, 3))
    assert presets.section("s", _Section, {}, "src", {"a": 5}) == _Section(a=5)
    with pytest.raises(ConfigError, match=r"src: unknown key s\.b \(known: a, box\)"):
        presets.section("s", _Section, {"b": 1}, "src")
    with pytest.raises(ConfigError, match="src: s must be a JSON object, got list"):
        presets.section("s", _Section, [], "src")


def test_state_dict_mismatch_names_the_first_keys_and_shapes(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    save_file({"lin.weight": torch.zeros(5, 3), "extra.bias": torch.zeros(4)}, str(tmp_path / "model.safetensors"))
    with pytest.raises(DataError) as err:
        load_weights(_Net(), tmp_path)
    message = str(err.value)
    assert "1 missing (first lin.bias (2,))" in message and "1 unexpected (first extra.bias (4,))" in message
    assert "1 of another shape (first lin.weight: (5, 3) in the file, (2, 3) in the model)" in message
    assert "\n" not in message


def test_weights_that_are_not_finite_are_refused(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    net = _Net()
    save_file({"lin.weight": torch.full((2, 3), float("nan")), "lin.bias": torch.zeros(2)},
              str(tmp_path / "model.safetensors"))
    before = [t.clone() for t in net.state_dict().values()]
    with pytest.raises(DataError, match=r"weight lin.weight holds NaN or infinite values \(100% of it\): the training "
                                        "diverged"):
        load_weights(net, tmp_path)
    assert all(torch.equal(a, b) for a, b in zip(before, net.state_dict().values()))  # the model is untouched


def test_checkpoint_format_must_be_fsbenchs(tmp_path: Path) -> None:
    from fsbench.models.training import check_format

    check_format(tmp_path, {"format": "fsbench-tf-checkpoint/1"}, "fsbench-tf-checkpoint/1", "TF", "x")
    for meta, other in [({"format": "mmdet3d"}, "not an fsbench"), ({}, "not an fsbench"), ([1], "not an fsbench"),
                        ({"format": "fsbench-foresight-checkpoint/1"}, "a ForeSight")]:
        with pytest.raises(ConfigError, match=f": {other} checkpoint, not of TF"):
            check_format(tmp_path, meta, "fsbench-tf-checkpoint/1", "TF", "fsbench train --model tf")
