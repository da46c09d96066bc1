"""Visibility classifier: is a tracked point still visible in the current frame?

Per point it compares a reference patch (the point's appearance at its query frame, where
it was asked for, as `S3Tracker` uses it) with the current patch around its tracked
position; both are (3, P, P) floats in [0, 1] sampled by `extract_patches` from frames at
the config's working size `image_size` (or from a larger frame with `scale` = that frame's
width / image_size width, so a patch always spans the same part of the scene). The point sits at pixel (P // 2, P // 2) of a
patch. Output: one logit per point, > 0 = visible.

Network: the pair is stacked with its absolute difference (9 channels) and passed through
a stride-1 stem and three strided residual stages (batch norm) down to a (C, P/8, P/8)
map, which is flattened (keeping where in the patch things are: the centre is what
counts) into a two-layer head. About 10 MFLOP-MACs per point.
"""

from __future__ import annotations

import copy
import os
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from s3tracker.errors import InputError
from s3tracker.model.checkpoint import load_state_checked, read_checkpoint
from s3tracker.model.config import check_parameter_count, checked_config
from s3tracker.model.encoder import ResidualBlock

KIND = "visibility"


@dataclass(frozen=True)
class VisibilityConfig:
    """patch_size: P, px (a multiple of 8); channels: stem width, then the widths of the
    three stride-2 stages; hidden: head width; image_size: (H, W) of the frames patches are
    sampled from at scale 1 (the tracker's working size)."""

    name: str = "visibility"
    patch_size: int = 32
    channels: tuple[int, int, int, int] = (16, 32, 64, 96)
    hidden: int = 128
    image_size: tuple[int, int] = (256, 320)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "VisibilityConfig":
        """Parse a checkpoint's config with the checks of `ModelConfig.from_dict` (types,
        ranges, parameter count: `s3tracker.model.config.checked_config`); `InputError` otherwise."""
        what = "visibility checkpoint config"
        d = checked_config(cls, d, {"patch_size": (8, 1024), "hidden": (1, 65536)},
                           {"channels": (4, 1, 4096), "image_size": (2, 8, 16384)}, what)
        cfg = cls(**d)
        if cfg.patch_size % 8:
            raise InputError(f"{what} is not a valid model (patch_size must be a multiple of 8): {str(d)[:200]}")
        check_parameter_count(cfg.approx_parameters(), what)
        return cfg

    def approx_parameters(self) -> int:
        """The classifier's parameter count, less the norms' (convolutions and the head)."""
        c0, c1, c2, c3 = self.channels
        stages = sum(9 * a * b + 9 * b * b + a * b for a, b in ((c0, c1), (c1, c2), (c2, c3)))
        return 81 * c0 + stages + c3 * (self.patch_size // 8) ** 2 * self.hidden + 2 * self.hidden + 1


def pixel_grid_sample(frames: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """frames (B, C, H, W); pix (B, ..., 2) x/y pixel coordinates (pixel centres at integers)
    -> (B, C, ...) bilinear samples, zeros outside the frame."""
    h, w = frames.shape[-2:]
    b = pix.shape[0]
    flat = pix.reshape(b, 1, -1, 2)
    norm = torch.stack([(2 * flat[..., 0] + 1) / w - 1, (2 * flat[..., 1] + 1) / h - 1], dim=-1)
    out = F.grid_sample(frames, norm.to(frames.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.reshape(b, frames.shape[1], *pix.shape[1:-1])


def patch_offsets(size: int, scale: float = 1.0, device: torch.device | str | None = None) -> torch.Tensor:
    """(P, P, 2) x/y offsets, px, of a patch's samples from its point: (i - P // 2) * scale."""
    r = (torch.arange(size, dtype=torch.float32, device=device) - size // 2) * scale
    yy, xx = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([xx, yy], dim=-1)


def extract_patches(frame: torch.Tensor, xy: torch.Tensor, size: int, scale: float = 1.0) -> torch.Tensor:
    """Patches around points of one frame.

    frame: (1, 3, H, W) or (3, H, W) float in [0, 1]; xy: (N, 2) x/y pixels (pixel centres at
    integers); size: P; scale: frame pixels between patch samples.
    -> (N, 3, P, P), bilinear, zeros (black) outside the frame; xy is at pixel (P//2, P//2).
    """
    if frame.dim() == 3:
        frame = frame[None]
    if frame.dim() != 4 or frame.shape[0] != 1:
        raise ValueError(f"expected a frame (1, 3, H, W) or (3, H, W), got {tuple(frame.shape)}")
    xy = torch.as_tensor(xy, dtype=torch.float32, device=frame.device).reshape(-1, 2)
    n = xy.shape[0]
    if n == 0:
        return frame.new_zeros((0, 3, size, size), dtype=torch.float32)
    pix = xy[:, None, None, :] + patch_offsets(size, scale, frame.device)         # (N, P, P, 2)
    out = pixel_grid_sample(frame.float(), pix.reshape(1, n * size, size, 2))     # (1, 3, N*P, P)
    return out.reshape(3, n, size, size).permute(1, 0, 2, 3).contiguous()


class VisibilityNet(nn.Module):
    """forward(ref (B, 3, P, P), cur (B, 3, P, P) in [0, 1]) -> (B,) visibility logits."""

    def __init__(self, config: VisibilityConfig | None = None):
        super().__init__()
        self.config = config = config or VisibilityConfig()
        self.patch_size = config.patch_size
        c0, c1, c2, c3 = config.channels
        self.stem = nn.Sequential(nn.Conv2d(9, c0, 3, 1, 1, bias=False), nn.BatchNorm2d(c0), nn.ReLU(inplace=True))
        self.stages = nn.Sequential(*(ResidualBlock(a, b, 2, norm=nn.BatchNorm2d)
                                      for a, b in ((c0, c1), (c1, c2), (c2, c3))))
        side = config.patch_size // 8
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(c3 * side * side, config.hidden), nn.ReLU(inplace=True),
                                  nn.Linear(config.hidden, 1))

    def forward(self, ref: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
        p = self.patch_size
        if ref.shape != cur.shape or ref.dim() != 4 or ref.shape[1:] != (3, p, p):
            raise ValueError(f"expected ref and cur of shape (B, 3, {p}, {p}), got {tuple(ref.shape)} and {tuple(cur.shape)}")
        x = torch.cat([ref - 0.5, cur - 0.5, (cur - ref).abs()], dim=1)
        return self.head(self.stages(self.stem(x))).squeeze(1)

    @torch.no_grad()
    def for_inference(self) -> "VisibilityNet":
        """A copy for tracking: every batch norm (at its running statistics) folded into the
        convolution before it, the weights channels_last; outputs within about 1e-6 of the
        network's in eval mode, about 1.2x faster on a CPU. Not for training."""
        net = copy.deepcopy(self).eval()
        net.stem[0], net.stem[1] = _folded(net.stem[0], net.stem[1]), nn.Identity()
        for block in net.stages:
            block.conv1, block.norm1 = _folded(block.conv1, block.norm1), nn.Identity()
            block.conv2, block.norm2 = _folded(block.conv2, block.norm2), nn.Identity()
            if isinstance(block.skip, nn.Sequential):
                block.skip[0], block.skip[1] = _folded(block.skip[0], block.skip[1]), nn.Identity()
        return net.to(memory_format=torch.channels_last)

    @torch.no_grad()
    def probability(self, ref: torch.Tensor, cur: torch.Tensor, chunk: int = 256) -> torch.Tensor:
        """(B,) probability of being visible, evaluated in chunks of `chunk` pairs."""
        if len(ref) == 0:
            return torch.zeros(0, device=ref.device)
        return torch.cat([torch.sigmoid(self(r, c)) for r, c in zip(ref.split(chunk), cur.split(chunk))])


def _folded(conv: nn.Conv2d, norm: nn.BatchNorm2d) -> nn.Conv2d:
    """conv followed by norm (eval mode) as one convolution with a bias."""
    gain = norm.weight / torch.sqrt(norm.running_var + norm.eps)
    out = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                    conv.dilation, conv.groups, bias=True).to(conv.weight.device)
    out.weight.copy_(conv.weight * gain[:, None, None, None])
    bias = conv.bias if conv.bias is not None else torch.zeros_like(norm.running_mean)
    out.bias.copy_((bias - norm.running_mean) * gain + norm.bias)
    return out


def load_visibility(path: str | os.PathLike, device: str | torch.device = "cpu") -> VisibilityNet:
    """Build the classifier a checkpoint describes and load its weights (eval mode).
    `InputError` for a missing, corrupt or foreign checkpoint (e.g. an s3net one)."""
    config, state, _, _ = read_checkpoint(path, kind=KIND, config_type=VisibilityConfig)
    net = VisibilityNet(config)
    load_state_checked(net, state, str(path))
    return net.to(device).eval()
