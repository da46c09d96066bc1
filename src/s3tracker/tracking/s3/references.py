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
   consistent within its source's limit (`anchor_cycle` samples for rollback's anchor,
   `query_cycle` for re-detection's query frame; without the fine stage, the cycle check),
   its query look reaches `refind_threshold`, it stands more than `chain_step` samples from
   the position (nearer, it only confirms the track, and the chain's own checks do that),
   and, where its source asks it (`anchor_beats_track`, `query_beats_track`), it looks more
   like the point than the position does, to the fine stage's descriptors and to the
   classifier: a jump must beat the track it replaces.
   Re-detection asks it (a long gap, matched through a homography: look-alikes); rollback
   does not (a short gap from the point's last visible frame, to a point already lost; the
   test cost the pulling clip's round trip 0.05 δavg, docs/fine_stage.md, "One rule").
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from s3tracker.tracking.base import inside
from s3tracker.tracking.s3.frame import Frame
from s3tracker.tracking.s3.match import Matcher
from s3tracker.tracking.s3.refine import FineMatch


class Candidate(NamedTuple):
    """A source's ("anchor" or "query") candidates for points idx (n,): xy (n, 2) float32
    px; ok (n,) bool, consistent within the source's limit (`consistent`); prob (n, 2)
    float32, `Looks.classify`'s there (1 without a classifier); fine, the fine stage's
    match (its references move on; None without a fine stage)."""

    source: str
    idx: np.ndarray
    xy: np.ndarray
    ok: np.ndarray
    prob: np.ndarray
    fine: FineMatch | None


def consistent(source: str, xy: np.ndarray, fine: FineMatch | None, ok: np.ndarray | None, m: Matcher
               ) -> np.ndarray:
    """(n,) bool: matches at xy (n, 2) px from a source's frame that are on the frame and
    within its limit forward-backward (fine: the fine stage's match), or, without a fine
    stage, that passed the cycle check (ok (n,), `Matcher.verify`'s)."""
    if fine is None:
        return ok
    limit = getattr(m.opt.rule, f"{source}_cycle") * m.geo.sample_px
    return inside(xy, m.geo.width, m.geo.height) & (fine.fb <= limit)


def recovered(c: Candidate, here: np.ndarray, m: Matcher, frame: Frame) -> np.ndarray:
    """(n,) bool: where candidates c replace the points' positions here (n, 2) px on `frame`
    (rule 2 of the module's docstring)."""
    opt, geo = m.opt, m.geo
    far = np.linalg.norm(c.xy - here, axis=1) > opt.fine_stage.chain_step * geo.sample_px
    look = opt.rule.own_look if c.source == "own" else opt.check.refind_threshold
    sure = c.ok & far & (c.prob[:, 0] >= look)
    if not sure.any() or not getattr(opt.rule, f"{c.source}_beats_track"):
        return sure
    which = np.flatnonzero(sure)
    idx, at = c.idx[which], here[which]
    better = np.ones(len(which), bool)
    if c.fine is not None:
        now = m.fine.descriptors_at(frame.full, at)
        better &= m.fine.similarity(idx, c.fine.ref.desc[which]) > m.fine.similarity(idx, now)
    if m.looks is not None:
        with m.timer("visibility"):
            better &= c.prob[which, 0] > m.classify(idx, at, frame)[:, 0]
    sure[which] = better
    return sure
