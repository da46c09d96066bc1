"""Training the fine stage: a contrastive random walk restricted to local windows.

Three views of S x S samples, as for the coarse model, but close together: vf_t and vf_k
see frames t and t+k through the same random rotated, scaled crop T_f; vb_t sees frame t
through T_b, T_f moved by a few samples, a few per cent of scale and a few degrees. The
walk goes vf_t -> vf_k -> vb_t, each step a softmax over the (2 r + 1)^2 window of the
next view around the node's own position (Jabri et al.'s restricted walk). Node i of vf_t
must come home to tau_i, where its content lies in vb_t: known exactly from T_f and T_b
(label warping), at sub-sample precision, so the target is split bilinearly over the four
nodes around it. A second term trains the readout tracking uses: the soft-argmax of the
walk (the expected end position) must land on tau_i.

No labels: T_f and T_b are drawn by the trainer. The fine CNN has no positional encoding,
so the only way home is by content.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from s3tracker.model.fine import MARGIN, FineNet
from s3tracker.train.occlusions import add_highlights, instrument_layer
from s3tracker.train.views import photometric


def local_logits(f0: torch.Tensor, f1: torch.Tensor, radius: int,
                 box: tuple[int, int, int, int] | None = None) -> torch.Tensor:
    """f0, f1 (B, C, H, W) unit features -> (B, K, h, w) cosine similarities of the nodes of
    f0 in `box` (y0, y1, x0, x1; default all: h = y1 - y0, w = x1 - x0) with the nodes of f1 at
    offsets (dx, dy) in [-r, r]^2, K = (2r + 1)^2, row-major in (dy, dx); zero where the
    offset leaves f1. One matrix product per row offset (rows of f0 against the padded rows
    of f1), of which the band |dx| <= r is kept."""
    b, c, hh, ww = f0.shape
    y0, y1, x0, x1 = box or (0, hh, 0, ww)
    h, w = y1 - y0, x1 - x0
    k, wp = 2 * radius + 1, w + 2 * radius
    rows0 = f0[..., y0:y1, x0:x1].permute(0, 2, 3, 1).reshape(b * h, w, c)          # (Bh, w, C)
    pad = F.pad(f1, (radius,) * 4).permute(0, 2, 1, 3)                              # (B, H + 2r, C, W + 2r)
    bands = []
    for dy in range(k):
        rows1 = pad[:, y0 + dy:y1 + dy, :, x0:x1 + 2 * radius].reshape(b * h, c, wp)
        full = torch.bmm(rows0, rows1)                                              # (Bh, w, w + 2r)
        bands.append(full.as_strided((b * h, w, k), (w * wp, wp + 1, 1)))          # [x, x + dx]
    return torch.stack(bands, 1).view(b, h, k, w, k).permute(0, 2, 4, 1, 3).reshape(b, k * k, h, w)


def _offsets(radius: int, device) -> torch.Tensor:
    """(K, 2) x/y offsets of the window, row-major in (dy, dx)."""
    r = torch.arange(-radius, radius + 1, dtype=torch.float32, device=device)
    gy, gx = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([gx.flatten(), gy.flatten()], 1)


def local_cycle_loss(f_t: torch.Tensor, f_k: torch.Tensor, b_t: torch.Tensor, tau: torch.Tensor,
                     valid: torch.Tensor, radius: int, scale: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """f_t, f_k, b_t (B, C, H, W) unit features of the three views; tau (B, 2, H, W) x/y
    samples: where node i of f_t lies in b_t; valid (B, H, W) bool, False within
    `radius` of the border (so that every step i -> i + o stays in the view).

    -> (cross-entropy of coming home, mean over valid nodes; readout error: mean
    smooth-L1 (beta 1) |E[end] - tau| in samples; cycle accuracy: share of valid nodes
    whose expected end is within 0.5 samples of tau).

    home_i = sum_o A_f[i, o] A_b[i + o, tau_i - (i + o)], the second factor bilinear in its
    (real) offset and zero outside the window; E[end]_i = i + sum_o A_f[i, o] (o + E_b[i + o])."""
    b, _, h, w = f_t.shape
    side, hw = 2 * radius + 1, h * w
    rows = valid.any(0).any(1).nonzero()
    cols = valid.any(0).any(0).nonzero()
    if len(rows) == 0:
        zero = f_t.sum() * 0
        return zero, zero, zero.detach()
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1   # box of valid nodes
    a_f = (local_logits(f_t, f_k, radius, (y0, y1, x0, x1)) * scale).softmax(1)   # (B, K, h', w'): i -> i + o
    # rows of f_k reachable from the box (j = i + o), zero elsewhere: node j of f_k -> j + d
    jy0, jy1, jx0, jx1 = max(0, y0 - radius), min(h, y1 + radius), max(0, x0 - radius), min(w, x1 + radius)
    a_b = F.pad((local_logits(f_k, b_t, radius, (jy0, jy1, jx0, jx1)) * scale).softmax(1),
                (jx0, w - jx1, jy0, h - jy1))                        # (B, K, H, W)
    tau, valid = tau[..., y0:y1, x0:x1], valid[..., y0:y1, x0:x1]
    offs = _offsets(radius, f_t.device)                              # (K, 2)
    ys, xs = torch.meshgrid(torch.arange(y0, y1, device=f_t.device), torch.arange(x0, x1, device=f_t.device),
                            indexing="ij")
    node = torch.stack([xs, ys]).float()                             # (2, H, W)
    jx = (xs[None] + offs[:, 0, None, None].long()).clamp(0, w - 1)  # (K, H, W): j = i + o
    jy = (ys[None] + offs[:, 1, None, None].long()).clamp(0, h - 1)
    j = jy * w + jx
    d = tau[:, None] - torch.stack([jx, jy], 1).float()[None]       # (B, K, 2, H, W): j -> tau_i
    d0 = torch.floor(d)
    frac = d - d0
    flat_b = a_b.reshape(b, -1)                                      # (B, K*HW), index k*HW + j
    home = torch.zeros_like(tau[:, 0])
    for cx, cy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        gx, gy = d0[:, :, 0] + cx + radius, d0[:, :, 1] + cy + radius               # (B, K, H, W)
        inside = (gx >= 0) & (gx < side) & (gy >= 0) & (gy < side)
        k = (gy.clamp(0, side - 1) * side + gx.clamp(0, side - 1)).long()
        wgt = (frac[:, :, 0] if cx else 1 - frac[:, :, 0]) * (frac[:, :, 1] if cy else 1 - frac[:, :, 1])
        val = flat_b.gather(1, (k * hw + j[None]).reshape(b, -1)).view_as(wgt)
        home = home + (a_f * wgt * inside * val).sum(1)
    e_b = torch.einsum("bkhw,kc->bchw", a_b, offs).reshape(b, 2, hw)                  # (B, 2, HW)
    e_bj = e_b[:, :, j.reshape(-1)].view(b, 2, *j.shape)                              # (B, 2, K, h', w')
    end = node + torch.einsum("bkhw,kc->bchw", a_f, offs) + (a_f[:, None] * e_bj).sum(2)
    n = valid.sum().clamp_min(1)
    nll = -torch.log(home.clamp_min(1e-12))
    err = end - tau
    readout = F.smooth_l1_loss(err, torch.zeros_like(err), reduction="none", beta=1.0).sum(1)
    acc = ((err.norm(dim=1) < 0.5) & valid).sum().float() / n
    return (nll * valid).sum() / n, (readout * valid).sum() / n, acc


# ---- views --------------------------------------------------------------------------


def _rotation(angle: torch.Tensor) -> torch.Tensor:
    """(B,) radians -> (B, 2, 2)."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def view_grid(centre: torch.Tensor, linear: torch.Tensor, size: int) -> torch.Tensor:
    """centre (B, 2) px, linear (B, 2, 2) px per sample -> (B, S, S, 2) pixel positions of
    the view's samples u (centred: sample (S//2, S//2) at `centre`): p = centre + linear u."""
    r = torch.arange(size, dtype=torch.float32) - size // 2
    gy, gx = torch.meshgrid(r, r, indexing="ij")
    u = torch.stack([gx, gy], -1).reshape(-1, 2)                      # (S*S, 2)
    return (centre[:, None] + u @ linear.transpose(1, 2)).reshape(-1, size, size, 2)


