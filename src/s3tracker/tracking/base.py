"""The one interface every tracker implements.

A tracker is fed frames in order and returns, for frame t as soon as it arrives, the
positions and visibility of all queries:

    session = tracker.online(queries)          # queries (N, 3) float: t, x, y (pixels)
    for frame in video:                        # frame (H, W, 3) uint8 RGB
        xy, visible = session.step(frame)      # (N, 2) float32 pixels, (N,) bool
        prob = session.visible_prob            # (N,) float32 in [0, 1], after each step

`visible_prob` is the tracker's probability that each point is visible (for `s3`: the
visibility classifier's, 0 where the forward-backward check fails; trackers without one
give 1.0 / 0.0 from the flag), for a user who wants a threshold of their own; the flag is
the tracker's own decision and need not equal prob >= 0.5 (`s3` asks more of a point to
come back than to stay, a hysteresis). A query joins at its own frame t_k: before it, its
row repeats the query position with visible False; at t_k it is exactly the query
position, visible True. `Tracker.track`
runs a whole video through the same path and times every frame.
"""

from __future__ import annotations

import contextlib
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
from tqdm import tqdm


@dataclass
class TrackResult:
    """tracks (T, N, 2) float32 pixels; visible (T, N) bool; latency_ms (T,) float64;
    visible_prob (T, N) float32 in [0, 1] (`OnlineSession.visible_prob`).
    Unpacks as `tracks, visible = result`."""

    tracks: np.ndarray
    visible: np.ndarray
    latency_ms: np.ndarray
    visible_prob: np.ndarray

    def __iter__(self):
        return iter((self.tracks, self.visible))


def iter_frames(video) -> tuple[Iterable[np.ndarray], int | None]:
    """A video given as a path (file, frame folder, STIR sequence), a `Video`, an array
    (T, H, W, 3) uint8 or any iterable of frames -> (frames, length or None)."""
    if isinstance(video, (str, Path)):
        from s3tracker.data.video import open_video

        video = open_video(video)
    try:
        return video, len(video)
    except TypeError:
        return video, None


class SectionTimer:
    """Accumulated wall time per named section, for `--profile` (off: no cost).

        with timer("encoder"): ...      # timer.ms -> {"encoder": total ms, ...}
    `sync` (e.g. torch.cuda.synchronize) is called at both ends of a timed section."""

    def __init__(self, enabled: bool = False, sync=None):
        self.enabled, self.sync, self.ms = enabled, sync, {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        if not self.enabled:
            yield
            return
        if self.sync:
            self.sync()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.sync:
                self.sync()
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - t0) * 1000.0


class OnlineSession(ABC):
    """Streaming state for one set of queries. Subclasses implement `_advance` (move the
    points that have started onto the new frame) and `_join` (start new points)."""

    def __init__(self, queries: np.ndarray):
        queries = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
        self.queries = queries
        self.query_t = np.round(queries[:, 0]).astype(np.int64)
        self.xy = queries[:, 1:3].astype(np.float32).copy()        # (N, 2) current positions
        self.visible = np.zeros(len(queries), dtype=bool)          # (N,) current visibility
        self.prob: np.ndarray | None = None                        # (N,) float32, set by trackers that score
        self.started = np.zeros(len(queries), dtype=bool)          # (N,) joined already
        self.t = 0                                                 # index of the next frame
        self.timer = SectionTimer()                                # enable for a profile

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """frame (H, W, 3) uint8 RGB -> (xy (N, 2) float32 pixels, visible (N,) bool)."""
        if self.t > 0 and self.started.any():
            self._advance(frame)
        else:
            self._observe(frame)
        joining = self.query_t == self.t
        if joining.any():
            self.xy[joining] = self.queries[joining, 1:3]
            self.visible[joining] = True
            self._join(frame, joining)
            self.started |= joining
        self.t += 1
        return self.xy.copy(), self.visible & self.started

    @property
    def visible_prob(self) -> np.ndarray:
        """(N,) float32 in [0, 1]: the probability that each point is visible at the last
        step (the flag as 1.0 / 0.0 for a tracker without one; 0 before a query joins, 1 at
        its query frame)."""
        prob = self.visible.astype(np.float32) if self.prob is None else self.prob
        joined = self.query_t == self.t - 1
        return np.where(self.started, np.where(joined, 1.0, prob), 0.0).astype(np.float32)

    @abstractmethod
    def _advance(self, frame: np.ndarray) -> None:
        """Update self.xy / self.visible for the points in self.started from the new frame
        (and remember whatever the next step needs)."""

    def _observe(self, frame: np.ndarray) -> None:
        """Remember a frame on which no point moves (the first, or before any query)."""
        self._advance(frame)

    def _join(self, frame: np.ndarray, joining: np.ndarray) -> None:
        """Start the points in the (N,) mask `joining` at their query positions."""


class Tracker(ABC):
    """A point tracker: a factory of online sessions."""

    name: str = "tracker"

    @abstractmethod
    def online(self, queries: np.ndarray) -> OnlineSession:
        """Start tracking queries (N, 3) (t, x, y) on a stream of frames."""

    def track(self, video, queries: np.ndarray, progress: bool = False) -> TrackResult:
        """Track queries (N, 3) (t, x, y) through a whole video (see `iter_frames` for what
        it may be); the latency of each step is recorded. On a GPU a step's time includes
        the device synchronisation needed to return its result."""
        frames, total = iter_frames(video)
        session = self.online(queries)
        tracks, visible, prob, latency = [], [], [], []
        for frame in tqdm(frames, total=total, disable=not progress, desc=f"track[{self.name}]",
                          unit="frame", leave=False):
            t0 = time.perf_counter()
            xy, vis = session.step(frame)
            latency.append((time.perf_counter() - t0) * 1000.0)
            tracks.append(xy)
            visible.append(vis)
            prob.append(session.visible_prob)
        n = len(np.asarray(queries).reshape(-1, 3))
        return TrackResult(
            tracks=np.stack(tracks).astype(np.float32) if tracks else np.zeros((0, n, 2), np.float32),
            visible=np.stack(visible) if visible else np.zeros((0, n), bool),
            latency_ms=np.asarray(latency, dtype=np.float64),
            visible_prob=np.stack(prob) if prob else np.zeros((0, n), np.float32),
        )


def inside(xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N, 2) pixel positions -> (N,) bool, True where the point lies in the frame."""
    return (xy[:, 0] >= 0) & (xy[:, 0] <= width - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= height - 1)
