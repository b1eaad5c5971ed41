"""A UNet decoder (Ronneberger et al., 2015) over the ResNet18 encoder's feature maps, up to the
input's full resolution: each stage doubles the resolution, concatenates the encoder map of that
size and applies two 3x3 conv-BN-ReLU layers (one, narrower, at the stem's half resolution, the costly size on a
CPU). The last doubling is the output head (OutputUpsampling):

- PIXEL_SHUFFLE, the shipped models': a sub-pixel convolution (a 3x3 conv to 4 x out channels,
  then PixelShuffle(2), Shi et al., 2016). Each pixel of a 2x2 block has weights of its own, and
  the trained heatmaps carry that 2x2 pattern: on the flat top of a goal peak, where neighbours
  differ by 0.005-0.01, the pattern (its four positions 0.035 apart) decides where the argmax lands;
- BILINEAR: the half-resolution features upsampled bilinearly, then one 3x3 conv to the output.
  Every output pixel comes from the same weights, so a flat input gives a flat output. An M2d
  trained with it localised its goal better open loop and drove no better (README, "What else
  was measured"), so it is an option (`heatviz train --output-upsampling bilinear`).

A full conv stage over the input raster at full resolution costs more than the whole encoder on
a CPU (measured: 1 s per batch of 32 at width 16) and is left out; the BILINEAR head has one
conv at full resolution, from w/2 channels to the output's."""

from __future__ import annotations

import enum

import torch
import torch.nn.functional as F
from torch import nn

from planner_core.models.resnet import EncoderConfig


def _conv_bn_relu(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 3, 1, 1, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True))


class UpBlock(nn.Module):
    """Nearest 2x upsampling, concatenation with the skip, `convs` 3x3 conv-BN-ReLU layers."""

    def __init__(self, in_ch: int, skip_ch: int, out_ch: int, convs: int = 2) -> None:
        super().__init__()
        layers = [_conv_bn_relu(in_ch + skip_ch, out_ch)] + [_conv_bn_relu(out_ch, out_ch) for _ in range(convs - 1)]
        self.convs = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
        return self.convs(torch.cat([x, skip], dim=1))


class OutputUpsampling(enum.Enum):
    """How the decoder's head doubles the half-resolution features to the output (see above)."""

    BILINEAR = "bilinear"
    PIXEL_SHUFFLE = "pixel_shuffle"


def output_head(in_ch: int, out_ch: int, upsampling: OutputUpsampling) -> nn.Sequential:
    """(B, in_ch, H/2, W/2) -> (B, out_ch, H, W)."""
    if upsampling is OutputUpsampling.BILINEAR:
        return nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                             nn.Conv2d(in_ch, out_ch, 3, 1, 1))
    return nn.Sequential(nn.Conv2d(in_ch, 4 * out_ch, 3, 1, 1), nn.PixelShuffle(2))


class UNetDecoder(nn.Module):
    """[stem, layer1..layer4] features of an input (B, C, H, W) -> (B, out_channels, H, W)
    logits (no activation)."""

    def __init__(self, config: EncoderConfig, out_channels: int = 1,
                 upsampling: OutputUpsampling = OutputUpsampling.PIXEL_SHUFFLE) -> None:
        super().__init__()
        c0, c1, c2, c3, c4 = config.stage_channels
        w = config.width
        self.up3 = UpBlock(c4, c3, c3)  # H/32 -> H/16
        self.up2 = UpBlock(c3, c2, c2)  # -> H/8
        self.up1 = UpBlock(c2, c1, c1)  # -> H/4
        self.up0 = UpBlock(c1, c0, w // 2, convs=1)  # -> H/2, one narrow conv: this size dominates the cost
        self.head = output_head(w // 2, out_channels, upsampling)  # -> H

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        s, f1, f2, f3, f4 = features
        y = self.up3(f4, f3)  # (B, 4w, H/16, W/16)
        y = self.up2(y, f2)  # (B, 2w, H/8, W/8)
        y = self.up1(y, f1)  # (B, w, H/4, W/4)
        y = self.up0(y, s)  # (B, w/2, H/2, W/2)
        return self.head(y)  # (B, out, H, W)
