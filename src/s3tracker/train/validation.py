"""Validation during training: tracking accuracy on held-out synthetic clips.

Their ground truth is used only for this log, never by the loss. Validation seeds
(VAL_SEED + i) are disjoint from the training convention (< 900) and the evaluation
convention (>= 1000).
"""

from __future__ import annotations

import torch

from s3tracker.data.synthetic import render_clip
from s3tracker.eval.metrics import mean_metrics, stir_clip_distances, stir_summary, tapvid_metrics
from s3tracker.model.network import S3Net
from s3tracker.tracking.s3 import S3Tracker

VAL_SEED = 900


class Validator:
    def __init__(self, size: tuple[int, int], clips: int, frames: int = 24):
        h, w = size
        self.clips = [render_clip(VAL_SEED + i, frames, 2 * w, 2 * h, points=48) for i in range(clips)]

    @torch.no_grad()
    def __call__(self, net: S3Net) -> dict[str, float]:
        net.eval()
        tracker = S3Tracker(model=net, device=str(next(net.parameters()).device), visibility=False, refine=False)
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
