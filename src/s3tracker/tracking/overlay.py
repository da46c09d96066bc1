"""Overlay video of tracked points: what a user opens to see whether the tracker worked.

Visible points are filled green discs, hidden points hollow cyan rings on a black rim (a
colour that pink and red tissue never takes, the rim for grey instruments and glare); each
point drags a short trail of its last `trail` positions that fades with age (green where the
newer end is visible, cyan where it is hidden). A point is not drawn before its query frame. Marker radius
and line width scale with the frame size (5 px and 2 px at 1280x1024).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from s3tracker.data.video import VideoWriter
from s3tracker.errors import atomic_output

GREEN = (0, 255, 0)      # RGB
HIDDEN = (0, 220, 255)   # cyan
OUTLINE = (0, 0, 0)
_SHIFT = 4               # cv2 fixed-point bits: coordinates drawn at 1/16 px
_SCALE = 1 << _SHIFT


def marker_sizes(width: int, height: int) -> tuple[int, int]:
    """(radius, line width) in px for a width x height frame."""
    side = min(width, height)
    return max(2, round(side / 200)), max(1, round(side / 512))


def _fixed(xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """(..., 2) float px -> int fixed-point coordinates for cv2 drawing, clipped far
    outside the frame so they cannot overflow."""
    lim = 4 * max(width, height)
    return np.round(np.clip(xy, -lim, lim) * _SCALE).astype(np.int64)


def draw_points(frame: np.ndarray, t: int, tracks: np.ndarray, visible: np.ndarray,
                query_t: np.ndarray, trail: int = 8) -> np.ndarray:
    """Draw frame t's points and trails on a copy of `frame` (H, W, 3) uint8 RGB.

    tracks (T, N, 2) px, visible (T, N) bool, query_t (N,) int frame each point starts at.
    Only rows t - trail .. t are read."""
    img = np.array(frame, dtype=np.uint8, copy=True)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    h, w = img.shape[:2]
    radius, lw = marker_sizes(w, h)
    started = query_t <= t
    finite_now = np.isfinite(tracks[t]).all(axis=1)

    # trails: the segment of age a joins positions t-a and t-a+1; drawn oldest first
    for age in range(min(trail, t), 0, -1):
        t0, t1 = t - age, t - age + 1
        ok = (started & (query_t <= t0) & np.isfinite(tracks[t0]).all(axis=1)
              & np.isfinite(tracks[t1]).all(axis=1))
        if not ok.any():
            continue
        a, b = tracks[t0, ok], tracks[t1, ok]
        pts = np.concatenate([a, b])
        pad = lw + 2
        x0, y0 = np.floor(pts.min(axis=0)).astype(int) - pad
        x1, y1 = np.ceil(pts.max(axis=0)).astype(int) + pad + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        roi = img[y0:y1, x0:x1]
        layer = roi.copy()
        fa = _fixed(a - (x0, y0), w, h)
        fb = _fixed(b - (x0, y0), w, h)
        for p, q, vis in zip(fa, fb, visible[t1, ok]):
            cv2.line(layer, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), GREEN if vis else HIDDEN,
                     lw, cv2.LINE_AA, _SHIFT)
        alpha = 1.0 - age / (trail + 1)
        img[y0:y1, x0:x1] = cv2.addWeighted(layer, alpha, roi, 1.0 - alpha, 0.0)

    # markers
    fixed = _fixed(tracks[t], w, h)
    r = radius * _SCALE
    for k in np.flatnonzero(started & finite_now):
        c = (int(fixed[k, 0]), int(fixed[k, 1]))
        if visible[t, k]:
            cv2.circle(img, c, r, GREEN, -1, cv2.LINE_AA, _SHIFT)
            cv2.circle(img, c, r, OUTLINE, 1, cv2.LINE_AA, _SHIFT)
        else:
            cv2.circle(img, c, r, OUTLINE, lw + 2, cv2.LINE_AA, _SHIFT)
            cv2.circle(img, c, r, HIDDEN, lw, cv2.LINE_AA, _SHIFT)
    return img


def write_overlay(frames: Iterable[np.ndarray], tracks: np.ndarray, visible: np.ndarray,
                  path: str | os.PathLike, fps: float, trail: int = 8,
                  query_t: np.ndarray | None = None) -> Path:
    """Write an H.264 .mp4 of `frames` with the tracks drawn on them; returns the path.

    frames: iterable of (H, W, 3) uint8 RGB, streamed one at a time, exactly T of them;
    tracks (T, N, 2) float px; visible (T, N) bool; fps frames per second; trail: how many
    past positions the fading trail shows (0 = none); query_t (N,) the frame each point
    starts at (None = all from frame 0). Written atomically: on any failure (including
    one raised by `frames`) no file is left at `path`."""
    tracks = np.asarray(tracks, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    if tracks.ndim != 3 or tracks.shape[2] != 2:
        raise ValueError(f"tracks must be (T, N, 2), got {tracks.shape}")
    n_t, n = tracks.shape[:2]
    if visible.shape != (n_t, n):
        raise ValueError(f"visible must be {(n_t, n)}, got {visible.shape}")
    qt = np.zeros(n, np.int64) if query_t is None else np.round(np.asarray(query_t, np.float64)).astype(np.int64)
    if qt.shape != (n,):
        raise ValueError(f"query_t must be ({n},), got {qt.shape}")
    trail = int(trail)
    if trail < 0:
        raise ValueError(f"trail must be >= 0, got {trail}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")

    path = Path(path)
    with atomic_output(path) as tmp:
        writer: VideoWriter | None = None
        count = 0
        try:
            for t, frame in enumerate(frames):
                if t >= n_t:
                    raise ValueError(f"more frames than the {n_t} rows of tracks")
                if writer is None:
                    writer = VideoWriter(tmp, fps, frame.shape[1], frame.shape[0])
                writer.write(draw_points(frame, t, tracks, visible, qt, trail))
                count = t + 1
            if count != n_t:
                raise ValueError(f"frames ended after {count}, tracks have {n_t} rows")
        finally:
            if writer is not None:
                writer.close()
    return path
