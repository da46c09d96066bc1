"""S3Net: encoder + positions + pair transformer; its output pair defines the random walk."""

from __future__ import annotations

import torch
from torch import nn

from s3tracker.model.config import ModelConfig
from s3tracker.model.encoder import Encoder
from s3tracker.model.position import sine_position
from s3tracker.model.transformer import PairTransformer


class S3Net(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.encoder = Encoder(config.channels, config.dim, config.stride)
        self.transformer = PairTransformer(config.dim, config.blocks, config.windows, config.ffn_expansion)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) float in [0, 1] -> (B, d, H/stride, W/stride) CNN features + positions.
        This is the once-per-frame part of tracking."""
        f = self.encoder(images)
        return f + sine_position(f.shape[1], f.shape[2], f.shape[3], f.device, f.dtype)

    def pair(self, e0: torch.Tensor, e1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encoded frames (B, d, h, w) each -> transformed features of the pair, same shapes."""
        return self.transformer(e0, e1)

    def forward(self, img0: torch.Tensor, img1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.pair(self.encode(img0), self.encode(img1))
