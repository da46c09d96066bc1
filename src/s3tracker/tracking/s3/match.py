"""One match of a set of points from a frame (the previous one, an anchor) to the current
one: the coarse proposal where no guess is given, the fine stage, the polish, and the
consistency check with the classifier's probabilities.

Consistent: inside the frame and (with visibility on) the fine stage's forward-backward
error is at most `fine_threshold` samples, or, without a fine stage, the reverse coarse
track returns within `cycle_threshold` working-resolution pixels of the start.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from s3tracker.model.matching import flow_at
from s3tracker.tracking.base import SectionTimer, inside
from s3tracker.tracking.s3.frame import Frame, Geometry, LazyPair, Networks
from s3tracker.tracking.s3.options import S3Options
from s3tracker.tracking.s3.refine import FineMatch, FineStage, merge, polish
from s3tracker.tracking.s3.verify import Looks


class Match(NamedTuple):
    """xy (n, 2) float32 px; ok (n,) bool, consistent; prob (n, 2) float32, `Looks.classify`'s
    (1 without a classifier); fine, the fine stage's result (None without one)."""

    xy: np.ndarray
    ok: np.ndarray
    prob: np.ndarray
    fine: FineMatch | None


class Matcher:
    """The matching stages of one session (its networks, options, geometry, fine-stage
    references and classifier looks)."""

    def __init__(self, nets: Networks, opt: S3Options, geo: Geometry, fine: FineStage | None,
                 looks: Looks | None, timer: SectionTimer):
        self.nets, self.opt, self.geo, self.fine, self.looks, self.timer = nets, opt, geo, fine, looks, timer

    def flow(self, pair: tuple, xy: np.ndarray) -> np.ndarray:
        """Coarse displacement (n, 2) px of points xy (n, 2) px over the pair transformer's
        output (g0, g1) (frame 0 -> frame 1)."""
        g0, g1 = pair
        geo, c = self.geo, self.opt.coarse
        return flow_at(g0, g1, xy, geo.width, geo.height, c.logit_scale, c.radius)

    def coarse(self, pair: LazyPair, xy: np.ndarray) -> np.ndarray:
        """Where the coarse walk takes points xy (n, 2) px: xy + `flow` (timed as "matching")."""
        out = pair()
        with self.timer("matching"):
            return xy + self.flow(out, xy)

    def classify(self, idx: np.ndarray, xy: np.ndarray, frame: Frame) -> np.ndarray:
        return self.looks.classify(idx, xy, frame.image, self.geo.size)

    def match(self, pair: LazyPair, gray0: np.ndarray, frame: Frame, start: np.ndarray, idx: np.ndarray,
              chained: bool = True, guess: np.ndarray | None = None) -> Match:
        """Points idx from `start` (n, 2) px in frame 0 of a pair (grey image gray0; the
        previous frame when `chained`, else an anchor) to `frame`. `guess` (n, 2) px, NaN rows
        allowed: where the fine stage searches instead of the coarse match (`pair` gives the
        latter, only when needed). With the polish, the points it moves are judged, and their
        references taken, where it put them (`FineStage.at`)."""
        proposal = guess
        if proposal is None or not np.isfinite(proposal).all():
            flow = self.coarse(pair, start)
            proposal = flow if proposal is None else np.where(np.isfinite(proposal), proposal, flow).astype(np.float32)
        fine = None
        if self.fine is not None and len(idx):
            fine = self.fine.match(idx, frame.full, proposal, chained)
            proposal = fine.xy
        new = polish(gray0, frame.gray, start, proposal, self.opt.polish, self.geo, self.timer)
        if fine is not None and new is not fine.xy:
            moved = np.flatnonzero((new != fine.xy).any(1))
            if len(moved):
                fine = merge(fine, moved, self.fine.at(fine, frame.full, moved, new[moved]))
        ok, prob = self.verify(pair, gray0, frame, start, idx, new, fine)
        return Match(new, ok, prob, fine)

    def verify(self, pair: LazyPair, gray0: np.ndarray, frame: Frame, start: np.ndarray, idx: np.ndarray,
               xy: np.ndarray, fine: FineMatch | None) -> tuple[np.ndarray, np.ndarray]:
        """Points idx that moved from `start` (n, 2) px to xy (n, 2) px of `frame` (fine: the
        fine stage's result at xy) -> (consistent (n,) bool, probabilities (n, 2))."""
        ok = inside(xy, self.geo.width, self.geo.height)
        prob = np.ones((len(xy), 2), np.float32)
        check = self.opt.check
        if not check.visibility:
            return ok, prob
        with self.timer("visibility"):
            if fine is not None:
                ok &= fine.fb <= self.opt.fine_stage.fine_threshold * self.geo.sample_px
            else:
                g0, g1 = pair()
                back = polish(frame.gray, gray0, xy, xy + self.flow((g1, g0), xy), self.opt.polish, self.geo,
                              self.timer)
                ok &= np.linalg.norm(back - start, axis=1) * self.geo.work_scale <= check.cycle_threshold
            if self.looks is not None and len(idx):
                prob = self.classify(idx, xy, frame)
        return ok, prob
