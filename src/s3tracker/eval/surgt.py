"""SurgT scoring of point tracks: each keypoint tracked as a point from its first scored
frame, then its error in the left view (px) and, with stereo, in 3-D (mm) on every frame
that SurgT scores.

SurgT's ground truth (`s3tracker.data.surgt`) gives, per keypoint and frame, whether the
keypoint is visible in both views, whether the frame is difficult, and a box in each
RECTIFIED view. Here:

- a keypoint-frame is *scored* where the keypoint is visible in both views, the frame is
  not difficult and both boxes are there (SurgT scores no difficult frame);
- keypoint k's query is its left box centre at its first scored frame, mapped from the
  rectified to the original left view (the trackers see the original frames); the frames
  after it are scored;
- 2-D error: px between the tracked point and the left box centre, in original left
  pixels; `acc_2d` at STIR's 4-64 px, scaled to a 1280 px wide view as STIR is;
- 3-D error: mm between the tracked point's `points_3d` and the two box centres
  triangulated in the rectified pair (`s3tracker.data.stereo.triangulate`), both in the
  original left camera frame. A scored frame where the tracker gives no 3-D position (it
  calls the point hidden, or finds no valid disparity) has no error and is a miss at every
  threshold of `acc_3d` (2-32 mm, STIR's 3-D thresholds); `coverage_3d` is the share of
  scored frames with a 3-D position.

Arrays: queries (K, 3) (t, x, y) original left px; centres (T, K, 2) px; points_3d
(T, K, 3) float mm; scored (T, K) bool.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from s3tracker.data.stereo import Rectification, triangulate
from s3tracker.data.surgt import SurgtCase
from s3tracker.errors import InputError
from s3tracker.eval.metrics import STIR_REFERENCE_WIDTH, STIR_THRESHOLDS
from s3tracker.eval.stir3d import STIR3D_THRESHOLDS


@dataclass
class SurgtTruth:
    """One case's ground truth as point tracks (see the module docstring for the rules)."""

    queries: np.ndarray      # (K, 3) t, x, y original left px
    centres: np.ndarray      # (T, K, 2) left box centres, original left px (NaN: no box)
    points_3d: np.ndarray    # (T, K, 3) mm, original left camera frame (NaN: no boxes)
    scored: np.ndarray       # (T, K) bool, frames after the query's that SurgT scores
    width: int               # one view's width, px


def surgt_truth(case: SurgtCase, rect: Rectification) -> SurgtTruth:
    """The case's keypoints as point tracks; `InputError` if it has no keypoint that is
    ever scored."""
    if not case.keypoints:
        raise InputError(f"{case.case_dir}: no SurgT ground truth (gt_rectified_*.yaml) to score")
    T = min(len(k.visible) for k in case.keypoints)
    cols = []
    for k in case.keypoints:
        ok = k.visible[:T] & ~k.difficult[:T] & np.isfinite(k.centres[:T]).all(1) & \
            np.isfinite(k.right_centres[:T]).all(1)
        if not ok.any():
            continue
        left = np.full((T, 2), np.nan)
        left[ok] = rect.rectified_to_left(k.centres[:T][ok])
        pts = np.full((T, 3), np.nan)
        pts[ok] = triangulate(rect, k.centres[:T][ok], k.right_centres[:T][ok])
        t0 = int(np.argmax(ok))
        scored = ok & (np.arange(T) > t0) & np.isfinite(pts).all(1)
        cols.append((np.array([t0, *left[t0]]), left, pts, scored))
    if not cols:
        raise InputError(f"{case.case_dir}: no keypoint is ever visible in both views on a frame that is not difficult")
    q, left, pts, scored = (np.stack(c, axis=0 if i == 0 else 1) for i, c in enumerate(zip(*cols)))
    return SurgtTruth(q, left, pts, scored, case.view_width)


def case_errors(truth: SurgtTruth, tracks: np.ndarray, points_3d: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray | None]:
    """Errors on the scored keypoint-frames: (2-D (S,) px, 3-D (S,) mm with NaN where the
    tracker gave no 3-D position, or None without `points_3d`). tracks (T', K, 2) px and
    points_3d (T', K, 3) mm of the truth's queries; frames past T' count as unscored."""
    t = min(len(tracks), len(truth.scored))
    scored = truth.scored[:t]
    e2 = np.linalg.norm(tracks[:t] - truth.centres[:t], axis=-1)[scored]
    e3 = None if points_3d is None else np.linalg.norm(points_3d[:t] - truth.points_3d[:t], axis=-1)[scored]
    return e2, e3


def _acc(errors: np.ndarray, thresholds) -> dict[str, float]:
    """Share of errors <= each threshold (NaN errors are misses)."""
    return {str(tau): float(np.mean(np.nan_to_num(errors, nan=np.inf) <= tau)) if errors.size else float("nan")
            for tau in thresholds}


def _stats(errors: np.ndarray) -> dict[str, float] | None:
    e = errors[np.isfinite(errors)]
    return {"mean": float(e.mean()), "median": float(np.median(e))} if e.size else None


def surgt_summary(errors_2d: list[np.ndarray], errors_3d: list[np.ndarray] | None, widths: list[int]) -> dict:
    """Pool the cases' errors (`case_errors`, one entry per case; widths: each case's view
    width) into the JSON-ready SurgT summary."""
    e2 = np.concatenate(errors_2d) if errors_2d else np.zeros(0)
    e2_1280 = np.concatenate([e * STIR_REFERENCE_WIDTH / w for e, w in zip(errors_2d, widths)]) if errors_2d \
        else np.zeros(0)
    acc2 = _acc(e2_1280, STIR_THRESHOLDS)
    out = {"n_cases": len(errors_2d), "n_scored": int(e2.size), "error_2d_px": _stats(e2), "acc_2d": acc2,
           "delta_avg_2d": float(np.mean(list(acc2.values())))}
    if errors_3d is not None:
        e3 = np.concatenate(errors_3d) if errors_3d else np.zeros(0)
        acc3 = _acc(e3, STIR3D_THRESHOLDS)
        out.update(error_3d_mm=_stats(e3), acc_3d=acc3, delta_avg_3d=float(np.mean(list(acc3.values()))),
                   coverage_3d=float(np.isfinite(e3).mean()) if e3.size else float("nan"))
    return out


def find_surgt_cases(root: str | os.PathLike) -> list[Path]:
    """SurgT case folders under root (root itself included): folders holding a
    calibration.yaml and at least one gt_rectified_*.yaml, sorted by path."""
    root = Path(root)
    found = {p.parent for p in root.rglob("calibration.yaml") if any(p.parent.glob("gt_rectified_*.yaml"))}
    return sorted(found)
