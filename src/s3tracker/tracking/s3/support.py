"""Neighbour support: tissue moves smoothly, so the points tracked together carry each other.

A point is carried where the weighted median of its neighbours' moves takes it (weights
exp(-d^2 / 2 sigma^2), sigma = `support_sigma` x the frame width; a median ignores the few
points an instrument drags along). A point whose match leaves that motion by more than
`slip_threshold` samples has slipped (`slipped`); one whose own track wins (`OwnTracks`), or
one refused so on `own_after` frames in a row while its refused matches move away from its
neighbours, moves on its own while its matches stay sure (`OwnMotion`).
"""

from __future__ import annotations

import cv2
import numpy as np

from s3tracker.tracking.s3.groups import SupportOptions

SUPPORT_WEIGHT = 1.0
"""A point has support when its neighbours' weights sum to at least this: about one
neighbour within a sigma."""


def support_weights(at: np.ndarray, src: np.ndarray, sigma: float) -> np.ndarray:
    """(m, k) weights exp(-d^2 / 2 sigma^2) of points src (k, 2) px for points at (m, 2) px."""
    return np.exp(-((at[:, None] - src[None]) ** 2).sum(-1) / (2 * sigma * sigma))


def has_support(at: np.ndarray, src: np.ndarray, sigma: float) -> np.ndarray:
    """(m,) bool: points at (m, 2) px have neighbours among src (k, 2) px."""
    return support_weights(at, src, sigma).sum(1) >= SUPPORT_WEIGHT


def carried(old: np.ndarray, new: np.ndarray, moved_ok: np.ndarray, at: np.ndarray, sigma: float,
            exclude_self: bool = False, same: np.ndarray | None = None) -> np.ndarray:
    """Where points at `at` (m, 2) px are carried by the move old -> new (k, 2) px of the
    points with moved_ok (k,): at + the weighted median (per axis) of their displacements ->
    (m, 2) px; NaN rows without support. `exclude_self`: at is old, and each point is
    carried by the others only; `same` (m, k) bool or float: the pairs allowed to carry, or
    a factor on each pair's weight (`Affinity.weights`; all at 1 by default)."""
    out = np.full_like(at, np.nan)
    if not moved_ok.any():
        return out
    src, disp = old[moved_ok], new[moved_ok] - old[moved_ok]
    w = support_weights(at, src, sigma)
    if exclude_self:
        w[np.flatnonzero(moved_ok), np.arange(len(src))] = 0.0
    if same is not None:
        w = w * same[:, moved_ok]
    for c in range(2):
        order = np.argsort(disp[:, c])
        cw = np.cumsum(w[:, order], axis=1)
        med = np.minimum((cw < cw[:, -1:] / 2).sum(1), len(order) - 1)
        out[:, c] = at[:, c] + disp[order, c][med]
    out[w.sum(1) < SUPPORT_WEIGHT] = np.nan
    return out


