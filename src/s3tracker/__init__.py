"""s3tracker: self-supervised point tracking for surgical video (S3-Tracker).

Conventions used everywhere (CoTracker's): queries (N, 3) float as (t, x, y) with t a
frame index and x, y pixels in the video's own resolution; tracks (T, N, 2) float32 x/y
pixels; visible (T, N) bool. Frames are (H, W, 3) uint8 RGB arrays.
"""

__version__ = "0.1.0"
