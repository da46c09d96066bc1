"""Tracker `s3`: the S3-Tracker network behind the tracker interface, streaming.

    tracker = S3Tracker.load(options=S3Options(refine=True))
    result = tracker.track(frames, queries)       # or tracker.online(queries).step(frame)

Each frame: every point is proposed by the coarse random walk (or where its neighbours
carry it), refined by the fine stage against its references, verified (cycle check and
visibility classifier) and checked against its neighbours' motion; points lost without
support roll back to an anchor frame, and points that left their tissue are re-detected
from their query frame. docs/s3_tracker.md describes each stage and how its defaults were
chosen; the modules of this package are those stages.
"""

from s3tracker.tracking.s3.options import S3Options, idle_options
from s3tracker.tracking.s3.session import S3Session
from s3tracker.tracking.s3.tracker import (DEFAULT_CHECKPOINT, DEFAULT_FINE, DEFAULT_VISIBILITY, S3Tracker, build,
                                           default_checkpoint, installed_weights, packaged)

__all__ = ["S3Options", "S3Session", "S3Tracker", "build", "default_checkpoint", "idle_options",
           "installed_weights", "packaged", "DEFAULT_CHECKPOINT", "DEFAULT_FINE", "DEFAULT_VISIBILITY"]
