"""Pair transformer: self-attention, cross-attention to the other frame, feed-forward.

Both frames go through the same weights (stacked on the batch axis). Attention is global
(windows=1) or within windows x windows windows, shifted by half a window on odd blocks
(GMFlow's scheme, with masks so shifted windows do not mix wrapped-around regions).
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn


def _partition(x: torch.Tensor, windows: int) -> torch.Tensor:
    """(B, H, W, C) -> (B * windows^2, H/windows * W/windows, C): window-major, each window's
    tokens row-major. In the shape comments n = windows, h' = H/n, w' = W/n."""
    b, h, w, c = x.shape
    x = x.view(b, windows, h // windows, windows, w // windows, c)       # (B, n, h', n, w', C)
    x = x.permute(0, 1, 3, 2, 4, 5)                                      # (B, n, n, h', w', C)
    return x.reshape(b * windows * windows, -1, c)                       # (B*n*n, h'*w', C)


def _merge(x: torch.Tensor, windows: int, b: int, h: int, w: int) -> torch.Tensor:
    """Inverse of `_partition`: -> (B, H, W, C)."""
    c = x.shape[-1]
    x = x.view(b, windows, windows, h // windows, w // windows, c)       # (B, n, n, h', w', C)
    x = x.permute(0, 1, 3, 2, 4, 5)                                      # (B, n, h', n, w', C)
    return x.reshape(b, h, w, c)                                         # (B, H, W, C)


@functools.lru_cache(maxsize=16)
def _shift_mask(h: int, w: int, windows: int, device: torch.device, batch: int, dtype: torch.dtype) -> torch.Tensor:
    """(batch * windows^2, 1, L, L) additive mask of `dtype`: 0 where two tokens of a shifted
    window may attend, -inf elsewhere (the same attention as a boolean mask, and about twice
    as fast in torch's CPU attention kernel). Cached (a constant of the shapes), made outside
    inference mode so that a mask first built while tracking can serve training too."""
    with torch.inference_mode(False):
        allowed = _region_mask(h, w, windows, device).repeat(batch, 1, 1).unsqueeze(1)
        return torch.zeros(allowed.shape, dtype=dtype, device=device).masked_fill(~allowed, float("-inf"))


def _region_mask(h: int, w: int, windows: int, device: torch.device) -> torch.Tensor:
    """(windows^2, L, L) bool: the shifted-window regions that may attend to each other."""
    wh, ww = h // windows, w // windows
    sh, sw = wh // 2, ww // 2
    region = torch.zeros(1, h, w, 1, device=device)
    label = 0
    for hs in (slice(0, h - wh), slice(h - wh, h - sh), slice(h - sh, h)):
        for ws in (slice(0, w - ww), slice(w - ww, w - sw), slice(w - sw, w)):
            region[:, hs, ws, :] = label
            label += 1
    ids = _partition(region, windows).squeeze(-1)            # (windows^2, L), L = (H/windows) (W/windows)
    return ids[:, :, None] == ids[:, None, :]


class AttentionLayer(nn.Module):
    """x + norm(attention(x -> source)), optionally followed by a feed-forward on [x, message]."""

    def __init__(self, dim: int, ffn_expansion: int = 0):
        super().__init__()
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.merge = nn.Linear(dim, dim, bias=False)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = None
        if ffn_expansion:
            self.ffn = nn.Sequential(nn.Linear(2 * dim, 2 * dim * ffn_expansion, bias=False), nn.GELU(),
                                     nn.Linear(2 * dim * ffn_expansion, dim, bias=False))
            self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, source: torch.Tensor, hw: tuple[int, int], windows: int,
                shift: bool) -> torch.Tensor:
        """x, source: (B, H*W, C) -> (B, H*W, C)."""
        b, _, c = x.shape
        h, w = hw
        q, k, v = self.q(x), self.k(source), self.v(source)
        mask = None
        if windows > 1:
            sh, sw = (h // windows // 2, w // windows // 2) if shift else (0, 0)

            def split(t: torch.Tensor) -> torch.Tensor:
                t = t.view(b, h, w, c)                                   # (B, H, W, C)
                if shift:
                    t = torch.roll(t, shifts=(-sh, -sw), dims=(1, 2))
                return _partition(t, windows)                            # (B*n*n, h'*w', C)

            q, k, v = split(q), split(k), split(v)
            if shift:
                mask = _shift_mask(h, w, windows, x.device, b, q.dtype)
        msg = F.scaled_dot_product_attention(q.unsqueeze(1), k.unsqueeze(1), v.unsqueeze(1), attn_mask=mask)
        msg = msg.squeeze(1)                                             # (B*n*n, h'*w', C), or (B, H*W, C)
        if windows > 1:
            msg = _merge(msg, windows, b, h, w)                          # (B, H, W, C)
            if shift:
                msg = torch.roll(msg, shifts=(sh, sw), dims=(1, 2))
            msg = msg.reshape(b, h * w, c)                               # (B, H*W, C)
        msg = self.norm1(self.merge(msg))
        if self.ffn is not None:
            msg = self.norm2(self.ffn(torch.cat([x, msg], dim=-1)))
        return x + msg


class TransformerBlock(nn.Module):
    def __init__(self, dim: int, ffn_expansion: int):
        super().__init__()
        self.self_attn = AttentionLayer(dim)
        self.cross_attn = AttentionLayer(dim, ffn_expansion)

    def forward(self, x, source, hw, windows, shift):
        x = self.self_attn(x, x, hw, windows, shift)
        return self.cross_attn(x, source, hw, windows, shift)


class PairTransformer(nn.Module):
    """Features of two frames (B, C, H, W) each -> transformed features, same shapes."""

    def __init__(self, dim: int, blocks: int, windows: int, ffn_expansion: int):
        super().__init__()
        self.windows = windows
        self.blocks = nn.ModuleList(TransformerBlock(dim, ffn_expansion) for _ in range(blocks))

    def forward(self, f0: torch.Tensor, f1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, c, h, w = f0.shape
        windows = self.windows if (h % self.windows == 0 and w % self.windows == 0) else 1
        x = torch.cat([f0, f1], dim=0).flatten(2).transpose(1, 2)   # (2B, HW, C)
        for i, block in enumerate(self.blocks):
            source = torch.cat([x[b:], x[:b]], dim=0)
            x = block(x, source, (h, w), windows, shift=windows > 1 and i % 2 == 1)
        x = x.transpose(1, 2).reshape(2 * b, c, h, w)                # (2B, C, H, W)
        return x[:b], x[b:]
