"""The random-walk transition matrix and positions read from it: dense (every node's row,
`windowed_soft_argmax`) and sparse (only the rows around given points, `flow_at`)."""

from __future__ import annotations

import math

import numpy as np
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


def corner_nodes(gxy: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Points gxy (n, 2) in feature-grid coordinates of an h x w grid -> the 4 nodes around
    each, (4, n) int64 row-major indices (corners (0, 0), (1, 0), (0, 1), (1, 1)), and their
    bilinear weights (4, n); points are clipped to the grid first."""
    gx, gy = np.clip(gxy[:, 0], 0, w - 1), np.clip(gxy[:, 1], 0, h - 1)
    x0 = np.minimum(np.floor(gx), w - 2).astype(np.int64)
    y0 = np.minimum(np.floor(gy), h - 2).astype(np.int64)
    fx, fy = gx - x0, gy - y0
    nodes = np.stack([(y0 + dy) * w + (x0 + dx) for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1))])
    weights = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
    return nodes, weights


def flow_at(g0: torch.Tensor, g1: torch.Tensor, xy: np.ndarray, width: int, height: int,
            logit_scale: float, radius: int) -> np.ndarray:
    """The sparse read-out: displacement (n, 2) float32 pixels of points xy (n, 2) (pixels of
    a width x height frame) from the pair features g0 -> g1 (1, d, h, w). The random-walk flow
    of the four nodes around each point (`windowed_soft_argmax` of their rows, logits times
    `logit_scale`, in a window of `radius` nodes around the argmax), bilinearly interpolated,
    so only 4n rows of the transition matrix are computed. The trained rows are nearly
    one-hot, so at scale 1 the read-out keeps 9% of sub-node motion; radius 1 and scale 0.25
    keep 55% (the validation sweep in docs/diagnosis.md)."""
    _, d, h, w = g0.shape
    gx = (xy[:, 0] + 0.5) * w / width - 0.5                          # feature-grid coordinates
    gy = (xy[:, 1] + 0.5) * h / height - 0.5
    corners, weights = corner_nodes(np.stack([gx, gy], 1), h, w)      # (4, n), (4, n)
    nodes = corners.ravel()                                           # (4n,)
    rows = g0.flatten(2)[0, :, torch.from_numpy(nodes).to(g0.device)].T                 # (4n, d)
    target = windowed_soft_argmax(affinity_logits(rows[None], g1) * logit_scale, h, w, radius)[0]   # (4n, 2)
    node_xy = torch.from_numpy(np.stack([nodes % w, nodes // w], 1)).to(target)
    flow = (target - node_xy).float().cpu().numpy().reshape(4, -1, 2)                   # grid units
    disp = (flow * weights[:, :, None]).sum(0)
    return (disp * np.array([width / w, height / h])).astype(np.float32)
