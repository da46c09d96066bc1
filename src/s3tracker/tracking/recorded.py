"""Tracking a recorded video in one call: the path `s3tracker track VIDEO --output OUT.npz`
takes, shared with the web page (`s3tracker serve`) so that both return the same tracks,
bitwise."""

from __future__ import annotations

from typing import Iterable

import numpy as np

from s3tracker.errors import InputError
from s3tracker.tracking.base import Tracker, TrackResult


def track_recording(tracker: Tracker, video: Iterable[np.ndarray], queries: np.ndarray, fov=None,
                    progress: bool = False, name: str = "the video") -> TrackResult:
    """Track queries (N, 3) (t, x, y) through `video` (a `Video`, or any iterable of (H, W, 3)
    uint8 frames with a length); points outside `fov` (a `FieldOfView`) count as hidden.
    `InputError` when a query's frame was never decoded (a truncated file)."""
    result = tracker.track(video, queries, progress=progress)
    late = np.flatnonzero(queries[:, 0] >= len(result.tracks))
    if len(late):                  # a truncated file decoded fewer frames than its index promised
        k = int(late[0])
        raise InputError(f"query {k} has t = {queries[k, 0]:g}, but only {len(result.tracks)} frames of "
                         f"{name} could be decoded")
    if fov is not None:            # points outside the field of view count as hidden
        result.visible, result.visible_prob = fov.hide_outside(result.tracks, result.visible, result.visible_prob)
    return result


def npz_arrays(result: TrackResult, queries: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays of the track command's npz: tracks (T, N, 2) float32 px, visible (T, N),
    visible_prob (T, N), queries (N, 3) float32, latency_ms (T,), t (T,) int64."""
    return dict(tracks=result.tracks, visible=result.visible, visible_prob=result.visible_prob,
                queries=queries.astype(np.float32), latency_ms=result.latency_ms,
                t=np.arange(len(result.tracks), dtype=np.int64))
