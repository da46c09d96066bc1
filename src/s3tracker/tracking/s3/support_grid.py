"""Support points: a grid tracked beside a few queries and never reported.

Neighbour support, the slip check, carrying points out of the frame and re-detection's
consensus all need points around a query (`support.py`). A user who clicks a handful of
points gives them few neighbours, or none; for fewer than `SPARSE_QUERIES` queries, with
`support_grid` G > 0 (8 by default), the session adds a G-wide grid (rows by the frame's
aspect ratio) at the first frame, on the pixels that are not black (an endoscope's mask),
tracks it with the queries and reports the queries only (CoTracker's support grid, for
the same reason). Denser queries are their own support.
"""

from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

from s3tracker.tracking.base import OnlineSession

SPARSE_QUERIES = 16
"""Fewer queries than this get support points (`support_grid`)."""

DARK = 20.0
"""A support point's 7x7 patch must have a mean grey above this (not the black outside the
endoscope's view)."""


def support_points(frame: np.ndarray, grid: int) -> np.ndarray:
    """frame (H, W, 3) uint8 -> (K, 2) float32 px: the `grid`-wide grid over its interior
    (cell centres), less the points on black."""
    h, w = frame.shape[:2]
    rows = max(2, round(grid * h / w))
    gx, gy = np.meshgrid((np.arange(grid) + 0.5) * w / grid, (np.arange(rows) + 0.5) * h / rows)
    xy = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float32)
    mean = cv2.blur(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY).astype(np.float32), (7, 7))
    return xy[mean[xy[:, 1].astype(int), xy[:, 0].astype(int)] > DARK]


class SupportGridSession(OnlineSession):
    """The queries (N, 3) tracked by `make(queries + support points)` (a session of the
    s3 tracker), the support points (`support_points`, queried at the first frame) added on
    it; `step` reports the N queries only."""

    def __init__(self, make: Callable[[np.ndarray], OnlineSession], queries: np.ndarray, grid: int):
        super().__init__(queries)
        self.make, self.grid = make, grid
        self.inner: OnlineSession | None = None

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.queries)
        if self.inner is None:
            extra = support_points(frame, self.grid)
            self.inner = self.make(np.concatenate([self.queries, np.c_[np.full(len(extra), self.t), extra]]))
            self.inner.timer.enabled = self.timer.enabled
            self.timer = self.inner.timer
        self.inner.query_t[:n] = self.query_t          # joins as scheduled here (a live source reschedules them)
        xy, visible = self.inner.step(frame)
        self.xy, self.visible, self.started = xy[:n], self.inner.visible[:n], self.inner.started[:n]
        self.prob = None if self.inner.prob is None else self.inner.prob[:n]
        self.t = self.inner.t
        return xy[:n], visible[:n]

    def _advance(self, frame: np.ndarray) -> None:
        """Not reached: `step` hands every frame to the inner session."""
        raise AssertionError("SupportGridSession.step delegates every frame")
