"""One motion that most matches agree on: a homography fitted by RANSAC.

The s3 tracker's re-detection (`tracking/s3/recover/redetect.py`) matches a query frame's points to
the current frame directly, over the whole frame; each match alone may land on a
look-alike, but where most of them agree on one homography (a camera moving over tissue
that deforms less than the tolerance), that homography says where the others are.

Units: positions (n, 2) float32 video pixels (x, y); tolerances in pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

TRIES = 64
"""RANSAC hypotheses (4-point samples) per fit."""


def project(model: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Points xy (n, 2) px carried by the homography model (3, 3) -> (n, 2) float32 px (NaN
    where the model sends a point to infinity)."""
    h = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ model.T
    with np.errstate(divide="ignore", invalid="ignore"):
        out = h[:, :2] / h[:, 2:]
    out[np.abs(h[:, 2]) < 1e-9] = np.nan
    return out.astype(np.float32)


def _inliers(model: np.ndarray | None, src: np.ndarray, dst: np.ndarray, tol: float) -> np.ndarray:
    if model is None:
        return np.zeros(len(src), bool)
    err = np.linalg.norm(project(model, src) - dst, axis=1)
    return np.nan_to_num(err, nan=np.inf) <= tol


def consensus_homography(src: np.ndarray, dst: np.ndarray, tol: float, seed: int = 0
                         ) -> tuple[np.ndarray | None, np.ndarray]:
    """The homography carrying most of src (n, 2) px to dst (n, 2) px within tol px, refitted by
    least squares on those points -> (model (3, 3) or None, inliers (n,) bool). Hypotheses come
    from `TRIES` 4-point samples drawn by a generator seeded with `seed`, so the same input
    always gives the same answer (OpenCV's RANSAC draws from a global generator). None with
    fewer than 4 points or when every sample is degenerate."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    best, n = np.zeros(len(src), bool), len(src)
    if n < 4:
        return None, best
    rng = np.random.default_rng(seed)
    for _ in range(TRIES):
        pick = rng.choice(n, 4, replace=False)
        ok = _inliers(cv2.findHomography(src[pick], dst[pick], 0)[0], src, dst, tol)
        if ok.sum() > best.sum():
            best = ok
    if best.sum() < 4:
        return None, best
    model = cv2.findHomography(src[best], dst[best], 0)[0]
    return model, _inliers(model, src, dst, tol)
