"""The s3 tracker's online session: one frame = chain every point from the previous frame
(propose, refine, verify, support), then recover lost points (rollback, re-detection).

Visibility does not steer chaining: a point judged hidden is matched like a visible one;
only rollback and re-detection move lost points elsewhere (docs/s3_tracker.md).
"""

from __future__ import annotations

import numpy as np
import torch

from s3tracker.errors import InputError
from s3tracker.tracking.base import OnlineSession, inside
from s3tracker.tracking.s3.frame import Frame, Geometry, LazyPair, Networks, read_frame
from s3tracker.tracking.s3.match import Matcher
from s3tracker.tracking.s3.options import S3Options
from s3tracker.tracking.s3.recover.redetect import Redetection
from s3tracker.tracking.s3.recover.rollback import Anchors
from s3tracker.tracking.s3.references import Candidate, consistent, recovered
from s3tracker.tracking.s3.refine import FineMatch, FineStage
from s3tracker.tracking.s3.support import Affinity, OwnMotion, OwnTracks, carried, slipped
from s3tracker.tracking.s3.verify import Looks, ReportedFlag, hysteresis


class S3Session(OnlineSession):
    """Streaming state of the s3 tracker for one set of queries (`OnlineSession`), from its
    networks and options."""

    def __init__(self, nets: Networks, opt: S3Options, queries: np.ndarray):
        super().__init__(queries)
        n = len(self.queries)
        self.nets, self.opt = nets, opt
        self.geo: Geometry | None = None               # the video's scales, from its first frame
        self.sigma = 0.0                               # px, neighbour support's (from the geometry)
        self.matcher: Matcher | None = None            # the matching stages (need the geometry)
        self.prev: Frame | None = None                 # the previous frame
        self.velocity = np.zeros((n, 2), np.float32)   # (N, 2) px, each point's last move on the frame
        self.tracked = np.zeros(n, bool)               # (N,) on the frame: matched (else carried)
        self.found = np.zeros(n, bool)                 # (N,) trusted by the query look (steers recovery)
        self.prob = np.zeros(n, np.float32) if opt.check.visibility else None    # (N,) `visible_prob`
        self.fine = FineStage(nets.fine, opt.fine_stage, nets.device, self.timer) if nets.fine is not None else None
        self.looks = Looks(nets.classifier, opt.check, n, nets.reporter) if nets.classifier is not None else None
        self.flag = ReportedFlag(n, opt.check)
        self.own = OwnMotion(n, opt.neighbours)
        self.alike = Affinity(n, opt.neighbours)
        self.own_tracks = OwnTracks(n)
        s = opt.neighbours
        self.follows_own = s.own_track and s.support and s.slip_threshold > 0 and self.fine is not None and \
            self.looks is not None
        self.anchors = Anchors(n, opt.rollback)
        self.redetection = Redetection(opt.redetection) if nets.fine is not None and opt.check.visibility else None

    def _read(self, frame: np.ndarray) -> Frame:
        if self.geo is None:
            self.geo = Geometry.of(self.nets, *frame.shape[:2])
            self.sigma = self.opt.neighbours.support_sigma * self.geo.width
            self.matcher = Matcher(self.nets, self.opt, self.geo, self.fine, self.looks, self.timer)
        elif frame.shape[:2] != (self.geo.height, self.geo.width):
            raise InputError(f"frame {self.t} is {frame.shape[1]}x{frame.shape[0]}, the video's first "
                             f"{self.geo.width}x{self.geo.height}")
        return read_frame(frame, self.nets, self.geo, self.opt.fine_stage.antialias, self.timer)

    def _observe(self, frame: np.ndarray) -> None:
        self.prev = self._read(frame)

    def _join(self, frame: np.ndarray, joining: np.ndarray) -> None:
        idx = np.flatnonzero(joining)
        self.anchors.release(joining)
        self.found[joining] = self.tracked[joining] = True
        for part in (self.flag, self.own, self.own_tracks):
            part.join(joining)
        self.alike.join(joining, frame, self.xy[joining])
        self.velocity[joining] = 0.0
        if self.fine is not None:
            self.fine.join(self.prev.full, idx, self.xy[joining], len(self.queries))
        if self.looks is not None:
            self.looks.join(self.prev.image, idx, self.xy[joining], self.t, self.geo.size)
        if self.redetection is not None:
            self.redetection.join(self.t, self.prev.enc, len(idx))

    @torch.inference_mode()
    def _advance(self, frame: np.ndarray) -> None:
        cur = self._read(frame)
        idx, old, was_found, found = self._chain(cur)
        if self.opt.check.visibility:
            sigma = self.sigma if self.opt.neighbours.support else None
            self.anchors.lose(idx, old, self.xy[idx], was_found, found, sigma, self.t, (self.prev.enc, self.prev.gray))
        if self.follows_own:
            self._follow_own(cur)
        for a in self.anchors.due(self.t):
            self._refind(a, cur)
        q = self.redetection.due(self.t) if self.redetection is not None else None
        if q is not None:
            self._redetect(q, cur)
        self.anchors.prune()
        self.prev = cur

    def _chain(self, cur: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every started point from the previous frame to `cur`, positions and flags updated
        in place -> (idx (n,) the points, old (n, 2) their previous positions, was_found (n,),
        found (n,)). Points on the frame go first, those that left it after them."""
        pair = LazyPair(self.nets.model, self.prev.enc, cur.enc, self.timer, "transformer")
        idx = np.flatnonzero(self.started)
        old = self.xy[idx].copy()
        tracked, was_found, was_visible = self.tracked[idx], self.found[idx], self.visible[idx]
        n = len(idx)
        new, on, ok, prob = old.copy(), np.zeros(n, bool), np.zeros(n, bool), np.ones((n, 2), np.float32)
        v, h = np.flatnonzero(tracked), np.flatnonzero(~tracked)
        if len(v):
            new[v], on[v], ok[v], prob[v] = self._chain_tracked(pair, cur, idx[v], old[v])
        if len(h):
            new[h], on[h], ok[h], prob[h] = self._chain_off_frame(pair, cur, idx[h], old[h], idx[v], old[v], new[v],
                                                                  on[v])
        found = hysteresis(ok, prob[:, 0], was_found, self.opt.check)     # ok: on the frame and consistent
        visible, reported = self.flag(idx, on, ok, prob[:, 1], was_visible)
        if self.prob is not None:
            self.prob[idx] = reported
        if self.looks is not None:
            self.looks.remember(idx, new, visible, prob[:, 1], self.t, cur.image, self.geo.size)
        moved = tracked & on
        self.velocity[idx[moved]] = new[moved] - old[moved]
        self.xy[idx], self.tracked[idx], self.found[idx], self.visible[idx] = new, on, found, visible
        return idx, old, was_found, found

    def _chain_tracked(self, pair: LazyPair, cur: Frame, idx: np.ndarray, old: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Points idx at old (n, 2) on the frame -> (positions (n, 2), still on the frame (n,),
        consistent (n,), probabilities (n, 2)). With support, the fine search is centred where
        the neighbours' moves carry a point, and a slipped point is put (and judged) there
        instead (`support`); a point that moves on its own keeps its matches, searched for
        around its own coarse match."""
        s, own = self.opt.neighbours, self.own.own[idx]
        guess, alike = None, self.alike.weights(idx, idx)
        if s.support:
            if s.guess == "velocity" and self.fine is not None:     # without it, the coarse
                moved = old + self.velocity[idx]                    # matches are the motion
            else:
                moved = self.matcher.coarse(pair, old)
            guess = carried(old, moved, ~own, old, self.sigma, same=alike)
            guess[own] = moved[own]        # its own match: its last move repeated runs off along a shaft
        m = self.matcher.match(pair, self.prev.gray, cur, old, idx, guess=guess)
        new, ok, prob = m.xy, m.ok, m.prob
        on = keep = inside(new, self.geo.width, self.geo.height)
        raw = new - old                                  # the matched moves, before any slip
        if s.support and s.slip_threshold > 0:
            direct = m.fine.direct if m.fine is not None else np.zeros(len(idx), bool)
            limit = s.slip_threshold * self.geo.sample_px
            slip, pred = slipped(old, new, on & ~own, direct, self.queries[idx, 1:3].astype(np.float32),
                                 self.query_t[idx], limit, self.sigma, alike)
            sure = ok & (prob[:, 0] >= self.opt.check.classifier_threshold)
            slip &= ~self.own.update(idx, new - pred, slip & sure, sure, limit)
            new[slip], keep = pred[slip], on & ~slip
            if self.follows_own:
                near = self.opt.fine_stage.chain_step * self.geo.sample_px
                self.own_tracks.update(idx, old, old + raw, slip, new, near, self.t)
            if slip.any():                       # judged where it is put, not at the refused match
                which = np.flatnonzero(slip)
                fine = self.fine.at(m.fine, cur.full, which, pred[which]) if m.fine is not None else None
                ok[which], prob[which] = self.matcher.verify(pair, self.prev.gray, cur, old[which], idx[which],
                                                             pred[which], fine)
        self.alike.update(idx[on], raw[on], self.geo.sample_px)
        self._move_references(idx, keep, m.fine)
        return new, on, ok, prob

    def _chain_off_frame(self, pair: LazyPair, cur: Frame, idx: np.ndarray, old: np.ndarray, t_idx: np.ndarray,
                         t_old: np.ndarray, t_new: np.ndarray, t_on: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Points idx at old (n, 2) that had left the frame, given the on-frame points t_idx's
        move t_old -> t_new (k, 2) (t_on (k,): still on it) -> as `_chain_tracked`. With
        support, each is carried by its neighbours and searched for there (the match counts
        once it lands on the frame); without support nearby it is chained by its coarse match."""
        guess = carried(t_old, t_new, t_on, old, self.sigma, same=self.alike.weights(idx, t_idx)) \
            if self.opt.neighbours.support else None
        m = self.matcher.match(pair, self.prev.gray, cur, old, idx, guess=guess)
        new, on = m.xy, inside(m.xy, self.geo.width, self.geo.height)
        self._move_references(idx, on, m.fine)
        if guess is not None:
            away = np.isfinite(guess[:, 0]) & ~on
            new[away] = guess[away]
        return new, on, m.ok, m.prob

    def _move_references(self, idx: np.ndarray, keep: np.ndarray, fine: FineMatch | None) -> None:
        if fine is not None:
            self.fine.move(idx, keep, fine, self.t, self.geo.sample_px)

    def _follow_own(self, cur: Frame) -> None:
        """The own tracks followed since an earlier frame, matched on from the query look
        around where their last moves carry them: candidates for the rule (source "own")."""
        self.own_tracks.on[~self.tracked] = False
        idx = self.own_tracks.active(np.flatnonzero(self.started), self.t)
        if not len(idx):
            return
        pair = LazyPair(self.nets.model, self.prev.enc, cur.enc, self.timer, "transformer")
        m = self.matcher.match(pair, self.prev.gray, cur, self.own_tracks.xy[idx].copy(), idx, chained=False,
                               guess=self.own_tracks.guess(idx))
        ok = consistent("own", m.xy, m.fine, m.ok, self.matcher)
        sim = self.fine.similarity(idx, m.fine.ref.desc)
        kept = ok & (m.prob[:, 0] >= self.opt.check.classifier_threshold)
        streak = self.own_tracks.follow(idx, m.xy, kept, kept & (sim >= self.opt.rule.own_similarity))
        limit = self.opt.neighbours.slip_threshold * self.geo.sample_px
        ok = (streak >= self.opt.rule.own_frames) & self.own_tracks.away(idx, m.xy, self.xy[idx], limit)
        won = self._recover(Candidate("own", idx, m.xy, ok, m.prob, m.fine), cur)
        self.own_tracks.won(won)
        if self.opt.neighbours.own_moves:
            self.own.start(won)

    def _refind(self, a: int, cur: Frame) -> None:
        """Anchor frame a's points, matched from it directly: candidates for the rule."""
        hid, xy, enc, gray = self.anchors.points(a)
        pair = LazyPair(self.nets.model, enc, cur.enc, self.timer, "rollback transformer")
        m = self.matcher.match(pair, gray, cur, xy, hid, chained=False)
        ok = consistent("anchor", m.xy, m.fine, m.ok, self.matcher)
        self._recover(Candidate("anchor", hid, m.xy, ok, m.prob, m.fine), cur)

    def _redetect(self, q: int, cur: Frame) -> None:
        pts = np.flatnonzero(self.query_t == q)
        c = self.redetection.run(q, cur, self.t, self.matcher, pts, self.queries[pts, 1:3].astype(np.float32),
                                 self.xy[pts], self.found[pts])
        if c is not None:
            self._recover(c, cur)

    def _recover(self, c: Candidate, cur: Frame) -> np.ndarray:
        """Points c.idx are found at their candidates where the rule takes them
        (`references.recovered`): visible, reported at their look there, chaining from there
        -> those points (indices)."""
        sure = recovered(c, self.xy[c.idx], self.matcher, cur)
        at = c.idx[sure]
        self.anchors.release(at)
        self.xy[at], self.prob[at], self.velocity[at] = c.xy[sure], c.prob[sure, 1], 0.0
        self.found[at] = self.visible[at] = self.tracked[at] = True
        self._move_references(c.idx, sure, c.fine)
        return at
