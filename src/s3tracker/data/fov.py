"""Where the tissue is: the field of view of an endoscopic frame, a user's mask, and grids of
query points confined to either.

Endoscopic frames show the scene in a bright disc or octagon on black, often with a black
anonymisation box; points placed on the black drift meaninglessly. A `FieldOfView` holds

* `region` (H, W) bool: the field of view itself. A point outside it counts as hidden.
* `placement` (H, W) bool: where grid points may start (the region eroded by a margin, so
  that no point starts on the rim).

`auto_fov(frame)` finds it in one frame: the largest bright connected region of the
median-filtered (1 % of the shorter side) per-pixel maximum of R, G, B (threshold: half of Otsu's, clamped to [12, 40] of
255), with its dark holes filled unless they are pitch black (a box or a burnt-in mask stays
out, a dark fold of tissue stays in), eroded by `margin` px (default 3 % of the shorter
side) for `placement`. `mask_fov(path, ...)` reads a PNG mask instead (nonzero = inside,
as CoTracker's `segm_mask`). `grid_in_mask(n, mask)` spreads about n * n points evenly
over a mask.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from s3tracker.errors import InputError

MIN_FOV_FRACTION = 0.05
"""`auto_fov` fails when the largest bright region covers less of the frame than this."""


@dataclass
class FieldOfView:
    """region (H, W) bool: the field of view; placement (H, W) bool: where points may start."""

    region: np.ndarray
    placement: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.region.shape[1], self.region.shape[0]

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) pixel positions -> (...) bool: inside the region (nearest pixel); False
        outside the frame or for non-finite positions."""
        xy = np.asarray(xy, dtype=np.float64)
        h, w = self.region.shape
        finite = np.isfinite(xy).all(axis=-1)
        xi = np.round(np.where(finite, xy[..., 0], -1)).astype(np.int64)
        yi = np.round(np.where(finite, xy[..., 1], -1)).astype(np.int64)
        ok = finite & (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        out = np.zeros(xy.shape[:-1], dtype=bool)
        out[ok] = self.region[yi[ok], xi[ok]]
        return out

    def hide_outside(self, xy: np.ndarray, visible: np.ndarray, prob: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points outside the region count as hidden: xy (..., 2) px, visible (...) bool and
        visible_prob (...) float32 -> (visible, prob) with False / 0 where `contains` is False."""
        inside = self.contains(xy)
        return visible & inside, np.where(inside, prob, 0.0).astype(np.float32)

    def fraction(self) -> float:
        """Share of the frame inside the region (0..1)."""
        return float(self.region.mean())


def _largest_component(mask: np.ndarray) -> np.ndarray:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == k


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def default_margin(width: int, height: int) -> int:
    """The default erosion margin in px: 3 % of the shorter side, at least 2."""
    return max(2, round(0.03 * min(width, height)))


def auto_fov(frame: np.ndarray, margin: int | None = None) -> FieldOfView:
    """The field of view of frame (H, W, 3) uint8 RGB (see the module notes). `margin`: px
    between the region's edge and the placement area (None = `default_margin`).
    `InputError` if no bright region covers at least 5 % of the frame."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise InputError(f"--fov auto needs an (H, W, 3) RGB frame, got shape {frame.shape}")
    h, w = frame.shape[:2]
    m = default_margin(w, h) if margin is None else int(margin)
    if m < 0:
        raise InputError(f"field-of-view margin must be >= 0 px, got {m}")
    value = np.ascontiguousarray(frame.max(axis=2))
    k = max(3, int(0.01 * min(h, w)) | 1)              # odd; a median keeps the rim where it is
    blurred = cv2.medianBlur(value, k)
    otsu, _ = cv2.threshold(blurred, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    thr = float(np.clip(0.5 * otsu, 12, 40))
    region = _largest_component(blurred > thr)
    if region.mean() < MIN_FOV_FRACTION:
        raise InputError(f"--fov auto: no bright field of view in the first frame (the largest bright "
                         f"region covers {100 * region.mean():.1f} % of it); use --mask instead")
    # holes: dark areas enclosed by the region; fill those that are not pitch black
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~region).astype(np.uint8), connectivity=4)
    for k in range(1, n):
        x, y, bw, bh, _area = stats[k]
        if x == 0 or y == 0 or x + bw == w or y + bh == h:
            continue                                  # touches the frame's edge: the outer black
        hole = labels == k
        if np.median(value[hole]) > 0.5 * thr:
            region |= hole
    placement = region
    if m > 0:
        placement = cv2.erode(region.astype(np.uint8), _disc(m), borderType=cv2.BORDER_CONSTANT,
                              borderValue=0).astype(bool)
        placement = _largest_component(placement)
    if not placement.any():
        raise InputError(f"--fov auto: the field of view vanishes when eroded by {m} px; "
                         "use a smaller --fov-margin")
    return FieldOfView(region=region, placement=placement)


def read_mask(path: str | os.PathLike, width: int, height: int) -> np.ndarray:
    """Read a mask image -> (H, W) bool (nonzero = inside; for 8-bit masks holding 0/255,
    above 127). `InputError` if it is missing, undecodable, empty or not width x height."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no such mask file: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot decode mask image: {path}")
    if img.ndim == 3:
        img = img[:, :, :3].max(axis=2) if img.shape[2] != 4 or img[:, :, 3].min() == img[:, :, 3].max() \
            else img[:, :, 3]
    if img.shape != (height, width):
        raise InputError(f"mask {path} is {img.shape[1]}x{img.shape[0]}, the video is {width}x{height}")
    top = int(img.max())
    mask = img > (top // 2 if top > 1 else 0)
    if not mask.any():
        raise InputError(f"mask {path} is empty (no nonzero pixel)")
    return mask


def mask_fov(path: str | os.PathLike, width: int, height: int) -> FieldOfView:
    """A user's mask as a field of view (region = placement = the mask)."""
    mask = read_mask(path, width, height)
    return FieldOfView(region=mask, placement=mask)


def grid_in_mask(n: int, mask: np.ndarray, t: int = 0) -> np.ndarray:
    """About n * n queries at frame t spread evenly over mask (H, W) bool -> (M, 3) float64
    (t, x, y), row-major. The points are the nodes of a square lattice of spacing
    sqrt(area / n^2) px, centred on the mask's bounding box, that fall inside the mask."""
    if n < 1:
        raise ValueError(f"grid size must be >= 1, got {n}")
    mask = np.asarray(mask, dtype=bool)
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise InputError("the mask is empty: no grid point can be placed")
    spacing = max(1.0, math.sqrt(len(xs)) / n)

    def axis(lo: int, hi: int) -> np.ndarray:
        count = max(1, int((hi - lo + 1) // spacing))
        return (lo + hi) / 2 + (np.arange(count) - (count - 1) / 2) * spacing

    gx, gy = np.meshgrid(axis(xs.min(), xs.max()), axis(ys.min(), ys.max()))
    gx, gy = gx.ravel(), gy.ravel()
    keep = mask[np.round(gy).astype(np.int64), np.round(gx).astype(np.int64)]
    if not keep.any():                                # a thin mask between lattice nodes
        k = len(xs) // 2
        gx, gy, keep = xs[k:k + 1].astype(float), ys[k:k + 1].astype(float), np.ones(1, bool)
    return np.stack([np.full(int(keep.sum()), float(t)), gx[keep], gy[keep]], axis=1)
