"""Refinement of a coarse match: the fine stage and the optional Lucas-Kanade polish.

The fine stage (`FineStage`, the packaged `fine.safetensors`) matches learned local features
of the full-resolution frame around a guess against references of each point: its query
frame (direct, no drift), its last visible frame (chained) and, with `milestone_every`, the
chained reference as it stood at the last multiple of K frames; the candidate with the
smaller forward-backward error wins (the direct one within a sample). A chained reference
moves to the current frame only once the point stands `chain_step` samples from it, so that
compression artefacts, which stay on the image grid, do not pull the track toward zero
motion. The polish (`polish`, off by default, on in `s3-lk`) is a photometric fit of the
patch around the point from the previous frame.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
import torch

from s3tracker.model.fine import Reference
from s3tracker.tracking.base import SectionTimer
from s3tracker.tracking.s3.frame import Geometry
from s3tracker.tracking.s3.groups import FineOptions, RefineOptions


class FineMatch(NamedTuple):
    """The fine stage's result for n points: xy (n, 2) float32 px; fb (n,) px, the forward-
    backward error; direct (n,) bool, the direct match won; ref, each point's reference at
    xy in this frame (for `FineStage.move`); refs, the candidates' references (each n
    points) and chosen (n,) long, the one each point's match came from (for `FineStage.at`)."""

    xy: np.ndarray
    fb: np.ndarray
    direct: np.ndarray
    ref: Reference
    refs: list[Reference]
    chosen: torch.Tensor


class FineStage:
    """The fine matcher with its reference bank: query-frame (`qref`), chained (`cref`) and
    milestone (`mref`) references of every point, filled as points join."""

    def __init__(self, matcher, opt: FineOptions, device: torch.device, timer: SectionTimer):
        self.matcher, self.opt, self.device, self.timer = matcher, opt, device, timer
        self.qref = self.cref = self.mref = None

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a).to(self.device)

    def join(self, full: torch.Tensor, idx: np.ndarray, xy: np.ndarray, n: int) -> None:
        """Points idx (of n) start at xy (m, 2) px of the low-passed frame `full`."""
        ref = self.matcher.reference(full, self._tensor(xy))
        if self.qref is None:
            self.qref, self.cref = ref.empty(n), ref.empty(n)
            self.mref = ref.empty(n) if self.opt.milestone_every else None
        for store in filter(None, (self.qref, self.cref, self.mref)):
            store.update(self._tensor(idx), ref)

    def match(self, idx: np.ndarray, full: torch.Tensor, guess: np.ndarray, chained: bool) -> FineMatch:
        """Points idx around guesses (n, 2) px. Candidates: the direct match from each point's
        query frame and (when `chained`) the matches from its last visible frame and its
        milestone frame."""
        t = self._tensor(idx)
        refs = []
        direct = self.opt.references in ("both", "direct") or not chained
        if direct:
            refs.append(self.qref.select(t))
        if chained and self.opt.references in ("both", "chain"):
            refs.append(self.cref.select(t))
            if self.opt.milestone_every:
                refs.append(self.mref.select(t))
        with self.timer("fine"):
            xy, fb, _, chosen, ref = self.matcher.match(refs, full, self._tensor(guess))
        return FineMatch(xy.cpu().numpy().astype(np.float32), fb.cpu().numpy(),
                         (chosen.cpu().numpy() == 0) & direct, ref, refs, chosen)

    @torch.inference_mode()
    def at(self, m: FineMatch, full: torch.Tensor, which: np.ndarray, xy: np.ndarray) -> FineMatch:
        """m's points `which` (k,) judged at other positions xy (k, 2) px (the polish's, or
        where their neighbours carry a slipped point): their forward-backward error from
        there into the reference each match came from, and their references there."""
        w = self._tensor(which)
        ar = torch.arange(len(which), device=self.device)
        source = Reference(*(torch.stack([getattr(r, f)[w] for r in m.refs])[m.chosen[w], ar]
                             for f in ("desc", "fmap", "centre", "xy")))
        with self.timer("fine"):
            here = self.matcher.reference(full, self._tensor(xy))
            fb = self.matcher.backward_error(here.desc, source, self.matcher.step(full.shape[-1]))
        return FineMatch(xy, fb.cpu().numpy(), m.direct[which], here, [source], torch.zeros_like(ar))

    def move(self, idx: np.ndarray, found: np.ndarray, m: FineMatch, t: int, sample_px: float) -> None:
        """The chained references of points idx[found] (idx: m's points) move to this frame
        (frame t) where the points stand at least `chain_step` samples from them, and their
        milestone references do on every `milestone_every`-th frame."""
        if not found.any():
            return
        keep = self._tensor(np.flatnonzero(found))
        at, ref = self._tensor(idx)[keep], m.ref.select(keep)
        if self.opt.milestone_every and t % self.opt.milestone_every == 0:
            self.mref.update(at, ref)
        limit = self.opt.chain_step * sample_px
        far = torch.nonzero((ref.xy - self.cref.xy[at]).norm(dim=1) >= limit).flatten()
        self.cref.update(at[far], ref.select(far))

    def similarity(self, idx: np.ndarray, desc: torch.Tensor) -> np.ndarray:
        """(n,) cosine similarity of fine descriptors desc (n, C) to points idx's (n,) own,
        read at their query frames."""
        return (self.qref.select(self._tensor(idx)).desc * desc).sum(1).float().cpu().numpy()

    def descriptors_at(self, full: torch.Tensor, xy: np.ndarray) -> torch.Tensor:
        """(n, C) fine descriptors at xy (n, 2) px of the low-passed frame `full`."""
        with self.timer("fine"):
            return self.matcher.reference(full, self._tensor(xy)).desc


def merge(m: FineMatch, which: np.ndarray, part: FineMatch) -> FineMatch:
    """m with its points `which` (k,) replaced by `part` (k points, `FineStage.at`'s):
    positions, errors and references."""
    xy, fb = m.xy.copy(), m.fb.copy()
    xy[which], fb[which] = part.xy, part.fb
    device = m.ref.desc.device
    ref = m.ref.select(torch.arange(len(xy), device=device))
    ref.update(torch.from_numpy(which).to(device), part.ref)
    return m._replace(xy=xy, fb=fb, ref=ref)


def polish(gray0: np.ndarray, gray1: np.ndarray, xy0: np.ndarray, coarse: np.ndarray, opt: RefineOptions,
           geo: Geometry, timer: SectionTimer) -> np.ndarray:
    """Photometric refinement of matches coarse (n, 2) of points xy0 (n, 2) from gray0 to gray1
    -> positions (n, 2); where the fit fails or moves more than `max_refine` coarse nodes from
    the match, the match is kept (and always, with `refine` off)."""
    if not opt.refine or len(xy0) == 0:
        return coarse
    p0 = np.ascontiguousarray(xy0, np.float32).reshape(-1, 1, 2)
    p1 = np.ascontiguousarray(coarse, np.float32).reshape(-1, 1, 2).copy()
    with timer("refinement"):
        p1, status, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, p0, p1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                 **opt.lk.cv_kwargs())
    p1 = p1.reshape(-1, 2)
    limit = opt.max_refine * geo.stride / geo.work_scale
    ok = (status.reshape(-1) == 1) & np.isfinite(p1).all(1) & (np.linalg.norm(p1 - coarse, axis=1) <= limit)
    return np.where(ok[:, None], p1, coarse).astype(np.float32)
