"""Real correspondences for the visibility classifier, found by the learned tracker itself.

The pasted occluders teach the classifier what a hidden point looks like; what a *visible*
point looks like after a real change of look (lighting, the tissue deforming, the camera's
view) only real video shows, and no label says where a point went. The tracker does: a
point tracked from frame t to t + g and back to t that returns within `max_error` px of
where it started has, with high probability, been followed on its own tissue, so the
patch at t and the patch at its position on t + g are a visible pair with a real change of
look between them. Such pairs replace the same-position pairs of `make_visibility_batch`
for a share of its samples (`OcclusionMix.real`); occluders are then pasted onto them as
onto any other pair.

    pairs = mine_pairs(clip, make_tracker("s3-novis"))     # (M, 6) float32: t, x, y, t2, x2, y2

Frames (T, H, W, 3) uint8 RGB at the classifier's working size; positions in its pixels.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from s3tracker.tracking.base import Tracker, inside

GAPS: tuple[int, ...] = (4, 8, 16, 32)
"""Frame gaps of the mined pairs: up to about a second of video."""


def grid_on_tissue(frame: np.ndarray, side: int, margin: int) -> np.ndarray:
    """(N, 2) px: a side x side grid at least `margin` px inside frame (H, W, 3), less the
    points on black (outside a circular field of view, masks)."""
    h, w = frame.shape[:2]
    xs, ys = np.meshgrid(np.linspace(margin, w - 1 - margin, side), np.linspace(margin, h - 1 - margin, side))
    xy = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
    bright = frame[np.round(xy[:, 1]).astype(int), np.round(xy[:, 0]).astype(int)].max(1) > 12
    return xy[bright]


def mine_pairs(clip: np.ndarray, tracker: Tracker, gaps: Sequence[int] = GAPS, every: int = 8, side: int = 8,
               max_error: float = 1.0) -> np.ndarray:
    """Cycle-consistent correspondences of one clip (T, H, W, 3) -> (M, 6) float32 rows
    (t, x, y, t2, x2, y2), t2 = t + g for g in `gaps`: grids start on every `every`-th
    frame, are tracked forward `max(gaps)` frames and, from each gap's positions, back to
    their start; a pair is kept when the return misses the start by at most `max_error` px
    and both ends lie inside the frame and are called visible."""
    t_len, h, w = clip.shape[:3]
    rows = []
    for t in range(0, t_len - min(gaps), every):
        start = grid_on_tissue(clip[t], side, margin=max(4, w // 40))
        if not len(start):
            continue
        reach = min(max(gaps), t_len - 1 - t)
        q = np.concatenate([np.zeros((len(start), 1)), start], 1)
        fwd = tracker.track(clip[t:t + reach + 1], q)
        for g in (g for g in gaps if g <= reach):
            end, seen = fwd.tracks[g], fwd.visible[g] & inside(fwd.tracks[g], w, h)
            back = tracker.track(clip[t:t + g + 1][::-1], np.concatenate([np.zeros((len(end), 1)), end], 1))
            ok = seen & back.visible[-1] & (np.linalg.norm(back.tracks[-1] - start, axis=1) <= max_error)
            rows += [(t, *a, t + g, *b) for a, b in zip(start[ok], end[ok])]
    return np.asarray(rows, np.float32).reshape(-1, 6)
