"""ResNet18 (He et al., 2016) as a feature encoder, with a width multiplier.

Written here rather than imported from torchvision (which does not install beside this torch).
`width` is the stem's channel count; 64 is the paper's ResNet18 (11.2M parameters with a
3-channel input), smaller widths scale every stage by width / 64 and the parameter count by
about (width / 64)^2.

The encoder returns the feature maps a UNet decoder needs, finest first:
    stem   (B, w,  H/2,  W/2)   7x7 conv, stride 2
    layer1 (B, w,  H/4,  W/4)   after the 3x3 max pool
    layer2 (B, 2w, H/8,  W/8)
    layer3 (B, 4w, H/16, W/16)
    layer4 (B, 8w, H/32, W/32)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

BLOCKS_PER_STAGE = (2, 2, 2, 2)  # ResNet18


class ModelConfigError(ValueError):
    """A model configuration outside what the architecture supports."""


@dataclass(frozen=True)
class EncoderConfig:
    """in_channels: raster channels; width: stem channels (64 = the paper's ResNet18)."""

    in_channels: int
    width: int = 64

    def __post_init__(self) -> None:
        for name in ("in_channels", "width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ModelConfigError(f"encoder {name} must be a positive integer, got {value!r}")
        if self.width % 2:
            raise ModelConfigError(f"encoder width must be even, got {self.width}")

    @property
    def stage_channels(self) -> tuple[int, int, int, int, int]:
        """Channels of (stem, layer1, layer2, layer3, layer4)."""
        w = self.width
        return w, w, 2 * w, 4 * w, 8 * w

    @property
    def embedding_dim(self) -> int:
        return 8 * self.width


class Projection(nn.Sequential):
    """The shortcut of a block that changes the width or the resolution: a 1x1 convolution of
    stride `stride`, then batch norm. It subsamples its input and convolves at stride 1, which is
    the strided convolution exactly (same weights, same output), because oneDNN's strided 1x1
    backward-weights kernel, the one torch's CPU builds run on channels-last tensors, sizes its
    workspace by the input channels but fills it in blocks of 8 (AVX2) or 16 (AVX-512): with
    fewer input channels than that (width 4) it writes past the buffer, so training crashes,
    hangs or gets wrong gradients at its first step (uxlfoundation/oneDNN#6035)."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__(nn.Conv2d(in_ch, out_ch, 1, bias=False), nn.BatchNorm2d(out_ch))
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x[:, :, ::self.stride, ::self.stride])


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with batch norm and an identity (or 1x1 projection) shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.shortcut = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.shortcut = Projection(in_ch, out_ch, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + self.shortcut(x))


def _stage(in_ch: int, out_ch: int, blocks: int, stride: int) -> nn.Sequential:
    return nn.Sequential(BasicBlock(in_ch, out_ch, stride), *(BasicBlock(out_ch, out_ch, 1) for _ in range(blocks - 1)))


class ResNet18Encoder(nn.Module):
    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        c0, c1, c2, c3, c4 = config.stage_channels
        self.stem = nn.Sequential(
            nn.Conv2d(config.in_channels, c0, 7, 2, 3, bias=False), nn.BatchNorm2d(c0), nn.ReLU(inplace=True)
        )
        self.pool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = _stage(c0, c1, BLOCKS_PER_STAGE[0], 1)
        self.layer2 = _stage(c1, c2, BLOCKS_PER_STAGE[1], 2)
        self.layer3 = _stage(c2, c3, BLOCKS_PER_STAGE[2], 2)
        self.layer4 = _stage(c3, c4, BLOCKS_PER_STAGE[3], 2)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        for m in self.modules():  # zero-init the last BN of each residual branch: blocks start as identities
            if isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x (B, C, H, W) -> [stem, layer1, layer2, layer3, layer4] feature maps (see module doc)."""
        s = self.stem(x)  # (B, w, H/2, W/2)
        f1 = self.layer1(self.pool(s))  # (B, w, H/4, W/4)
        f2 = self.layer2(f1)  # (B, 2w, H/8, W/8)
        f3 = self.layer3(f2)  # (B, 4w, H/16, W/16)
        f4 = self.layer4(f3)  # (B, 8w, H/32, W/32)
        return [s, f1, f2, f3, f4]


def pooled_embedding(features: list[torch.Tensor]) -> torch.Tensor:
    """(B, 8w): the deepest feature map averaged over space, the scene embedding."""
    return features[-1].mean(dim=(2, 3))
