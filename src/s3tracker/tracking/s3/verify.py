"""Visibility: the classifier's looks of each point and the two decisions made from them.

The classifier compares the point's query-frame patch (its appearance when it was asked
for) with the patch at its new position, both sampled from the working-size frame as in
training. `found` (`hysteresis` on the query look) steers rollback and re-detection: a
visible point is lost below `classifier_threshold`, a hidden one is found again only at
`refind_threshold`, so that the edge of an occluder does not pass for the point. What is
reported (`ReportedFlag`) also asks the reporter, a classifier that has seen real changes
of look (`Networks.reporter`; positions never read it), and asks both of the query look and
of a recent look of the point, K to 2K frames old (`appearance_lag`), so that a slow real
change of look does not pass for an occluder; a
hidden point is visible again after `refind_frames` frames in a row consistent and at
`classifier_threshold`; and a look at `override_threshold` outweighs a failed cycle check
(`cycle_override`): the check says the match is ambiguous, not that the point is hidden
(at the defaults, both bars 0.5, it no longer changes the flag, only zeroes the probability).
The reported flag moves no position (docs/visibility_real.md).
"""

from __future__ import annotations

import numpy as np
import torch

from s3tracker.tracking.s3.groups import VisibilityOptions


def hysteresis(ok: np.ndarray, prob: np.ndarray, was_visible: np.ndarray, opt: VisibilityOptions) -> np.ndarray:
    """(n,) visible: consistent (ok) and a probability (n,) of at least `classifier_threshold`
    for a point that was visible, `refind_threshold` for one that was hidden."""
    return ok & (prob >= np.where(was_visible, opt.classifier_threshold, opt.refind_threshold))


class Looks:
    """The classifiers (`reporter`: the reported flag's; None: `classifier`) with each
    point's looks (N, 3, P, P): `ref` at its query frame, `recent` a sure look at least
    `appearance_lag` frames old, `pending` the next one (taken at `pending_t` (N,))."""

    def __init__(self, classifier, opt: VisibilityOptions, n: int, reporter=None):
        self.classifier, self.opt = classifier, opt
        self.reporter = reporter if reporter is not None else classifier
        self.ref: torch.Tensor | None = None
        self.recent: torch.Tensor | None = None
        self.pending: torch.Tensor | None = None
        self.pending_t = np.zeros(n, np.int64)

    @torch.inference_mode()
    def patches(self, image: torch.Tensor, xy: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
        """(n, 3, P, P) patches around xy (n, 2) video px of a video of `size` (width, height)
        px, sampled from its working-size image (1, 3, h, w) (as in training: area-averaged
        frames, resized to the working size whatever the video's aspect, so x and y scale
        apart)."""
        from s3tracker.model.visibility import extract_patches

        c, (h, w) = self.classifier, image.shape[-2:]
        work = (np.asarray(xy, np.float32) + 0.5) * np.float32([w / size[0], h / size[1]]) - 0.5
        return extract_patches(image, torch.from_numpy(work).to(image.device), c.patch_size,
                               scale=w / c.config.image_size[1])

    def join(self, image: torch.Tensor, idx: np.ndarray, xy: np.ndarray, t: int, size: tuple[int, int]) -> None:
        """Points idx (m,) of n start at xy (m, 2) px on frame t: every look is this one."""
        patches = self.patches(image, xy, size)
        if self.ref is None:
            self.ref = torch.zeros((len(self.pending_t),) + tuple(patches.shape[1:]), device=patches.device)
        at = torch.from_numpy(idx).to(patches.device)
        self.ref[at] = patches
        if self.recent is None:
            self.recent, self.pending = self.ref.clone(), self.ref.clone()
        self.recent[at] = self.pending[at] = patches
        self.pending_t[idx] = t

    @torch.inference_mode()
    def classify(self, idx: np.ndarray, xy: np.ndarray, image: torch.Tensor, size: tuple[int, int]) -> np.ndarray:
        """(n, 2) probabilities that points idx are visible at xy (n, 2) px: [:, 0] the
        classifier's from their query look (it steers recovery); [:, 1] the reported one, the
        largest of both classifiers' from their query look and, with `appearance_lag`, their
        recent look (either seeing the point is enough: the classifier knows points on
        instruments, the reporter real changes of look)."""
        t = torch.from_numpy(idx).to(self.ref.device)
        cur = self.patches(image, xy, size)
        query = seen = self.classifier.probability(self.ref[t], cur)
        nets = [self.classifier] if self.reporter is self.classifier else [self.classifier, self.reporter]
        looks = [self.ref[t], self.recent[t]] if self.opt.appearance_lag and len(idx) else [self.ref[t]]
        for net, look in [(n, look) for look in looks for n in nets][1:]:    # the first is `query`
            seen = torch.maximum(seen, net.probability(look, cur))
        return torch.stack([query, seen], 1).float().cpu().numpy()

    @torch.inference_mode()
    def remember(self, idx: np.ndarray, xy: np.ndarray, visible: np.ndarray, seen: np.ndarray, t: int,
                 image: torch.Tensor, size: tuple[int, int]) -> None:
        """Points idx (n,) reported visible (n,) on frame t and seen there at `recent_threshold`
        (seen (n,): the reported probability) whose pending look is at least `appearance_lag`
        frames old make it their recent look, and their patch at xy (n, 2) px the pending one:
        the recent look is K to 2K frames old."""
        if not self.opt.appearance_lag:
            return
        due = visible & (seen >= self.opt.recent_threshold) & (t - self.pending_t[idx] >= self.opt.appearance_lag)
        if due.any():
            at = torch.from_numpy(idx[due]).to(self.recent.device)
            self.recent[at] = self.pending[at]
            self.pending[at] = self.patches(image, xy[due], size)
            self.pending_t[idx[due]] = t


class ReportedFlag:
    """The reported flag's decision, with its state: streak (N,), frames in a row
    consistent and at `classifier_threshold`."""

    def __init__(self, n: int, opt: VisibilityOptions):
        self.opt = opt
        self.streak = np.zeros(n, np.int64)

    def join(self, joining: np.ndarray) -> None:
        self.streak[joining] = 0

    def __call__(self, idx: np.ndarray, on: np.ndarray, ok: np.ndarray, seen: np.ndarray,
                 was_visible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points idx (n,) (on: on the frame; ok: and consistent; seen: the reported
        probability (n,); was_visible: the last flag) -> (visible (n,), the reported
        probability (n,), 0 where the check failed and no look outweighed it)."""
        if self.opt.cycle_override:
            ok = ok | (on & (seen >= self.opt.override_threshold))
        self.streak[idx] = np.where(ok & (seen >= self.opt.classifier_threshold), self.streak[idx] + 1, 0)
        visible = hysteresis(ok, seen, was_visible, self.opt)
        if self.opt.refind_frames:
            visible |= self.streak[idx] >= self.opt.refind_frames
        return visible, np.where(ok, seen, 0.0)
