"""The STIR 3-D protocol (STIR challenge, 3-D track; STIRMetrics' calculate_error_from_json3d).

Ground truth. The start (end) tattoos are the blobs of the left and right
`icgstartseg.png` (`icgendseg.png`). As STIRLoader does, each left blob (bounding box x, y,
w, h; centre cx = x + w // 2, cy = y + h // 2) is paired with a right blob centre (cx2, cy2)
with |cy2 - cy| <= 10 px and a disparity cx + pad - cx2 in [8, 105] px (pad = cx_right -
cx_left; both ranges scaled by width / 1280), the candidate chosen by the normalised
cross-correlation of the infrared images' patches (the left box, and the same rows of the
right image centred on cx2). Unlike STIRLoader, which keeps the candidate of the LOWEST
correlation (np.argmin), the highest is kept here; with one candidate, the usual case,
the two agree. The pair is triangulated with the calibration (`Rectification`): the right
point is taken on the left point's row. Left blobs without a candidate are dropped.

Scoring. Each predicted end point (mm, left camera frame) is scored by its distance to the
nearest ground-truth end point; distances are pooled over clips: accuracy at 2, 4, 8, 16,
32 mm (d <= tau), their mean delta_avg, and the EPE (each clip's mean distance, averaged
over clips). The zero-motion control scores the 3-D start points the same way; on
generated clips, so does a perfect tracker (the exact 3-D end positions of the start points):
the protocol's ceiling, below 1 where points are hidden at the end.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping

import cv2
import numpy as np
from scipy.spatial import cKDTree

from s3tracker.data.stereo import Rectification
from s3tracker.data.stir import END_MASK, START_MASK
from s3tracker.errors import InputError, atomic_output

STIR3D_THRESHOLDS: tuple[int, ...] = (2, 4, 8, 16, 32)
ROW_TOLERANCE = 10
DISPARITY_RANGE = (8, 105)


def _gray(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"missing {what}: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(f"cannot decode {what}: {path}")
    return img


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.astype(np.float64), b.astype(np.float64)
    den = a.std() * b.std()
    return float(np.mean((a - a.mean()) * (b - b.mean())) / den) if den > 0 else 0.0


def pair_segments(left_seg: np.ndarray, right_seg: np.ndarray, left_ir: np.ndarray, right_ir: np.ndarray,
                  pad: float) -> tuple[np.ndarray, np.ndarray]:
    """Rectified masks and infrared images (H, W) uint8 -> matched (left (M, 2), right (M, 2))
    blob centres px (the right point on the left point's row), STIRLoader's pairing (see the
    module's notes)."""
    h, w = left_seg.shape[:2]
    scale = w / 1280.0
    lo, hi = DISPARITY_RANGE[0] * scale, DISPARITY_RANGE[1] * scale
    contours, _ = cv2.findContours((left_seg >= 128).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    rc, _ = cv2.findContours((right_seg >= 128).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    right = [(x + bw // 2, y + bh // 2) for x, y, bw, bh in map(cv2.boundingRect, rc)]
    pl, pr = [], []
    for c in contours:
        x, y, bw, bh = cv2.boundingRect(c)
        cx, cy = x + bw // 2, y + bh // 2
        best, best_x = -np.inf, None
        for cx2, cy2 in right:
            disp = cx + pad - cx2
            start = cx2 - bw // 2
            if abs(cy2 - cy) > ROW_TOLERANCE * scale or not lo <= disp <= hi or start < 0 or start + bw > w:
                continue
            score = _ncc(left_ir[y:y + bh, x:x + bw], right_ir[y:y + bh, start:start + bw])
            if score > best:
                best, best_x = score, cx2
        if best_x is not None:
            pl.append((cx, cy))
            pr.append((best_x, cy))
    return np.asarray(pl, np.float64).reshape(-1, 2), np.asarray(pr, np.float64).reshape(-1, 2)


def _ir(seq: Path, which: str) -> Path:
    hits = sorted(seq.glob(f"*_icg{which}.png"))
    if not hits:
        raise InputError(f"missing infrared frame *_icg{which}.png in {seq}")
    return hits[0]


def segment_points_3d(left_seq: str | os.PathLike, right_seq: str | os.PathLike, rect: Rectification,
                      start: bool = True) -> np.ndarray:
    """The STIR 3-D ground truth of one clip: start (or end) tattoos triangulated from the
    left and right segmentations -> (M, 3) float64 mm in the left camera frame."""
    left_seq, right_seq = Path(left_seq), Path(right_seq)
    mask, which = (START_MASK, "start") if start else (END_MASK, "end")
    imgs = [_gray(left_seq / mask, "segmentation mask"), _gray(right_seq / mask, "right segmentation mask"),
            _gray(_ir(left_seq, which), "infrared frame"), _gray(_ir(right_seq, which), "right infrared frame")]
    if len({i.shape for i in imgs}) != 1 or imgs[0].shape != (rect.height, rect.width):
        raise InputError(f"{left_seq}: segmentation and infrared images must all be {rect.width}x{rect.height}")
    if not rect.identity:
        (m1x, m1y), (m2x, m2y) = rect.maps
        imgs = [cv2.remap(im, *((m1x, m1y) if i in (0, 2) else (m2x, m2y)),
                          cv2.INTER_NEAREST if i < 2 else cv2.INTER_LINEAR) for i, im in enumerate(imgs)]
    pl, pr = pair_segments(*imgs, pad=rect.pad)
    return rect.triangulate(pl, rect.disparity(pl[:, 0], pr[:, 0]))


def nearest_distances_3d(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Distance (N,) float64 mm from each predicted point (N, 3) to its nearest ground-truth
    point (M, 3); empty when either set is; `ValueError` for non-finite points."""
    p, g = np.asarray(pred, np.float64).reshape(-1, 3), np.asarray(gt, np.float64).reshape(-1, 3)
    if not (np.isfinite(p).all() and np.isfinite(g).all()):
        raise ValueError("3-D points must be finite")
    if not len(p) or not len(g):
        return np.zeros(0)
    return cKDTree(g).query(p)[0].astype(np.float64)


def end_points_3d(rect: Rectification, xy_rect: np.ndarray, disparity: np.ndarray) -> tuple[np.ndarray, int]:
    """Predicted end points from a stereo track: rectified left positions at the last frame
    xy_rect (N, 2) and disparities (T, N) px (NaN where invalid). A point's disparity is its
    last valid one, or, for a point that never had one, the median of the others' last
    valid ones. -> ((N, 3) float64 mm, the number of points that fell back to the median);
    NaN rows only where no point of the clip ever had a disparity."""
    d = np.asarray(disparity, np.float64)
    last = np.full(d.shape[1], np.nan)
    for t in range(len(d)):
        last = np.where(np.isfinite(d[t]), d[t], last)
    missing = ~np.isfinite(last)
    if missing.any() and (~missing).any():
        last[missing] = np.median(last[~missing])
    return rect.triangulate(xy_rect, last), int(missing.sum())


def write_positions_3d(path: str | os.PathLike, positions: Mapping[str, np.ndarray]) -> None:
    """Write STIRMetrics' 3-D positions file, atomically: {"<left seq path>": [[x, y, z], ...]} mm."""
    out = {}
    for key, pts in positions.items():
        arr = np.asarray(pts, np.float64).reshape(-1, 3)
        out[str(key)] = [[float(v) if np.isfinite(v) else None for v in row] for row in arr]
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(out), encoding="utf-8")


class Stereo3D:
    """`evaluate --3d`: tracks each clip with a stereo tracker and accumulates the STIR 3-D
    protocol, plus depth and 3-D errors against dense 3-D ground truth where a clip has it
    (`groundtruth.npz` with `points_3d`, written by `make-data --stereo`)."""

    def __init__(self, tracker, disparity: str = "s3", device: str = "cpu"):
        from s3tracker.tracking.stereo import make_disparity

        self.tracker, self.disparity = tracker, disparity
        self.stage = make_disparity(disparity, tracker, device)
        self.distances: list[np.ndarray] = []
        self.control: list[np.ndarray] = []
        self.exact: list[np.ndarray] = []
        self.positions: dict[str, np.ndarray] = {}
        self.depth_err: list[np.ndarray] = []
        self.err3d: list[np.ndarray] = []
        self.valid: list[np.ndarray] = []
        self.stereo_ms: list[np.ndarray] = []
        self.fallbacks = 0
        self.unscored = 0

    @staticmethod
    def check(clip) -> None:
        """`InputError` unless the clip has a right view and a calib.json."""
        if clip.right_video is None or clip.calib is None:
            raise InputError(f"{clip.seq_dir}: --3d needs the right view (right/seqNN/frames/*.mp4) and calib.json")

    def rectification(self, clip, width: int, height: int) -> Rectification:
        from s3tracker.data.stereo import stir_calibration

        self.check(clip)
        return stir_calibration(clip.calib, str(clip.seq_dir.parent.parent / "calib.json")).rectification(width, height)

    def track(self, clip, video, queries: np.ndarray, progress: bool = False):
        """Stereo-track queries (N, 3) through the clip -> `StereoResult` (also a 2-D result)."""
        from s3tracker.data.video import open_video
        from s3tracker.tracking.stereo import StereoTracker, stereo_pairs

        rect = self.rectification(clip, video.width, video.height)
        right = open_video(clip.right_video)
        if (right.width, right.height) != (video.width, video.height):
            raise InputError(f"{clip.right_video}: right view is {right.width}x{right.height}, the left "
                             f"{video.width}x{video.height}")
        pairs, total = stereo_pairs(video, right)
        self._rect = rect
        return StereoTracker(self.tracker, rect, self.stage).track(pairs, queries, total=total, progress=progress)

    def score(self, clip, result, n: int) -> None:
        """Score the first n points (the STIR start points) and the dense ground truth."""
        rect = self._rect
        pred, fell = end_points_3d(rect, rect.left_to_rectified(result.tracks[-1, :n]), result.disparity[:, :n])
        self.fallbacks += fell
        ok = np.isfinite(pred).all(1)
        self.unscored += int((~ok).sum())
        right_seq = clip.right_seq_dir
        start = segment_points_3d(clip.seq_dir, right_seq, rect, start=True)
        end = segment_points_3d(clip.seq_dir, right_seq, rect, start=False)
        self.distances.append(nearest_distances_3d(pred[ok], end))
        self.control.append(nearest_distances_3d(start, end))
        if clip.dense_gt_tracks_start_points() and "points_3d" in clip.dense_gt:
            self.exact.append(nearest_distances_3d(clip.dense_gt["points_3d"][-1], end))
        self.positions[str(clip.seq_dir)] = pred
        self.stereo_ms.append(result.stereo_ms)
        gt = clip.dense_gt
        if gt is not None and "points_3d" in gt:
            t = min(len(result.tracks), len(gt["points_3d"]))
            p, g = result.points_3d[:t, n:], gt["points_3d"][:t]
            seen = gt["visible"][:t] & gt["visible_right"][:t]
            have = seen & np.isfinite(p).all(-1)
            self.valid.append(have[seen])
            self.depth_err.append(np.abs(p[..., 2] - g[..., 2])[have])
            self.err3d.append(np.linalg.norm(p - g, axis=-1)[have])

    def summary(self, positions_file: str) -> dict:
        from s3tracker.eval.metrics import latency_summary, stir_summary

        out = {"disparity": self.disparity,
               "stir3d": stir_summary(self.distances, thresholds=STIR3D_THRESHOLDS),
               "stir3d_control": stir_summary(self.control, thresholds=STIR3D_THRESHOLDS),
               "stir3d_exact_truth": (stir_summary(self.exact, thresholds=STIR3D_THRESHOLDS)
                                      if self.exact and len(self.exact) == len(self.control) else None),
               "stir3d_fallbacks": self.fallbacks, "stir3d_unscored": self.unscored,
               "positions3d": positions_file,
               "stereo_ms": latency_summary(np.concatenate(self.stereo_ms), warmup=0) if self.stereo_ms else None}
        if self.valid:
            d, e, v = (np.concatenate(a) for a in (self.depth_err, self.err3d, self.valid))
            out["dense3d"] = {"depth_error_mm": {"median": float(np.median(d)), "mean": float(np.mean(d))} if d.size
                              else None,
                              "epe3d_mm": {"median": float(np.median(e)), "mean": float(np.mean(e))} if e.size else None,
                              "valid_share": float(v.mean()) if v.size else None, "n": int(d.size)}
        return out
