"""Random affine views and label warping.

A view is a (2, 3) affine map `theta` from view coordinates to source-image coordinates,
both normalised to [-1, 1] (x, y) with align_corners=False, as `F.affine_grid` uses it.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def random_views(batch: int, generator: torch.Generator, scale: tuple[float, float] = (0.4, 1.0),
                 aspect: tuple[float, float] = (3 / 4, 4 / 3), max_rotation_deg: float = 10.0) -> torch.Tensor:
    """(B, 2, 3) random resized crops (area share in `scale`, aspect jitter, small rotation),
    kept inside the source image."""
    u = torch.rand(batch, 5, generator=generator)
    area = scale[0] + (scale[1] - scale[0]) * u[:, 0]
    log_ar = math.log(aspect[0]) + (math.log(aspect[1]) - math.log(aspect[0])) * u[:, 1]
    ar = torch.exp(log_ar)
    sx = torch.sqrt(area * ar).clamp(max=1.0)               # half-extent in normalised units
    sy = torch.sqrt(area / ar).clamp(max=1.0)
    angle = math.radians(max_rotation_deg) * (2 * u[:, 2] - 1)
    cos, sin = torch.cos(angle), torch.sin(angle)
    # half-extents of the rotated crop's bounding box; shrink the crop until it fits in [-1, 1]
    ex = sx * cos.abs() + sy * sin.abs()
    ey = sx * sin.abs() + sy * cos.abs()
    shrink = torch.maximum(torch.ones_like(ex), torch.maximum(ex, ey))
    sx, sy, ex, ey = sx / shrink, sy / shrink, ex / shrink, ey / shrink
    tx = (1 - ex) * (2 * u[:, 3] - 1)
    ty = (1 - ey) * (2 * u[:, 4] - 1)
    theta = torch.zeros(batch, 2, 3)
    theta[:, 0, 0], theta[:, 0, 1], theta[:, 0, 2] = sx * cos, -sy * sin, tx
    theta[:, 1, 0], theta[:, 1, 1], theta[:, 1, 2] = sx * sin, sy * cos, ty
    return theta


def apply_view(images: torch.Tensor, theta: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """images (B, 3, H, W), theta (B, 2, 3) -> views (B, 3, size[0], size[1]) (bilinear)."""
    grid = F.affine_grid(theta.to(images), [images.shape[0], 3, size[0], size[1]], align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def node_centres(h: int, w: int) -> torch.Tensor:
    """(h*w, 2) normalised (x, y) centres of a h x w node grid, row-major."""
    ys = (torch.arange(h, dtype=torch.float32) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, dtype=torch.float32) + 0.5) / w * 2 - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx.flatten(), gy.flatten()], dim=1)


def warp_labels(theta_f: torch.Tensor, theta_b: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each node of the forward view lands in the backward view.

    theta_f, theta_b (B, 2, 3) -> targets (B, h*w) long (nearest backward node index) and
    valid (B, h*w) bool (False where the location falls outside the backward view).
    """
    g = node_centres(h, w).to(theta_f)                               # (HW, 2)
    src = g @ theta_f[:, :, :2].transpose(1, 2) + theta_f[:, None, :, 2]   # (B, HW, 2) source coords
    lin_b, off_b = theta_b[:, :, :2], theta_b[:, :, 2]
    back = torch.linalg.solve(lin_b[:, None], (src - off_b[:, None])[..., None]).squeeze(-1)  # (B, HW, 2)
    col = torch.floor((back[..., 0] + 1) / 2 * w)
    row = torch.floor((back[..., 1] + 1) / 2 * h)
    valid = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    target = (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).long()
    return target, valid


def photometric(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Per-image brightness/contrast/colour jitter of (B, 3, H, W) in [0, 1]."""
    b = x.shape[0]
    gain = 1 + 0.2 * (2 * torch.rand(b, 1, 1, 1, generator=g) - 1)
    colour = 1 + 0.05 * (2 * torch.rand(b, 3, 1, 1, generator=g) - 1)
    bias = 0.05 * (2 * torch.rand(b, 1, 1, 1, generator=g) - 1)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    return ((x - mean) * gain * colour + mean + bias).clamp(0, 1)
