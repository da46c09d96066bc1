"""2-D sine positional encoding (DETR style)."""

from __future__ import annotations

import math

import torch


def sine_position(dim: int, height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(1, dim, height, width) encoding: the first dim/2 channels encode y, the rest x. Each
    half is concatenated, not interleaved: dim/4 sines, then the dim/4 cosines, of the
    coordinate (pixel centres normalised to [0, 2pi]) divided by 10000^(k / (dim/4)),
    k = 0..dim/4-1."""
    if dim % 4:
        raise ValueError("positional encoding needs dim divisible by 4")
    quarter = dim // 4
    freqs = 10000.0 ** (torch.arange(quarter, device=device, dtype=torch.float32) / quarter)
    ys = (torch.arange(height, device=device, dtype=torch.float32) + 0.5) / height * 2 * math.pi
    xs = (torch.arange(width, device=device, dtype=torch.float32) + 0.5) / width * 2 * math.pi
    py = ys[:, None] / freqs[None, :]                      # (H, dim/4)
    px = xs[:, None] / freqs[None, :]                      # (W, dim/4)
    enc_y = torch.cat([py.sin(), py.cos()], dim=1)          # (H, dim/2)
    enc_x = torch.cat([px.sin(), px.cos()], dim=1)          # (W, dim/2)
    pos = torch.cat([enc_y[:, None, :].expand(height, width, -1),
                     enc_x[None, :, :].expand(height, width, -1)], dim=2)
    return pos.permute(2, 0, 1).unsqueeze(0).to(dtype)
