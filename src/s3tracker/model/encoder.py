"""ResNet-style CNN encoder with instance norm (GMFlow's design, trained from scratch)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

# ImageNet statistics are a reasonable fixed normalisation for RGB video.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def instance_norm(channels: int) -> nn.GroupNorm:
    """Instance norm without affine parameters (each sample's channel normalised over its
    pixels), computed as a group norm with one group per channel: the same values (within
    1e-6) and state (none), 4-5x faster on a CPU than torch's InstanceNorm2d."""
    return nn.GroupNorm(channels, channels, affine=False)


class ResidualBlock(nn.Module):
    """Two 3x3 convs, each followed by `norm` (instance norm here, batch norm in the
    visibility classifier), with a 1x1 projection shortcut where the shape changes."""

    def __init__(self, cin: int, cout: int, stride: int, norm: Callable[[int], nn.Module] = instance_norm):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = norm(cout)
        self.relu = nn.ReLU(inplace=True)
        self.skip = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), norm(cout))
                     if stride != 1 or cin != cout else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return self.relu(y + self.skip(x))


class Encoder(nn.Module):
    """Image (B, 3, H, W) float in [0, 1] -> features (B, dim, H/stride, W/stride).

    7x7 stride-2 stem, then three stages of two residual blocks each (widths `channels`),
    the second stage at stride 2 and the third at stride 2 only when stride == 8, then a
    1x1 projection to `dim` channels.
    """

    def __init__(self, channels: tuple[int, int, int], dim: int, stride: int):
        super().__init__()
        c1, c2, c3 = channels
        self.stem = nn.Sequential(nn.Conv2d(3, c1, 7, 2, 3, bias=False), instance_norm(c1), nn.ReLU(inplace=True))
        self.stage1 = nn.Sequential(ResidualBlock(c1, c1, 1), ResidualBlock(c1, c1, 1))
        self.stage2 = nn.Sequential(ResidualBlock(c1, c2, 2), ResidualBlock(c2, c2, 1))
        self.stage3 = nn.Sequential(ResidualBlock(c2, c3, 2 if stride == 8 else 1), ResidualBlock(c3, c3, 1))
        self.proj = nn.Conv2d(c3, dim, 1)
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = (image - self.mean) / self.std
        x = self.stage3(self.stage2(self.stage1(self.stem(x))))
        return self.proj(x)
