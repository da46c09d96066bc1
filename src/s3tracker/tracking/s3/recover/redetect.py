"""Re-detection from the query frame, for points that left their tissue whatever their
support (a point lost for long, e.g. while a fast camera took its tissue away and back, or
one chained onto a look-alike, stays lost by chaining: the fine window is +-8 samples).

Every `redetect_every` frames one query frame, in turn, has its points matched from it to
the current frame directly by the coarse walk over the whole frame (MFT's delta = infinity,
one transformer pass). One match alone is too ambiguous at long gaps, so they are used only
where most agree on one motion: a homography (`tracking.consensus`) that at least
`consensus_share` of them follow within `consensus_tolerance` coarse nodes. A point judged
lost, or (`redetect_visible`) standing more than the tolerance from where the homography
carries it, is searched for there by the fine stage's direct reference: a candidate
(`references.Candidate`) where the match also stays within the tolerance, for the rule
that decides whether it replaces the point's position (`references.recovered`). At most
`max_query_frames` query frames keep their encoding (the newest).
"""

from __future__ import annotations

import numpy as np

from s3tracker.tracking.base import inside
from s3tracker.tracking.consensus import consensus_homography, project
from s3tracker.tracking.s3.frame import Encoding, Frame, LazyPair
from s3tracker.tracking.s3.groups import RedetectOptions
from s3tracker.tracking.s3.match import Matcher
from s3tracker.tracking.s3.references import Candidate, consistent

REDETECT_MIN_POINTS = 8
"""Points a query frame needs for re-detection from it: a consensus among fewer means little."""

class Redetection:
    """The query frames' encodings {frame: encoding} and the re-detection from them."""

    def __init__(self, opt: RedetectOptions):
        self.opt = opt
        self.query_enc: dict[int, Encoding] = {}

    def join(self, t: int, enc: Encoding, joining: int) -> None:
        """`joining` points joined on frame t (encoding enc)."""
        if self.opt.redetect_every and joining >= REDETECT_MIN_POINTS:
            self.query_enc[t] = enc
            while len(self.query_enc) > self.opt.max_query_frames:       # memory stays bounded
                del self.query_enc[min(self.query_enc)]

    def due(self, t: int) -> int | None:
        """The query frame to re-detect from on frame t (one per try, in turn), or None."""
        every = self.opt.redetect_every
        if not self.query_enc or not every or t % every:
            return None
        frames = sorted(self.query_enc)
        return frames[t // every % len(frames)]

    def run(self, q: int, frame: Frame, t: int, m: Matcher, pts: np.ndarray, start: np.ndarray,
            xy: np.ndarray, found: np.ndarray) -> Candidate | None:
        """Candidates on `frame` (frame t) for the points pts (n,) of query frame q (start (n,
        2) px their queries, xy (n, 2) px their positions, found (n,) bool) that are lost or
        off the consensus; None where there are none."""
        if found.all() and not self.opt.redetect_visible:
            return None
        pair = LazyPair(m.nets.model, self.query_enc[q], frame.enc, m.timer, "re-detection transformer")
        match = m.coarse(pair, start)
        geo = m.geo
        tol = self.opt.consensus_tolerance * geo.stride / geo.work_scale
        model, follow = consensus_homography(start, match, tol, seed=t)
        if model is None or follow.mean() < self.opt.consensus_share:
            return None
        carried = project(model, start)
        left = ~found
        if self.opt.redetect_visible:
            left |= np.linalg.norm(carried - xy, axis=1) > tol
        left &= inside(carried, geo.width, geo.height)
        idx, carried = pts[left], carried[left]
        if not len(idx):
            return None
        fine = m.fine.match(idx, frame.full, carried, chained=False)
        ok = consistent("query", fine.xy, fine, None, m) & (np.linalg.norm(fine.xy - carried, axis=1) <= tol)
        prob = np.ones((len(idx), 2), np.float32)
        if m.looks is not None and ok.any():
            with m.timer("visibility"):
                prob[ok] = m.classify(idx[ok], fine.xy[ok], frame)
        return Candidate("query", idx, fine.xy, ok, prob, fine)
