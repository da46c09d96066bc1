"""Queries that change while a stream runs: add points mid-stream, drop them, stable ids.

    session = DynamicSession(make_tracker("lk"))
    ids = session.add([[0, 40.0, 30.0], [0, 60.0, 50.0]])   # (M, 3) t, x, y -> ids [0, 1]
    for frame in frames:                                    # (H, W, 3) uint8 RGB
        out = session.step(frame)                           # out.ids (M,), out.xy (M, 2) px, out.visible (M,)
        if clicked:
            session.add([[x, y]])                           # joins on the frame just stepped
        if dropped:
            session.drop([1])

Each `add` call is a *batch*: one `tracker.online(batch)` session of its own, stepped on
every frame from the batch's first query frame on. A tracker whose points support each
other (`s3`'s neighbour support) would move the other points if a point joined their
session; in separate batches no point's track changes when another is added or dropped,
bitwise: a batch's tracks are those of `tracker.track(frames[s:], batch)` with s its first
query frame. The cost: every batch encodes every frame (for `s3`, one encoder pass per
batch per frame), so add points together where they can be.

`drop(ids)` stops reporting those points at once; their batch keeps tracking them, so a
dropped point still lends its batch's other points support until the whole batch is
dropped, when the batch is discarded (the kept points' tracks stay unchanged).

Frame indices t count the frames stepped (0 = the first). A query may join on the frame
just stepped or on a later one, or on any of the last `history` frames stepped (kept for
that: a point clicked on a frame shown a moment ago joins there and catches up through
the kept frames before the next step returns).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from s3tracker.tracking.base import OnlineSession, Tracker


class DynamicStep(NamedTuple):
    """The points reported for one frame, in ascending id order (M = points not dropped)."""

    ids: np.ndarray           # (M,) int64 stable ids
    xy: np.ndarray            # (M, 2) float32 pixels
    visible: np.ndarray       # (M,) bool
    visible_prob: np.ndarray  # (M,) float32 in [0, 1]


@dataclass
class _Batch:
    """One add() call: its session, first frame `start`, ids (K,), reported (K,) bool (not dropped)."""

    session: OnlineSession
    start: int
    ids: np.ndarray
    reported: np.ndarray
    xy: np.ndarray
    visible: np.ndarray
    prob: np.ndarray

    def step(self, frame: np.ndarray) -> None:
        self.xy, visible = self.session.step(frame)
        self.visible, self.prob = visible, self.session.visible_prob


class DynamicSession:
    """A stream of frames whose query points may be added and dropped between steps (see
    the module notes). `tracker`: any `Tracker`; `queries` (N, 3) (t, x, y): a first batch
    (ids 0..N-1); `history`: frames kept for points that join in the past (>= 1)."""

    def __init__(self, tracker: Tracker, queries: np.ndarray | None = None, history: int = 1):
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        self.tracker = tracker
        self.t = 0                                         # index of the next frame
        self._batches: list[_Batch] = []
        self._waiting: list[tuple[np.ndarray, np.ndarray]] = []   # (ids, queries) joining at a later frame
        self._kept: collections.deque[np.ndarray] = collections.deque(maxlen=history)
        self._next_id = 0
        self.queries: dict[int, np.ndarray] = {}           # id -> (3,) its query t, x, y
        if queries is not None and len(np.asarray(queries).reshape(-1, 3)):
            self.add(queries)

    # ------------------------------------------------------------------ changing the queries

    @property
    def current(self) -> int:
        """The frame a query without t joins on: the last frame stepped (0 before any)."""
        return max(self.t - 1, 0)

    @property
    def earliest(self) -> int:
        """The earliest frame a query may join on now (the oldest frame kept)."""
        return self.t - len(self._kept) if self._kept else self.t

    def add(self, queries: np.ndarray) -> np.ndarray:
        """Add one batch: queries (M, 3) (t, x, y), or (M, 2) (x, y) on `current` -> ids (M,)
        int64. Each t must be an integer >= `earliest`; `ValueError` otherwise."""
        q = np.asarray(queries, dtype=np.float64)
        if q.ndim == 2 and q.shape[1] == 2:
            q = np.concatenate([np.full((len(q), 1), float(self.current)), q], axis=1)
        q = q.reshape(-1, 3)
        if not len(q):
            return np.zeros(0, np.int64)
        if not np.isfinite(q).all():
            raise ValueError("queries must be finite numbers")
        t = q[:, 0]
        if (t != np.round(t)).any():
            raise ValueError("a query's t must be an integer frame index")
        if t.min() < self.earliest:
            raise ValueError(f"a query at frame {t.min():g} cannot join any more: frames before {self.earliest} "
                             "are no longer kept")
        ids = np.arange(self._next_id, self._next_id + len(q), dtype=np.int64)
        self._next_id += len(q)
        for i, row in zip(ids, q):
            self.queries[int(i)] = row
        start = int(t.min())
        if start >= self.t:
            self._waiting.append((ids, q))
        else:
            batch = self._open(ids, q, start)
            for frame in list(self._kept)[start - self.earliest:]:   # catch up through the kept frames
                batch.step(frame)
        return ids

    def drop(self, ids) -> None:
        """Stop reporting the points `ids` (an unknown or dropped id: `KeyError`); a batch
        whose points are all dropped is discarded."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        live = set(self.ids.tolist())
        unknown = [int(i) for i in ids if int(i) not in live]
        if unknown:
            raise KeyError(f"no point with id {unknown[0]} (known: {sorted(live)})")
        for batch in self._batches:
            batch.reported &= ~np.isin(batch.ids, ids)
        self._waiting = [(i[keep], q[keep]) for i, q in self._waiting if (keep := ~np.isin(i, ids)).any()]
        self._batches = [b for b in self._batches if b.reported.any()]

    @property
    def ids(self) -> np.ndarray:
        """(M,) int64: the ids reported, ascending."""
        parts = [b.ids[b.reported] for b in self._batches] + [i for i, _ in self._waiting]
        return np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)

    @property
    def batches(self) -> int:
        """Sessions running (one per add() batch with a point still reported)."""
        return len(self._batches) + len(self._waiting)

    def _open(self, ids: np.ndarray, q: np.ndarray, start: int) -> _Batch:
        local = q.copy()
        local[:, 0] -= start
        batch = _Batch(self.tracker.online(local), start, ids, np.ones(len(ids), bool),
                       q[:, 1:3].astype(np.float32), np.zeros(len(ids), bool), np.zeros(len(ids), np.float32))
        self._batches.append(batch)
        return batch

    # ------------------------------------------------------------------ tracking

    def step(self, frame: np.ndarray) -> DynamicStep:
        """frame (H, W, 3) uint8 RGB -> the reported points' `DynamicStep` on it."""
        due = [(i, q) for i, q in self._waiting if int(q[:, 0].min()) == self.t]
        self._waiting = [(i, q) for i, q in self._waiting if int(q[:, 0].min()) != self.t]
        for i, q in due:
            self._open(i, q, self.t)
        for batch in self._batches:
            batch.step(frame)
        self._kept.append(frame)
        self.t += 1
        return self.last()

    def last(self) -> DynamicStep:
        """The reported points on the last frame stepped (points not yet joined: their query
        position, hidden, prob 0)."""
        parts = [(b.ids[b.reported], b.xy[b.reported], b.visible[b.reported], b.prob[b.reported])
                 for b in self._batches]
        parts += [(i, q[:, 1:3].astype(np.float32), np.zeros(len(i), bool), np.zeros(len(i), np.float32))
                  for i, q in self._waiting]
        if not parts:
            return DynamicStep(np.zeros(0, np.int64), np.zeros((0, 2), np.float32), np.zeros(0, bool),
                               np.zeros(0, np.float32))
        ids, xy, vis, prob = (np.concatenate(column) for column in zip(*parts))
        order = np.argsort(ids, kind="stable")
        return DynamicStep(ids[order], xy[order], vis[order], prob[order])
