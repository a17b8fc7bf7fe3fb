"""The image backbone and neck of the image scene encoder: a ResNet (He et al., 2016) with
torchvision's module names, and a stride-16 neck fusing C4 and C5 (StreamPETR's ``CPFPN``).

The ResNet is defined here rather than imported from torchvision because torchvision's wheels on
PyPI are built against CUDA torch and fail to import beside the CPU torch wheel fsbench installs;
the parameter names (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer3.0.downsample.0``, ...) and
shapes are torchvision's (``torchvision.models.resnet18/34/50``, without ``fc``), so a torchvision
state dict or the ``img_backbone.`` part of a StreamPETR checkpoint loads as it is
(:mod:`fsbench.models.foresight.weights`). Randomly initialised as torchvision initialises
(Kaiming-normal convolutions, unit BatchNorm); nothing is downloaded.

Shapes: B images, 3 channels, H x W pixels; C4 at stride 16, C5 at stride 32; D the neck width.
"""

from __future__ import annotations

from typing import Final

from torch import Tensor, nn
from torch.nn import functional as F

BACKBONES: Final[dict[str, tuple[str, tuple[int, int, int, int]]]] = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
}
"""Block type and blocks per stage of each supported ResNet (torchvision's)."""


class BasicBlock(nn.Module):
    """Two 3 x 3 convolutions and an identity (or 1 x 1 projection) shortcut; torchvision's names."""

    expansion = 1

    def __init__(self, in_ch: int, ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(ch)
        self.conv2 = nn.Conv2d(ch, ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_ch, ch, stride)

    def forward(self, x: Tensor) -> Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


class Bottleneck(nn.Module):
    """1 x 1 -> 3 x 3 (stride here, torchvision's "ResNet v1.5") -> 1 x 1 (x4 channels)."""

    expansion = 4

    def __init__(self, in_ch: int, ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, ch, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(ch)
        self.conv2 = nn.Conv2d(ch, ch, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(ch)
        self.conv3 = nn.Conv2d(ch, ch * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(ch * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_ch, ch * 4, stride)

    def forward(self, x: Tensor) -> Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


def _shortcut(in_ch: int, out_ch: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and in_ch == out_ch:
        return None
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))


class ResNet(nn.Module):
    """ResNet trunk returning C4 (B, c4, H/16, W/16) and C5 (B, c5, H/32, W/32) of images
    (B, 3, H, W) (sizes rounded up at each stride-2 layer, as the convolutions do).

    ``norm_eval`` keeps every BatchNorm in eval mode during training (frozen statistics, as
    StreamPETR's backbone with pretrained weights); ``frozen_stages`` k >= 0 also freezes the stem
    and the first k stages' parameters (mmdet's ``frozen_stages``; -1 none).
    """

    def __init__(self, name: str, *, norm_eval: bool = False, frozen_stages: int = -1) -> None:
        super().__init__()
        if name not in BACKBONES:
            raise ValueError(f"unknown backbone {name!r}; one of {', '.join(BACKBONES)}")
        kind, blocks = BACKBONES[name]
        block: type[BasicBlock] | type[Bottleneck] = BasicBlock if kind == "basic" else Bottleneck
        self.name, self.norm_eval, self.frozen_stages = name, norm_eval, frozen_stages
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_ch = 64
        for i, (n, ch) in enumerate(zip(blocks, (64, 128, 256, 512))):
            layers = []
            for j in range(n):
                layers.append(block(in_ch, ch, 2 if (j == 0 and i > 0) else 1))
                in_ch = ch * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*layers))
        self.channels = (256 * block.expansion, 512 * block.expansion)  # C4, C5
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        self._freeze()

    def _freeze(self) -> None:
        if self.frozen_stages < 0:
            return
        parts: list[nn.Module] = [self.conv1, self.bn1]
        parts += [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]
        for part in parts:
            part.eval()
            for p in part.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> ResNet:
        super().train(mode)
        self._freeze()
        if mode and self.norm_eval:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Images (B, 3, H, W) normalised -> (C4 (B, c4, H/16, W/16), C5 (B, c5, H/32, W/32))."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c4 = self.layer3(self.layer2(self.layer1(x)))
        return c4, self.layer4(c4)


class StrideNeck(nn.Module):
    """P4 = Conv3x3(Lat4(C4) + Up(Lat5(C5))) (B, D, H/16, W/16): the stride-16 output of an FPN
    top-down pass over C4 and C5 (StreamPETR's ``CPFPN`` with two inputs, its first output);
    Lat are 1 x 1 convolutions to D channels, Up nearest up-sampling to C4's size."""

    def __init__(self, in_channels: tuple[int, int], width: int) -> None:
        super().__init__()
        self.lateral4 = nn.Conv2d(in_channels[0], width, 1)
        self.lateral5 = nn.Conv2d(in_channels[1], width, 1)
        self.output = nn.Conv2d(width, width, 3, padding=1)
        for conv in (self.lateral4, self.lateral5, self.output):
            nn.init.xavier_uniform_(conv.weight)
            nn.init.zeros_(conv.bias)

    def forward(self, c4: Tensor, c5: Tensor) -> Tensor:
        """C4 (B, c4, h, w), C5 (B, c5, h', w') -> P4 (B, D, h, w)."""
        top = F.interpolate(self.lateral5(c5), size=c4.shape[-2:], mode="nearest")
        return self.output(self.lateral4(c4) + top)


def feature_size(height_px: int, width_px: int) -> tuple[int, int]:
    """(h, w) of the stride-16 map of an H x W image: four stride-2 layers, each ceil(n / 2)
    for the padded 3 x 3 / 7 x 7 / 1 x 1 convolutions and pooling of the ResNet."""
    h, w = height_px, width_px
    for _ in range(4):
        h, w = (h + 1) // 2, (w + 1) // 2
    return h, w


def count_parameters(module: nn.Module) -> int:
    """Number of parameters (trainable or not) of ``module``."""
    return sum(p.numel() for p in module.parameters())


__all__ = ["BACKBONES", "ResNet", "StrideNeck", "count_parameters", "feature_size"]
