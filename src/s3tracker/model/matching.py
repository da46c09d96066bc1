"""The random-walk transition matrix and positions read from it."""

from __future__ import annotations

import math

import torch


def affinity_logits(f0: torch.Tensor, f1: torch.Tensor) -> torch.Tensor:
    """f0 (B, C, N0) or (B, N0, C) as rows, f1 (B, C, H, W) -> logits (B, N0, H*W) = f0 f1^T / sqrt(C)."""
    c = f1.shape[1]
    if f0.dim() == 4:
        f0 = f0.flatten(2).transpose(1, 2)
    return torch.bmm(f0, f1.flatten(2)) / math.sqrt(c)


def transition(f0: torch.Tensor, f1: torch.Tensor) -> torch.Tensor:
    """A(0 -> 1) = softmax_rows(F0 F1^T / sqrt(d)): f0, f1 (B, C, H, W) -> (B, H*W, H*W).
    Row i is the probability that location i of frame 0 moves to each location of frame 1."""
    return affinity_logits(f0, f1).softmax(dim=-1)


def node_grid(h: int, w: int, device=None) -> torch.Tensor:
    """(H*W, 2) float: the (x, y) feature-grid coordinates of every node, row-major."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32),
                            torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
    return torch.stack([xs.flatten(), ys.flatten()], dim=1)


def windowed_soft_argmax(logits: torch.Tensor, h: int, w: int, radius: int) -> torch.Tensor:
    """logits (B, N, H*W) -> expected (x, y) (B, N, 2) in feature-grid units, under the
    softmax restricted to a (2 radius + 1)^2 window around each row's argmax."""
    grid = node_grid(h, w, logits.device)                              # (HW, 2)
    best = grid[logits.argmax(dim=-1)]                                 # (B, N, 2)
    near = ((grid[None, None] - best[:, :, None]).abs() <= radius).all(dim=-1)   # (B, N, HW)
    probs = logits.masked_fill(~near, float("-inf")).softmax(dim=-1)
    return probs @ grid
