"""s3tracker: self-supervised point tracking for surgical video (S3-Tracker).

Conventions used everywhere (CoTracker's): queries (N, 3) float as (t, x, y) with t a
frame index and x, y pixels in the video's own resolution; tracks (T, N, 2) float32 x/y
pixels; visible (T, N) bool. Frames are (H, W, 3) uint8 RGB arrays.
"""

__version__ = "0.1.0"

__all__ = ["open_source", "__version__"]


def __getattr__(name: str):
    """`s3tracker.open_source` (imported on first use, so `import s3tracker` stays light)."""
    if name == "open_source":
        from s3tracker.data.live import open_source

        return open_source
    raise AttributeError(f"module 's3tracker' has no attribute {name!r}")