def sample_view(images: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """images (B, 3, H, W), grid (B, S, S, 2) px -> (B, 3, S, S) bilinear."""
    h, w = images.shape[-2:]
    norm = torch.stack([(2 * grid[..., 0] + 1) / w - 1, (2 * grid[..., 1] + 1) / h - 1], -1)
    return F.grid_sample(images, norm, mode="bilinear", padding_mode="border", align_corners=False)


def local_views(img_t: torch.Tensor, img_k: torch.Tensor, size: int, g: torch.Generator,
                scale: tuple[float, float] = (0.7, 1.4), max_rotation_deg: float = 15.0,
                max_shift: float = 4.0, rel_scale: float = 0.06, rel_rotation_deg: float = 6.0):
    """Frames (B, 3, H, W) in [0, 1] -> (vf_t, vf_k, vb_t (B, 3, S, S), tau (B, 2, S, S) x/y
    samples of each vf node's content in vb_t, back (B, S, S, 2) x/y samples of each vb_t
    sample's content in the vf views). T_f: a random crop scaled by `scale` (px per
    sample), rotated by up to `max_rotation_deg`, kept inside the frame; T_b: T_f shifted by
    up to `max_shift` samples, scaled by 1 +- rel_scale, rotated by up to rel_rotation_deg."""
    b, _, h, w = img_t.shape
    u = torch.rand(b, 8, generator=g)
    s = torch.exp(math.log(scale[0]) + (math.log(scale[1]) - math.log(scale[0])) * u[:, 0])
    rot = math.radians(max_rotation_deg) * (2 * u[:, 1] - 1)
    lin_f = _rotation(rot) * s[:, None, None]
    half = size * s * 0.75 + 2                                             # keep the rotated crop inside
    cx = half + (w - 1 - 2 * half).clamp_min(0) * u[:, 2]
    cy = half + (h - 1 - 2 * half).clamp_min(0) * u[:, 3]
    centre_f = torch.stack([cx, cy], 1)
    shift = max_shift * (2 * u[:, 4:6] - 1)                                # samples, in the f view
    lin_b = lin_f @ (_rotation(math.radians(rel_rotation_deg) * (2 * u[:, 6] - 1))
                     * (1 + rel_scale * (2 * u[:, 7, None, None] - 1)))
    centre_b = centre_f + (lin_f @ shift[:, :, None]).squeeze(-1)
    grid_f, grid_b = view_grid(centre_f, lin_f, size), view_grid(centre_b, lin_b, size)
    tau = view_samples(grid_f, centre_b, lin_b).permute(0, 3, 1, 2)     # each f sample's pixel in the b view
    back = view_samples(grid_b, centre_f, lin_f)                          # each b sample's pixel in the f views
    return sample_view(img_t, grid_f), sample_view(img_k, grid_f), sample_view(img_t, grid_b), tau, back


def view_samples(pixels: torch.Tensor, centre: torch.Tensor, linear: torch.Tensor) -> torch.Tensor:
    """Pixel positions (B, S, S, 2) -> (B, S, S, 2) x/y sample coordinates (origin at
    sample 0) of the view `view_grid(centre, linear, S)`: its inverse."""
    b, size = pixels.shape[0], pixels.shape[1]
    rel = (pixels.reshape(b, -1, 2) - centre[:, None]) @ torch.linalg.inv(linear).transpose(1, 2)
    return (rel + size // 2).reshape(b, size, size, 2)


def _moved(size: int, g: torch.Generator, n: int, shift: float, rotation_deg: float) -> torch.Tensor:
    """(n, S, S, 2) x/y samples: where each sample of a view shows a layer moved rigidly by up
    to `shift` samples and `rotation_deg` degrees about the view's centre."""
    d = shift * (2 * torch.rand(n, 2, generator=g) - 1)
    back = _rotation(math.radians(rotation_deg) * (2 * torch.rand(n, generator=g) - 1)).transpose(1, 2)
    return view_grid(size // 2 - (back @ d[:, :, None]).squeeze(-1), back, size)    # the inverse motion


def paste_instruments(vf_t: torch.Tensor, vf_k: torch.Tensor, vb_t: torch.Tensor, back: torch.Tensor,
                      g: torch.Generator, p: float, shift: float = 4.0, rotation_deg: float = 6.0,
                      widest: float = 0.3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A synthetic instrument (`instrument_layer`: shaft, tip, jaws, shading, shadow) over each
    view triple with probability p -> (vf_t, vf_k, vb_t, seen (B, S, S) bool). It lies on
    frame t (vf_t, and vb_t through `back`) and has moved on its own in frame t+k (vf_k: up
    to `shift` samples and `rotation_deg` degrees against the frame), so a node on it comes
    home only by following the instrument, not the tissue under it: points on instruments
    move on their own. Shafts are at most `widest` x S half-wide, so that the view shows
    tissue beside them. `seen`: False for the tissue nodes of vf_t that the moved instrument
    covers in vf_k (no way through it, so no target)."""
    b, _, s, _ = vf_t.shape
    alpha, colour, shadow = instrument_layer(g, b, s, widest=widest)
    layer = torch.cat([alpha[:, None], shadow[:, None], colour], 1)             # (B, 5, S, S)
    on = (torch.rand(b, 1, 1, generator=g) < p).float()
    moved = _moved(s, g, b, shift, rotation_deg)
    strength = 0.7 + 0.3 * torch.rand(b, 1, 1, generator=g)                   # the shadow's depth
    out, cover = [], []
    for view, at in ((vf_t, None), (vf_k, moved), (vb_t, back)):
        lay = layer if at is None else sample_view(layer, at)
        a, sh, col = lay[:, 0] * on, lay[:, 1] * on * strength, lay[:, 2:]
        tissue = view * (1 - sh[:, None])
        out.append(tissue * (1 - a[:, None]) + col * a[:, None])
        cover.append(a > 0.5)
    return out[0], out[1], out[2], cover[0] | ~cover[1]


def valid_nodes(tau: torch.Tensor, radius: int) -> torch.Tensor:
    """(B, 2, S, S) -> (B, S, S) bool: nodes whose walk stays clear of the views' padded
    borders (MARGIN + radius from the edge) and whose target lies inside vb_t's interior."""
    s = tau.shape[-1]
    lo, hi = MARGIN + radius, s - 1 - MARGIN - radius
    idx = torch.arange(s, device=tau.device)
    inner = ((idx >= lo) & (idx <= hi))
    node_ok = inner[None, :, None] & inner[None, None, :]
    tau_ok = ((tau >= MARGIN) & (tau <= s - 1 - MARGIN)).all(1)
    return node_ok & tau_ok


class LocalCycleObjective(nn.Module):
    """Three views -> loss terms of the fine stage (one module, so DDP wraps one forward)."""

    def __init__(self, net: FineNet, radius: int, readout_weight: float = 0.5):
        super().__init__()
        self.net, self.radius, self.readout_weight = net, radius, readout_weight

    def forward(self, vf_t, vf_k, vb_t, tau, valid, smooth_weight: float = 0.0, with_accuracy: bool = True):
        """-> (loss, stats, None): the trainer's objective signature (no smoothness term here)."""
        b = vf_t.shape[0]
        f = self.net(torch.cat([vf_t, vf_k, vb_t]))
        ce, readout, acc = local_cycle_loss(f[:b], f[b:2 * b], f[2 * b:], tau, valid, self.radius, self.net.scale)
        loss = ce + self.readout_weight * readout
        return loss, {"loss_cycle": ce.detach(), "loss_readout": readout.detach(), "cycle_acc": acc.detach(),
                      "scale": self.net.scale.detach()}, None


def fine_batch(img_t: torch.Tensor, img_k: torch.Tensor, size: int, radius: int, rng: np.random.Generator,
               highlights: float = 0.0, instruments: float = 0.0):
    """A step's views and targets from a frame-pair batch, drawn from `rng` only.
    `highlights`: the probability that each of vf_k and vb_t gets specular highlights of its
    own (`add_highlights`); `instruments`: that a view triple gets an instrument that moves
    on its own (`paste_instruments`). Either at 0 draws nothing: the batch is as without it."""
    g = torch.Generator().manual_seed(int(rng.integers(2**62)))
    vf_t, vf_k, vb_t, tau, back = local_views(img_t, img_k, size, g)
    valid = valid_nodes(tau, radius)
    if instruments > 0:
        vf_t, vf_k, vb_t, seen = paste_instruments(vf_t, vf_k, vb_t, back, g, instruments)
        valid &= seen
    vf_t, vf_k, vb_t = (photometric(v, g) for v in (vf_t, vf_k, vb_t))
    if highlights > 0:
        vf_k, vb_t = add_highlights(vf_k, g, highlights), add_highlights(vb_t, g, highlights)
    return vf_t, vf_k, vb_t, tau, valid
