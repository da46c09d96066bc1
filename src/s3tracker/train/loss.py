"""Cycle-consistency (contrastive random walk) loss and edge-aware smoothness."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from s3tracker.model.matching import affinity_logits, node_grid, windowed_soft_argmax


def cycle_loss(f_t: torch.Tensor, f_k: torch.Tensor, f_k2: torch.Tensor, b_t: torch.Tensor,
               target: torch.Tensor, valid: torch.Tensor, with_accuracy: bool = True
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Palindrome walk T_f(I_t) -> T_f(I_t+k) -> T_b(I_t).

    f_t, f_k: transformed features of the forward pair; f_k2, b_t: of the pair
    (T_f(I_t+k), T_b(I_t)); all (B, d, h, w). target (B, h*w) long, valid (B, h*w) bool from
    `warp_labels`. Returns (mean cross-entropy over valid nodes, cycle accuracy: share of
    valid nodes whose cycle argmax is the target; NaN unless `with_accuracy`).

    Only the target column of each cycle row is needed for the loss:
    cycle[i, target_i] = sum_j A_fwd[i, j] A_bwd[j, target_i], an O((hw)^2) gather rather
    than the O((hw)^3) full product, which is formed (without gradient) only for accuracy.
    """
    a_fwd = affinity_logits(f_t, f_k).softmax(dim=-1)           # (B, HW, HW)
    a_bwd = affinity_logits(f_k2, b_t).softmax(dim=-1)
    n_nodes = a_fwd.shape[1]
    cols = a_bwd.gather(2, target[:, None, :].expand(-1, n_nodes, -1))     # [b, j, i] = A_bwd[j, target_i]
    p_home = (a_fwd * cols.transpose(1, 2)).sum(dim=-1)                    # (B, HW)
    nll = -torch.log(p_home.float().clamp_min(1e-20))
    n = valid.sum().clamp_min(1)
    loss = (nll * valid).sum() / n
    acc = torch.tensor(float("nan"))
    if with_accuracy:
        with torch.no_grad():
            cycle = torch.bmm(a_fwd, a_bwd)
            acc = ((cycle.argmax(dim=-1) == target) & valid).sum().float() / n
    return loss, acc


def soft_flow(f0: torch.Tensor, f1: torch.Tensor, radius: int = 3) -> torch.Tensor:
    """Flow read from the affinity: (B, d, h, w) pair -> (B, 2, h, w) in feature-grid units."""
    b, _, h, w = f0.shape
    target = windowed_soft_argmax(affinity_logits(f0, f1), h, w, radius)    # (B, HW, 2)
    flow = target - node_grid(h, w, f0.device)[None]
    return flow.transpose(1, 2).reshape(b, 2, h, w)


def smoothness_loss(flow: torch.Tensor, image: torch.Tensor, edge_weight: float = 10.0) -> torch.Tensor:
    """Edge-aware second-order smoothness: flow (B, 2, h, w), image (B, 3, H, W) in [0, 1]
    (resized to h x w): mean |d2 flow| * exp(-edge_weight * |d image|) along x and y."""
    img = F.interpolate(image, size=flow.shape[-2:], mode="area")
    d2x = (flow[..., :, 2:] - 2 * flow[..., :, 1:-1] + flow[..., :, :-2]).abs()
    d2y = (flow[..., 2:, :] - 2 * flow[..., 1:-1, :] + flow[..., :-2, :]).abs()
    wx = torch.exp(-edge_weight * (img[..., :, 2:] - img[..., :, :-2]).abs().mean(1, keepdim=True))
    wy = torch.exp(-edge_weight * (img[..., 2:, :] - img[..., :-2, :]).abs().mean(1, keepdim=True))
    return (d2x * wx).mean() + (d2y * wy).mean()
