"""The training objective as one module (so DDP wraps a single forward)."""

from __future__ import annotations

import torch
from torch import nn

from s3tracker.model.network import S3Net
from s3tracker.train.loss import cycle_loss, smoothness_loss, soft_flow


class CycleObjective(nn.Module):
    """Three views -> loss terms. vf_t = T_f(I_t), vf_k = T_f(I_t+k), vb_t = T_b(I_t), each
    (B, 3, H, W) in [0, 1]; target, valid (B, h*w) from `warp_labels`."""

    def __init__(self, net: S3Net):
        super().__init__()
        self.net = net

    def forward(self, vf_t, vf_k, vb_t, target, valid, smooth_weight: float, with_accuracy: bool = True):
        b = vf_t.shape[0]
        e = self.net.encode(torch.cat([vf_t, vf_k, vb_t], dim=0))
        e_ft, e_fk, e_bt = e[:b], e[b:2 * b], e[2 * b:]
        f_t, f_k = self.net.pair(e_ft, e_fk)
        f_k2, b_t = self.net.pair(e_fk, e_bt)
        loss_cycle, acc = cycle_loss(f_t, f_k, f_k2, b_t, target, valid, with_accuracy)
        flow = soft_flow(f_t, f_k)
        loss_smooth = smoothness_loss(flow, vf_t)
        loss = loss_cycle + smooth_weight * loss_smooth
        return loss, {"loss_cycle": loss_cycle.detach(), "loss_smooth": loss_smooth.detach(),
                      "cycle_acc": acc.detach()}, flow.detach()