def slipped(old: np.ndarray, new: np.ndarray, on: np.ndarray, direct: np.ndarray, start: np.ndarray,
            query_t: np.ndarray, limit: float, sigma: float, alike: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
    """Points moved old -> new (n, 2) px (on (n,): still on the frame; direct (n,): the
    position is the direct match from the query frame; start (n, 2) px, query_t (n,): their
    queries; alike (n, n): `Affinity.weights`, or None) -> (slipped (n,), where their
    neighbours' moves carry them (n, 2) px). A point slips when its move leaves its
    neighbours' by more than `limit` px, unless its position is a direct match that agrees as
    closely with its neighbours' motion since their query frame (the same frame as its own):
    chained tracks drift apart, and the direct match that brings one back leaves its
    neighbours' move on that frame without leaving the tissue."""
    pred = carried(old, new, on, old, sigma, exclude_self=True, same=alike)
    slip = on & (np.linalg.norm(new - pred, axis=1) > limit)
    if (slip & direct).any():
        field = carried(start, new, on, start, sigma, exclude_self=True, same=query_t[:, None] == query_t[None])
        slip &= ~(direct & (np.linalg.norm(new - field, axis=1) <= limit))
    return slip, pred


class OwnMotion:
    """Which points move on their own: an instrument's tip, which its tissue neighbours would
    drag along, keeps its own matches (no support, no slip check) while they stay sure. A
    point starts so when its own track wins (`own_moves`, `start`) or, with `own_after` M >
    0, after M refused sure matches in a row. State per point (N,): slips (frames in a row a
    sure match was refused as a slip), slip_off (N, 2) px (the first refused match's offset
    from the carry), own."""

    def __init__(self, n: int, opt: SupportOptions):
        self.opt = opt
        self.slips = np.zeros(n, np.int64)
        self.slip_off = np.zeros((n, 2), np.float32)
        self.own = np.zeros(n, bool)

    def join(self, joining: np.ndarray) -> None:
        self.slips[joining] = 0
        self.own[joining] = False

    def start(self, idx: np.ndarray) -> None:
        """Points idx move on their own from now (their own tracks won)."""
        self.own[idx] = True

    def update(self, idx: np.ndarray, off: np.ndarray, refused: np.ndarray, sure: np.ndarray, limit: float
               ) -> np.ndarray:
        """Points idx (n,) whose match (sure (n,): consistent and at `classifier_threshold`)
        stands off (n, 2) px from where their neighbours carry them, refused as a slip where
        `refused` (n,) -> (n,) bool, moving on their own: one already so, while sure; or, with
        `own_after`, one refused on that many frames in a row whose refused matches have moved
        more than `limit` px against its neighbours since the first of them (a look-alike on
        the tissue stays put against its neighbours; an instrument leaves them)."""
        first = refused & (self.slips[idx] == 0)
        self.slip_off[idx[first]] = off[first]
        self.slips[idx] = np.where(refused, self.slips[idx] + 1, 0)
        away = np.linalg.norm(off - self.slip_off[idx], axis=1) > limit
        after = (self.opt.own_after > 0) & (self.slips[idx] >= self.opt.own_after)
        own = sure & (self.own[idx] | (after & away))
        self.own[idx] = own
        return own


def query_chroma(frame: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """frame (H, W, 3) uint8 RGB; points xy (n, 2) px -> (n, 2) float32: the CIELAB a*, b*
    of the mean colour of a window around each point (half-width 1 % of the frame's width,
    at least 2 px): what the point is made of (grey or black metal near 0, tissue red and
    yellow), not its shading (L* is left out)."""
    h, w = frame.shape[:2]
    r = max(2, round(0.01 * w))
    mean = cv2.blur(np.ascontiguousarray(frame).astype(np.float32) / 255.0, (2 * r + 1, 2 * r + 1))
    at = np.clip(np.round(xy).astype(int), 0, [w - 1, h - 1])
    lab = cv2.cvtColor(mean[at[:, 1], at[:, 0]][None], cv2.COLOR_RGB2Lab)[0]
    return lab[:, 1:].astype(np.float32)


class Affinity:
    """How alike two points are, as a factor on a neighbour's weight (1 where off):
    - in motion (`motion_tau` > 0), so that a neighbour that moves otherwise (the tissue under
      an instrument's tip) carries a point less: d (N, N), each pair's moving average (over
      about `motion_memory` frames) of the squared difference of their matched moves on a
      frame, in fine samples^2; factor exp(-d / 2 tau^2);
    - in colour at their queries (`colour_sigma` > 0), so that a point clicked on a grey
      instrument is carried by other points on metal, not by the pink tissue around it:
      chroma (N, 2), `query_chroma`; factor exp(-|c_i - c_j|^2 / 2 sigma^2)."""

    def __init__(self, n: int, opt: SupportOptions):
        self.opt = opt
        self.d = np.zeros((n, n), np.float32) if opt.motion_tau > 0 else None
        self.chroma = np.zeros((n, 2), np.float32) if opt.colour_sigma > 0 else None

    def join(self, joining: np.ndarray, frame: np.ndarray, xy: np.ndarray) -> None:
        """Points `joining` (N,) bool start at xy (k, 2) px of their query frame (H, W, 3) uint8."""
        if self.d is not None:
            self.d[joining] = 0.0
            self.d[:, joining] = 0.0
        if self.chroma is not None:
            self.chroma[joining] = query_chroma(frame, xy)

    def weights(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray | None:
        """(len(rows), len(cols)) weight factors of the points cols carrying the points rows
        (indices), or None when both parts are off."""
        out = None
        if self.d is not None:
            out = np.exp(-self.d[np.ix_(rows, cols)] / (2 * self.opt.motion_tau ** 2))
        if self.chroma is not None:
            sq = ((self.chroma[rows, None] - self.chroma[None, cols]) ** 2).sum(-1)
            colour = np.exp(-sq / (2 * self.opt.colour_sigma ** 2))
            out = colour if out is None else out * colour
        return out

    def update(self, idx: np.ndarray, move: np.ndarray, sample_px: float) -> None:
        """Points idx (n,) matched with moves (n, 2) px on this frame."""
        if self.d is None or len(idx) < 2:
            return
        m = move / sample_px
        sq = ((m[:, None] - m[None]) ** 2).sum(-1)
        a = 1.0 / self.opt.motion_memory
        block = np.ix_(idx, idx)
        self.d[block] = (1 - a) * self.d[block] + a * sq


class OwnTracks:
    """Each point's own track beside its supported one (`own_track`): a match refused as a
    slip is followed on, matched from the point's query look alone around where its own last
    move carries it, as long as it stays consistent and looks like the point; each frame it
    is a candidate for the rule (source "own") once it has moved away from the supported
    track since it started or last won (an instrument leaves the tissue's motion; a match on
    a look-alike keeps its offset), so an instrument's tip that its tissue neighbours drag
    along is taken back to its own match where that looks more like it. State per point
    (N,): on (an own track is followed), since (the frame it started on), xy (N, 2) px and
    velocity (N, 2) px (its position and last move), offset (N, 2) px (its offset from the
    supported track when it started or last won), streak (frames in a row it has been sure:
    consistent, at `classifier_threshold` and `own_similarity`)."""

    def __init__(self, n: int):
        self.on = np.zeros(n, bool)
        self.since = np.zeros(n, np.int64)
        self.xy = np.zeros((n, 2), np.float32)
        self.velocity = np.zeros((n, 2), np.float32)
        self.offset = np.zeros((n, 2), np.float32)
        self.streak = np.zeros(n, np.int64)

    def join(self, joining: np.ndarray) -> None:
        self.on[joining] = False
        self.streak[joining] = 0

    def away(self, idx: np.ndarray, xy: np.ndarray, track: np.ndarray, limit: float) -> np.ndarray:
        """(k,) bool: points idx's own tracks, now at xy (k, 2) px, have moved more than
        `limit` px against their supported tracks, now at track (k, 2) px, since `offset` was
        taken."""
        return np.linalg.norm(xy - track - self.offset[idx], axis=1) > limit

    def won(self, idx: np.ndarray) -> None:
        """Points idx now stand on their own tracks: their offsets are zero."""
        self.offset[idx] = 0.0

    def active(self, idx: np.ndarray, t: int) -> np.ndarray:
        """(k,) the points of idx (n,) whose own tracks, started before frame t, are followed."""
        return idx[self.on[idx] & (self.since[idx] < t)]

    def guess(self, idx: np.ndarray) -> np.ndarray:
        """(k, 2) px: where points idx's own tracks' last moves carry them."""
        return self.xy[idx] + self.velocity[idx]

    def follow(self, idx: np.ndarray, xy: np.ndarray, kept: np.ndarray, sure: np.ndarray) -> np.ndarray:
        """Points idx's own tracks matched to xy (k, 2) px, followed on where kept (k,) ->
        `streak` (k,), counting the frames in a row they have been sure (k,)."""
        self.velocity[idx] = xy - self.xy[idx]
        self.xy[idx] = xy
        self.on[idx] = kept
        self.streak[idx] = np.where(sure & kept, self.streak[idx] + 1, 0)
        return self.streak[idx]

    def update(self, idx: np.ndarray, old: np.ndarray, match: np.ndarray, slip: np.ndarray, track: np.ndarray,
               near: float, t: int) -> None:
        """Points idx (n,) moved old -> match (n, 2) px on frame t by their own matches,
        refused where slip (n,), now at track (n, 2) px: a refused match starts an own track
        (unless one is followed); an accepted match within `near` px of the own track ends it
        (the two agree)."""
        start = slip & ~self.on[idx]
        self.streak[idx[start]] = 0
        self.xy[idx[start]], self.velocity[idx[start]] = match[start], match[start] - old[start]
        self.offset[idx[start]] = match[start] - track[start]
        self.on[idx[start]], self.since[idx[start]] = True, t
        agree = ~slip & self.on[idx] & (np.linalg.norm(self.xy[idx] - track, axis=1) <= near)
        self.on[idx[agree]] = False
