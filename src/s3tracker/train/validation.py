"""Validation during training: tracking accuracy on held-out synthetic clips.

Their ground truth is used only for this log, never by the loss. The clips are the first
validation seeds (VAL_SEED + i, `s3tracker.data.seeds.VALIDATION`: 900-999), disjoint from
the training (< 900) and the evaluation (>= 1000) seeds, and go through H.264 at the
quality `make-data` would write them at (`disk_crf`), as the evaluation clips do.
"""

from __future__ import annotations

import numpy as np
import torch

from s3tracker.data.seeds import VALIDATION
from s3tracker.data.synthetic import disk_crf, render_clip
from s3tracker.eval.metrics import mean_metrics, stir_clip_distances, stir_summary, tapvid_metrics
from s3tracker.model.fine import FineMatcher, FineNet
from s3tracker.model.network import S3Net
from s3tracker.tracking.s3 import S3Options, S3Tracker

VAL_SEED = VALIDATION.start
MAX_VAL_CLIPS = len(VALIDATION)


class Validator:
    def __init__(self, size: tuple[int, int], clips: int, frames: int = 24):
        h, w = size
        self.clips = [render_clip(VAL_SEED + i, frames, 2 * w, 2 * h, points=48, crf=disk_crf(VAL_SEED + i))
                      for i in range(clips)]

    @torch.no_grad()
    def __call__(self, net: S3Net) -> dict[str, float]:
        net.eval()
        tracker = S3Tracker(model=net, device=str(next(net.parameters()).device),
                            options=S3Options(visibility=False, refine=False))
        per_clip, dists = [], []
        for clip in self.clips:
            res = tracker.track(clip.frames, clip.queries)
            h, w = clip.frames.shape[1:3]
            per_clip.append(tapvid_metrics(clip.queries, clip.tracks, clip.visible, res.tracks, res.visible, w, h))
            end_vis = clip.visible[-1]
            dists.append(stir_clip_distances(res.tracks[-1], clip.tracks[-1][end_vis], width=w))
        tap = mean_metrics(per_clip)
        stir = stir_summary(dists)
        return {"val_delta_avg": tap["delta_avg"], "val_average_jaccard": tap["average_jaccard"],
                "val_stir_delta_avg": stir["delta_avg"], "val_stir_epe": stir["epe"]}


class FineValidator:
    """The fine stage at the evaluation resolution (1280x1024), on held-out clips.

    Alone: each visible point is matched from its query frame (frame 0) directly to frames
    4, 8, ..., starting from its true position moved by a random coarse error of up to
    `coarse_error` px per axis; logs the mean error (px) and the shares within 1 and 2 px.
    In the tracker: the learned-only tracker (the packaged coarse model and this fine stage,
    no refinement, no visibility) through each clip; logs the STIR delta_avg of its end points."""

    def __init__(self, clips: int, frames: int = 24, coarse_error: float = 8.0):
        rng = np.random.default_rng(VAL_SEED)
        self.clips = [render_clip(VAL_SEED + i, frames, 1280, 1024, points=48, crf=disk_crf(VAL_SEED + i))
                      for i in range(clips)]
        self.noise = [rng.uniform(-coarse_error, coarse_error, size=c.tracks.shape) for c in self.clips]

    @torch.no_grad()
    def __call__(self, net: FineNet) -> dict[str, float]:
        net.eval()
        matcher = FineMatcher(net)
        errors = []
        for clip, noise in zip(self.clips, self.noise):
            frames = torch.from_numpy(clip.frames).permute(0, 3, 1, 2).float() / 255.0
            ref = matcher.reference(frames[:1], torch.from_numpy(clip.queries[:, 1:]).float())
            for t in range(4, len(frames), 4):
                vis = torch.from_numpy(clip.visible[t])
                truth = torch.from_numpy(clip.tracks[t]).float()
                xy, _, _, _, _ = matcher.match([ref], frames[t:t + 1], truth + torch.from_numpy(noise[t]).float())
                errors.append((xy - truth).norm(dim=1)[vis])
        err = torch.cat(errors)
        tracker = S3Tracker(device=str(next(net.parameters()).device), fine_net=net,
                            options=S3Options(visibility=False, refine=False))
        dists = []
        for clip in self.clips:
            res = tracker.track(clip.frames, clip.queries)
            dists.append(stir_clip_distances(res.tracks[-1], clip.tracks[-1][clip.visible[-1]], width=1280))
        return {"val_fine_epe": float(err.mean()), "val_fine_within_1px": float((err <= 1).float().mean()),
                "val_fine_within_2px": float((err <= 2).float().mean()),
                "val_stir_delta_avg": stir_summary(dists)["delta_avg"]}
