"""Backbone weights from a local file: safetensors and weights_only state dicts load; every bad file
is refused in one line naming the first offending key, leaving the module untouched."""

from __future__ import annotations

import collections
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from fsbench.errors import DataError
from fsbench.models.foresight.backbone import ResNet
from fsbench.models.foresight.image_encoder import ImageEncoderConfig, ImageSceneEncoder
from fsbench.models.foresight.weights import load_weights, read_state_dict


def _net(seed: int) -> ResNet:
    torch.manual_seed(seed)
    return ResNet("resnet18")


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_safetensors_round_trip(tmp_path: Path) -> None:
    src, dst = _net(0), _net(1)
    assert not _same(src, dst)
    save_file(src.state_dict(), str(tmp_path / "w.safetensors"))
    load_weights(dst, tmp_path / "w.safetensors")
    assert _same(src, dst)


def test_torch_state_dict_with_prefix_classifier_and_wrapper(tmp_path: Path) -> None:
    src, dst = _net(0), _net(1)
    state = {f"img_backbone.{k}": v for k, v in src.state_dict().items() if not k.endswith("num_batches_tracked")}
    state["img_backbone.fc.weight"] = torch.zeros(1000, 512)  # a classification checkpoint's head: dropped
    state["pts_bbox_head.x"] = torch.zeros(1)  # another module's keys: not selected by the prefix
    torch.save({"state_dict": state, "meta": {"epoch": 24}}, tmp_path / "w.pth")
    load_weights(dst, tmp_path / "w.pth", prefix="img_backbone.")
    assert _same(src, dst)
    # through the encoder's config, a safetensors file without a .safetensors suffix
    save_file(src.state_dict(), str(tmp_path / "w.bin"))
    torch.manual_seed(2)
    enc = ImageSceneEncoder(ImageEncoderConfig(backbone="resnet18", width=16, backbone_weights=str(tmp_path / "w.bin")))
    assert _same(src, enc.backbone)


class Evil:
    def __reduce__(self):  # pragma: no cover - never called: weights_only refuses the class
        return (print, ("unpickled",))


@pytest.mark.parametrize(("case", "message"), [
    ("missing", "no such weights file"),
    ("pickle", "not a safetensors file nor a torch state dict readable with weights_only=True"),
    ("garbage", "not a readable safetensors file"),
    ("list", "expected a state dict"),
    ("drop", "key 'layer4.1.bn2.running_var' is missing"),
    ("extra", "unexpected key 'head.weight'"),
    ("shape", r"key 'conv1.weight' has shape \(64, 3, 3, 3\), the module's is \(64, 3, 7, 7\)"),
    ("nan", "key 'layer2.0.conv1.weight' has a non-finite value"),
    ("prefix", "no key starts with 'img_backbone.'"),
])
def test_refusals_name_the_first_bad_key(tmp_path: Path, case: str, message: str) -> None:
    src, dst = _net(0), _net(1)
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    state = collections.OrderedDict(src.state_dict())
    path = tmp_path / "w.pth"
    if case == "pickle":
        torch.save({"conv1.weight": Evil()}, path)
    elif case == "garbage":
        path = tmp_path / "w.safetensors"
        path.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all")
    elif case == "list":
        torch.save([torch.zeros(1)], path)
    elif case != "missing":
        if case == "drop":
            del state["layer4.1.bn2.running_var"]
        elif case == "extra":
            state["head.weight"] = torch.zeros(2)
        elif case == "shape":
            state["conv1.weight"] = torch.zeros(64, 3, 3, 3)
        elif case == "nan":
            state["layer2.0.conv1.weight"] = state["layer2.0.conv1.weight"].clone()
            state["layer2.0.conv1.weight"][0, 0, 0, 0] = float("inf")
        save_file(dict(state), str(path))
    with pytest.raises(DataError, match=message) as info:
        load_weights(dst, path, prefix="img_backbone." if case == "prefix" else "")
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    assert all(torch.equal(before[k], v) for k, v in dst.state_dict().items())


def test_read_state_dict_never_unpickles_code(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    torch.save({"x": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(DataError):
        read_state_dict(tmp_path / "evil.pt")
    assert "unpickled" not in capsys.readouterr().out
