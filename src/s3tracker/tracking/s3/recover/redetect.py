"""Re-detection from the query frame, for points that left their tissue whatever their
support (a point lost for long, e.g. while a fast camera took its tissue away and back, or
one chained onto a look-alike, stays lost by chaining: the fine window is +-8 samples).

Every `redetect_every` frames one query frame, in turn, has its points matched from it to
the current frame directly by the coarse walk over the whole frame (MFT's delta = infinity,
one transformer pass). One match alone is too ambiguous at long gaps, so they are used only
where most agree on one motion: a homography (`tracking.consensus`) that at least
`consensus_share` of them follow within `consensus_tolerance` coarse nodes. A point judged
lost, or (`redetect_visible`) standing more than the tolerance from where the homography
carries it, is searched for there by the fine stage's direct reference, and found when the
match is consistent within `REDETECT_CYCLE` samples, stays within the tolerance, stands more
than `chain_step` samples from the point, passes `refind_threshold`, and looks more like the
point than its current position does, to the fine stage and to the classifier. At most
`max_query_frames` query frames keep their encoding (the newest).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from s3tracker.tracking.base import inside
from s3tracker.tracking.consensus import consensus_homography, project
from s3tracker.tracking.s3.frame import Encoding, Frame, LazyPair
from s3tracker.tracking.s3.groups import RedetectOptions
from s3tracker.tracking.s3.match import Matcher
from s3tracker.tracking.s3.refine import FineMatch

REDETECT_MIN_POINTS = 8
"""Points a query frame needs for re-detection from it: a consensus among fewer means little."""

REDETECT_CYCLE = 1.0
"""A re-detected match's largest forward-backward error, in fine samples (half the cycle
check's: a point moved across the frame needs a sharper match than one that stays)."""


class Redetected(NamedTuple):
    """idx (n,) the points tried; sure (n,) bool, found; xy (n, 2) px where; prob (n,) their
    query look's probability there; fine, the fine stage's match (its references move on)."""

    idx: np.ndarray
    sure: np.ndarray
    xy: np.ndarray
    prob: np.ndarray
    fine: FineMatch


class Redetection:
    """The query frames' encodings {frame: encoding} and the re-detection from them."""

    def __init__(self, opt: RedetectOptions, chain_step: float, refind_threshold: float):
        self.opt, self.chain_step, self.refind_threshold = opt, chain_step, refind_threshold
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
            xy: np.ndarray, found: np.ndarray) -> Redetected | None:
        """Re-detect the points pts (n,) of query frame q (start (n, 2) px their queries, xy
        (n, 2) px their positions, found (n,) bool) on `frame`, frame t."""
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
        idx, carried, here = pts[left], carried[left], xy[left]
        if not len(idx):
            return None
        fine = m.fine.match(idx, frame.full, carried, chained=False)
        step = geo.sample_px
        sure = (fine.fb <= REDETECT_CYCLE * step) & inside(fine.xy, geo.width, geo.height) \
            & (np.linalg.norm(fine.xy - carried, axis=1) <= tol) \
            & (np.linalg.norm(fine.xy - here, axis=1) > self.chain_step * step)
        if sure.any():
            now = m.fine.descriptors_at(frame.full, here)
            sure &= m.fine.similarity(idx, fine.ref.desc) > m.fine.similarity(idx, now)
        prob = np.ones(len(idx), np.float32)
        if m.looks is not None and sure.any():
            with m.timer("visibility"):
                prob = m.classify(idx, fine.xy, frame)[:, 0]
                sure &= (prob >= self.refind_threshold) & (prob > m.classify(idx, here, frame)[:, 0])
        return Redetected(idx, sure, fine.xy, prob, fine)
