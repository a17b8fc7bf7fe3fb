"""The ResNet trunk and the stride-16 neck: torchvision's parameter names, shapes and counts, the
same outputs as torchvision's own ResNet where its Python sources are installed, freezing."""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest
import torch

from fsbench.models.foresight.backbone import ResNet, StrideNeck, count_parameters, feature_size
from fsbench.models.foresight.weights import load_weights

# torchvision.models.resnetXX(weights=None) less its classifier fc (512 x 1000 + 1000 for the
# basic-block nets, 2048 x 1000 + 1000 for ResNet-50), from torchvision's model table
TORCHVISION_PARAMS = {"resnet18": 11_689_512 - 513_000, "resnet34": 21_797_672 - 513_000,
                      "resnet50": 25_557_032 - 2_049_000}


@pytest.mark.parametrize("name", sorted(TORCHVISION_PARAMS))
def test_parameter_count_is_torchvisions(name: str) -> None:
    assert count_parameters(ResNet(name)) == TORCHVISION_PARAMS[name]


@pytest.mark.parametrize(("name", "c4", "c5"), [("resnet18", 256, 512), ("resnet50", 1024, 2048)])
def test_shapes_at_odd_sizes(name: str, c4: int, c5: int) -> None:
    net, neck = ResNet(name).eval(), StrideNeck((c4, c5), 48)
    assert net.channels == (c4, c5)
    x = torch.zeros(2, 3, 198, 352)
    with torch.no_grad():
        f4, f5 = net(x)
        p4 = neck(f4, f5)
    assert f4.shape == (2, c4, 13, 22) and f5.shape == (2, c5, 7, 11) and p4.shape == (2, 48, 13, 22)
    assert feature_size(198, 352) == (13, 22) and feature_size(256, 704) == (16, 44)


def _torchvision_resnet() -> types.ModuleType:
    """torchvision.models.resnet imported without torchvision's compiled extension (its PyPI wheel
    is built for CUDA torch and fails to import beside the CPU wheel; the model code is Python)."""
    if importlib.util.find_spec("torchvision") is None:
        pytest.skip("torchvision is not installed")
    root = Path(importlib.util.find_spec("torchvision").origin).parent
    saved = {k: v for k, v in sys.modules.items() if k == "torchvision" or k.startswith("torchvision.")}
    for k in saved:
        del sys.modules[k]
    pkg = types.ModuleType("torchvision")
    pkg.__path__ = [str(root)]
    sys.modules["torchvision"] = pkg
    try:
        from torchvision.models import resnet
    except Exception as exc:  # noqa: BLE001 -- any import failure means no oracle here
        pytest.skip(f"torchvision's resnet does not import: {exc}")
    finally:
        for k in [k for k in sys.modules if k == "torchvision" or k.startswith("torchvision.")]:
            del sys.modules[k]
        sys.modules.update(saved)
    return resnet


@pytest.mark.parametrize("name", ["resnet18", "resnet50"])
def test_same_names_and_outputs_as_torchvision(name: str, tmp_path: Path) -> None:
    resnet = _torchvision_resnet()
    torch.manual_seed(0)
    ref = getattr(resnet, name)(weights=None).eval()
    ours = ResNet(name).eval()
    state = {k: v for k, v in ref.state_dict().items() if not k.startswith("fc.")}
    assert list(state) == list(ours.state_dict())
    ours.load_state_dict(state, strict=True)
    x = torch.randn(1, 3, 96, 160)
    with torch.no_grad():
        h = ref.maxpool(ref.relu(ref.bn1(ref.conv1(x))))
        c4 = ref.layer3(ref.layer2(ref.layer1(h)))
        c5 = ref.layer4(c4)
        o4, o5 = ours(x)
    assert torch.equal(o4, c4) and torch.equal(o5, c5)
    # torchvision's whole state dict, classifier included, as torch.save writes it
    torch.save(ref.state_dict(), tmp_path / "tv.pth")
    torch.manual_seed(1)
    again = ResNet(name)
    load_weights(again, tmp_path / "tv.pth")
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), ours.state_dict().values()))


def test_frozen_stages_and_norm_eval() -> None:
    net = ResNet("resnet18", norm_eval=True, frozen_stages=1).train()
    assert not net.conv1.weight.requires_grad and not net.layer1[0].conv1.weight.requires_grad
    assert net.layer2[0].conv1.weight.requires_grad
    assert all(not m.training for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert net.layer2.training
    free = ResNet("resnet18").train()
    assert all(m.training for m in free.modules() if isinstance(m, torch.nn.BatchNorm2d))
