"""`s3tracker track SOURCE --stereo`: 3-D tracks of a STIR sequence or a SurgT case."""

from __future__ import annotations

import sys

import numpy as np

from s3tracker.commands.outputs import announce, check_outputs
from s3tracker.commands.queries import prepare_queries
from s3tracker.commands.track import TrackRequest
from s3tracker.errors import write_npz
from s3tracker.tracking.stereo import StereoTracker, open_stereo


def track_stereo(req: TrackRequest) -> int:
    """The request's stereo source tracked in 3-D into its npz (the CLI's help says what it
    holds), with an overlay of both views."""
    from s3tracker.tracking import make_tracker

    src = open_stereo(req.source)
    first = lambda: next(iter(src.pairs()))[0]
    queries, fov = prepare_queries(req.points, src.width, src.height, src.length, first)
    tracker = make_tracker(req.tracker, **req.tracker_options)
    stereo = StereoTracker(tracker, src.rect, req.disparity or "s3", req.device or "cpu")
    check_outputs(req.output, req.overlay)
    res = stereo.track(src.pairs(), queries, total=src.length, progress=sys.stderr.isatty())
    if fov is not None:
        res.visible &= fov.contains(res.tracks)
    write_npz(req.output, tracks=res.tracks, visible=res.visible, queries=queries.astype(np.float32),
              latency_ms=res.latency_ms, t=np.arange(len(res.tracks), dtype=np.int64),
              points_3d=res.points_3d, tracks_right=res.tracks_right, visible_right=res.visible_right,
              disparity=res.disparity, stereo_ms=res.stereo_ms)
    if req.overlay:
        from s3tracker.tracking.overlay import write_overlay

        w = src.width
        both = (np.hstack([a, b]) for a, b in src.pairs())
        right = np.where(np.isfinite(res.tracks_right), res.tracks_right + [w, 0], -1e6)
        write_overlay(both, np.concatenate([res.tracks, right], 1), np.concatenate([res.visible, res.visible_right], 1),
                      req.overlay, fps=src.fps, query_t=np.concatenate([queries[:, 0], queries[:, 0]]))
    valid = np.isfinite(res.points_3d).all(-1) & res.visible
    announce(req.output, f"{len(queries)} points, {len(res.tracks)} frames, median "
                         f"{np.median(res.latency_ms):.1f} ms/frame of which stereo {np.median(res.stereo_ms):.1f}; "
                         f"3-D for {valid.sum() / max(res.visible.sum(), 1):.0%} of visible points",
             req.overlay, "(left | right)")
    return 0
