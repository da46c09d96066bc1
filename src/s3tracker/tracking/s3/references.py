"""Reference sources and the one rule that picks among their candidates.

Every position the s3 tracker gives comes from matching a point's look at some reference
frame into the current one. The sources:

- in the fine stage's window around the proposal (`refine.FineStage`): the point's query
  frame (direct: no drift), its chained reference (the frame it last moved from) and, with
  `milestone_every`, its milestone (the chained reference at the last multiple of K frames);
- from another frame, for a point lost or off its neighbours' motion: rollback's anchor (its
  last visible frame, `recover/rollback.py`) and re-detection from its query frame
  (`recover/redetect.py`).

Each source gives a `Candidate` per point: where, how consistent (the forward-backward
error of the match into its reference) and how it looks (the classifier). One rule
(`RuleOptions`):

1. In the fine stage's window, the candidate with the smallest forward-backward error wins;
   the query frame's wins while its error is within `direct_tolerance` samples (a chain that
   drifts does not take over on a tie) (`model.fine.FineMatcher`).
2. A candidate from another frame replaces the point's position where it is on the frame,
   consistent within `recover_cycle` samples (the cycle check without the fine stage), its
   query look reaches `refind_threshold`, and, when it stands more than `chain_step`
   samples from the position, it looks more like the point than the position does, to the
   fine stage's descriptors and to the classifier: a jump must beat the track it replaces.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from s3tracker.tracking.base import inside
from s3tracker.tracking.s3.frame import Frame
from s3tracker.tracking.s3.match import Matcher
from s3tracker.tracking.s3.refine import FineMatch


class Candidate(NamedTuple):
    """A source's candidates for points idx (n,): xy (n, 2) float32 px; ok (n,) bool,
    consistent within the rule's limit; prob (n, 2) float32, `Looks.classify`'s there (1
    without a classifier); fine, the fine stage's match (its references move on; None
    without a fine stage)."""

    idx: np.ndarray
    xy: np.ndarray
    ok: np.ndarray
    prob: np.ndarray
    fine: FineMatch | None


def consistent(xy: np.ndarray, fine: FineMatch | None, ok: np.ndarray | None, m: Matcher) -> np.ndarray:
    """(n,) bool: matches at xy (n, 2) px from another frame that are on the frame and within
    `recover_cycle` samples forward-backward (fine: the fine stage's match), or, without a
    fine stage, that passed the cycle check (ok (n,), `Matcher.verify`'s)."""
    if fine is None:
        return ok
    return inside(xy, m.geo.width, m.geo.height) & (fine.fb <= m.opt.rule.recover_cycle * m.geo.sample_px)


def recovered(c: Candidate, here: np.ndarray, m: Matcher, frame: Frame) -> np.ndarray:
    """(n,) bool: where candidates c replace the points' positions here (n, 2) px on `frame`
    (rule 2 of the module's docstring)."""
    opt, geo = m.opt, m.geo
    sure = c.ok & (c.prob[:, 0] >= opt.check.refind_threshold)
    far = np.flatnonzero(sure & (np.linalg.norm(c.xy - here, axis=1) > opt.fine_stage.chain_step * geo.sample_px))
    if not len(far):
        return sure
    idx, at = c.idx[far], here[far]
    better = np.ones(len(far), bool)
    if m.fine is not None and c.fine is not None:
        now = m.fine.descriptors_at(frame.full, at)
        better &= m.fine.similarity(idx, c.fine.ref.desc[far]) > m.fine.similarity(idx, now)
    if m.looks is not None:
        with m.timer("visibility"):
            better &= c.prob[far, 0] > m.classify(idx, at, frame)[:, 0]
    sure[far] = better
    return sure
