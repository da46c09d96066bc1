"""Rollback, for points judged lost without support (a lone point, or all its neighbours
lost): an instrument can drag a lone point's chained match along. It keeps an anchor, its
last visible frame (encoding, grey image) and its position there; every `refind_every`
frames it is matched from the anchor directly, and re-found where that match passes the
cycle check and `refind_threshold` (the session does that). Until then it is chained. At
most `max_anchors` anchor frames are kept: beyond, the points of the oldest give up
re-finding and stay on their chained tracks, hidden until these pass `refind_threshold`.
"""

from __future__ import annotations

import numpy as np

from s3tracker.tracking.s3.frame import Encoding
from s3tracker.tracking.s3.groups import RollbackOptions
from s3tracker.tracking.s3.support import has_support


class Anchors:
    """The anchor bank: anchor_t (N,) each point's anchor frame (-1: chaining), anchor_xy
    (N, 2) px its position there, frames {frame: (encoding, grey (H, W) uint8)}."""

    def __init__(self, n: int, opt: RollbackOptions):
        self.opt = opt
        self.anchor_t = np.full(n, -1, dtype=np.int64)
        self.anchor_xy = np.zeros((n, 2), np.float32)
        self.frames: dict[int, tuple[Encoding, np.ndarray]] = {}

    def lose(self, idx: np.ndarray, old: np.ndarray, xy: np.ndarray, was_found: np.ndarray, found: np.ndarray,
             sigma: float | None, t: int, prev: tuple[Encoding, np.ndarray]) -> None:
        """Points idx lost on frame t (was_found & ~found; old (n, 2) px their positions on
        frame t - 1, `prev` that frame; xy (n, 2) px now) anchor there, unless (support
        sigma given) they have found neighbours, which keep carrying them; points found
        again on their chained track drop their anchors."""
        lost = was_found & ~found
        if sigma is not None and lost.any() and found.any():
            lost[np.flatnonzero(lost)[has_support(xy[lost], xy[found], sigma)]] = False
        if lost.any():
            self.frames[t - 1] = prev
            self.anchor_t[idx[lost]], self.anchor_xy[idx[lost]] = t - 1, old[lost]
        self.anchor_t[idx[~was_found & found]] = -1

    def release(self, at: np.ndarray) -> None:
        """Points `at` (an (N,) mask or indices) chain on, without an anchor (they joined, or
        were found)."""
        self.anchor_t[at] = -1

    def due(self, t: int) -> list[int]:
        """Anchor frames, oldest first, whose points try re-finding on frame t: older than
        the previous frame, every `refind_every` frames after the anchor."""
        a = self.anchor_t
        return np.unique(a[(a >= 0) & (a < t - 1) & ((t - a) % self.opt.refind_every == 0)]).tolist()

    def points(self, a: int) -> tuple[np.ndarray, np.ndarray, Encoding, np.ndarray]:
        """The points anchored at frame a -> (idx (n,), positions there (n, 2) px, the frame's
        encoding, its grey image)."""
        idx = np.flatnonzero(self.anchor_t == a)
        enc, gray = self.frames[a]
        return idx, self.anchor_xy[idx], enc, gray

    def prune(self) -> None:
        """Anchors no point uses are dropped; beyond `max_anchors`, the oldest goes and its
        points stay on their chained tracks, hidden."""
        used = set(np.unique(self.anchor_t[self.anchor_t >= 0]).tolist())
        for a in list(self.frames):
            if a not in used:
                del self.frames[a]
        while len(self.frames) > self.opt.max_anchors:
            oldest = min(self.frames)
            self.anchor_t[self.anchor_t == oldest] = -1       # chained only, still hidden
            del self.frames[oldest]
