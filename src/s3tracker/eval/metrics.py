"""Point-tracking metrics: STIR protocol, TAP-Vid metrics, latency summary. Pure numpy.

Arrays (CoTracker's conventions; T frames, N query points, M ground-truth end points):

STIR protocol (Schmidt et al. 2024, STIRMetrics):
  pred_end:   (N, 2) float, x/y pixels. The tracker's position at the clip's last frame
              for each start point (tattoo centre of ``icgstartseg.png``).
  gt_end:     (M, 2) float, x/y pixels. Ground-truth end centres (``icgendseg.png``).
              Start and end sets are NOT in correspondence and M may differ from N.
  start:      (N, 2) float, x/y pixels. The start points; scoring them as predictions is
              the zero-motion "control".
  distances:  (N,) float64, pixels AT 1280 px WIDTH. Distance from each prediction to its
              nearest ground-truth end point. Resolution handling: the thresholds
              (4, 8, 16, 32, 64) px are defined for 1280x1024, so distances measured on a
              clip of width W are multiplied by 1280 / W (equivalent to thresholds
              tau * W / 1280); EPE is therefore also reported in 1280-scale pixels.
              A clip with M == 0 (or N == 0) yields an empty (0,) array: it contributes
              no distances to the pooled accuracies and is left out of the EPE average
              (it is not counted in ``n_clips``; see ``n_clips_empty``).

TAP-Vid metrics (Doersch et al. 2022, tapnet's ``compute_tapvid_metrics``), one video:
  queries:      (N, 3) float, (t, x, y): query frame index (rounded to the nearest
                integer) and x/y pixels in the video's own resolution (width, height).
  gt_tracks:    (T, N, 2) float, x/y pixels, ground truth for each query's track.
  gt_visible:   (T, N) bool, True where the ground-truth point is visible.
  pred_tracks:  (T, N, 2) float, x/y pixels, predicted positions.
  pred_visible: (T, N) bool, True where the tracker says the point is visible.
  eval_mask:    (T, N) bool, frames that are scored for each query: 'first' = frames
                strictly after the query frame; 'strided' = every frame except the
                query frame.
  Coordinates are rescaled to 256x256 (x * 256 / width, y * 256 / height) before
  distances are compared with the thresholds (1, 2, 4, 8, 16) px. Position accuracy
  counts d < thr (strictly below); tapnet's per-video metrics are means over all
  evaluated (point, frame) pairs of that video; several videos are pooled by averaging
  the per-video values (``mean_metrics``).

Latency:
  latency_ms: (T,) float, per-frame wall time in milliseconds, in frame order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

__all__ = [
    "STIR_THRESHOLDS",
    "STIR_REFERENCE_WIDTH",
    "TAPVID_THRESHOLDS",
    "TAPVID_SIZE",
    "nearest_distances",
    "StirClipScore",
    "stir_clip_distances",
    "stir_clip_score",
    "stir_control_distances",
    "stir_summary",
    "evaluation_mask",
    "tapvid_metrics",
    "mean_metrics",
    "sample_queries",
    "latency_summary",
]

STIR_THRESHOLDS: tuple[int, ...] = (4, 8, 16, 32, 64)
STIR_REFERENCE_WIDTH: int = 1280
TAPVID_THRESHOLDS: tuple[int, ...] = (1, 2, 4, 8, 16)
TAPVID_SIZE: int = 256


def _points(a: np.ndarray, name: str) -> np.ndarray:
    """Return ``a`` as a float64 (K, 2) array; an empty input becomes (0, 2)."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (K, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    return arr


# ----------------------------------------------------------------------------- STIR


def nearest_distances(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Euclidean distance from each ``pred`` point (N, 2) to its nearest ``gt`` point (M, 2).

    Returns (N,) float64 in the inputs' units; an empty (0,) array when M == 0 or N == 0.
    """
    p = _points(pred, "pred")
    g = _points(gt, "gt")
    if len(p) == 0 or len(g) == 0:
        return np.zeros(0, dtype=np.float64)
    diff = p[:, None, :] - g[None, :, :]  # (N, M, 2)
    return np.sqrt(np.min(np.sum(diff * diff, axis=-1), axis=1))


def stir_clip_distances(
    pred_end: np.ndarray, gt_end: np.ndarray, width: float = STIR_REFERENCE_WIDTH
) -> np.ndarray:
    """Nearest-end-point distances (N,) of one clip, in pixels at 1280 px width.

    ``pred_end`` (N, 2) and ``gt_end`` (M, 2) are x/y pixels of a clip ``width`` px wide;
    distances are multiplied by 1280 / width. Empty (0,) when M == 0 or N == 0.
    """
    if not np.isfinite(width) or width <= 0:
        raise ValueError(f"width must be positive, got {width}")
    return nearest_distances(pred_end, gt_end) * (STIR_REFERENCE_WIDTH / float(width))


def stir_control_distances(
    start: np.ndarray, gt_end: np.ndarray, width: float = STIR_REFERENCE_WIDTH
) -> np.ndarray:
    """Zero-motion control: the start points (N, 2) scored as if they were predictions."""
    return stir_clip_distances(start, gt_end, width)


@dataclass(frozen=True)
class StirClipScore:
    """STIR score of one clip.

    distances: (N,) float64, nearest-end-point distance of each prediction, pixels at
    1280 px width (empty when the clip has no ground-truth end points).
    n_pred: N, number of predicted end points. n_gt: M, number of ground-truth end points.
    """

    distances: np.ndarray
    n_pred: int
    n_gt: int

    @property
    def epe(self) -> float:
        """Mean distance of this clip (1280-scale px); NaN when it has no distances."""
        return float(np.mean(self.distances)) if self.distances.size else float("nan")


def stir_clip_score(
    pred_end: np.ndarray, gt_end: np.ndarray, width: float = STIR_REFERENCE_WIDTH
) -> StirClipScore:
    """Score one clip: predictions (N, 2) against ground-truth end points (M, 2)."""
    d = stir_clip_distances(pred_end, gt_end, width)
    return StirClipScore(
        distances=d, n_pred=len(_points(pred_end, "pred_end")), n_gt=len(_points(gt_end, "gt_end"))
    )


def stir_summary(
    per_clip_distances: Sequence[np.ndarray | StirClipScore],
    thresholds: Iterable[float] = STIR_THRESHOLDS,
) -> dict:
    """Pool STIR distances over clips.

    ``per_clip_distances``: one (N_c,) array (1280-scale px, e.g. from
    ``stir_clip_distances``) or ``StirClipScore`` per clip.

    Returns a JSON-ready dict:
      "acc": {"4": float, "8": ..., "64": ...} share of pooled distances with d <= tau
             (ties count as correct); keys are the thresholds as strings;
      "delta_avg": mean of the accuracies;
      "epe": mean over clips of each clip's mean distance (clips without distances are
             skipped);
      "n_points": number of pooled distances; "n_clips": clips with >= 1 distance;
      "n_clips_empty": clips that contributed nothing (no ground truth or no prediction).
    With no distances at all, accuracies, delta_avg and epe are NaN.
    """
    arrays = []
    for c in per_clip_distances:
        d = c.distances if isinstance(c, StirClipScore) else c
        d = np.asarray(d, dtype=np.float64).reshape(-1)
        if d.size and not np.all(np.isfinite(d)):
            raise ValueError("distances contain non-finite values")
        arrays.append(d)
    nonempty = [d for d in arrays if d.size]
    pooled = np.concatenate(nonempty) if nonempty else np.zeros(0, dtype=np.float64)
    thr = list(thresholds)
    acc: dict[str, float] = {}
    for tau in thr:
        key = str(int(tau)) if float(tau).is_integer() else str(tau)
        acc[key] = float(np.mean(pooled <= tau)) if pooled.size else float("nan")
    vals = list(acc.values())
    return {
        "acc": acc,
        "delta_avg": float(np.mean(vals)) if pooled.size and vals else float("nan"),
        "epe": float(np.mean([d.mean() for d in nonempty])) if nonempty else float("nan"),
        "n_points": int(pooled.size),
        "n_clips": len(nonempty),
        "n_clips_empty": len(arrays) - len(nonempty),
    }


# -------------------------------------------------------------------------- TAP-Vid


def _query_frames(queries: np.ndarray, num_frames: int) -> np.ndarray:
    q = np.asarray(queries, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"queries must have shape (N, 3) as (t, x, y), got {q.shape}")
    t = np.round(q[:, 0]).astype(np.int64)
    if np.any(t < 0) or np.any(t >= num_frames):
        raise ValueError(f"query frame outside [0, {num_frames})")
    return t


def evaluation_mask(queries: np.ndarray, num_frames: int, query_mode: str = "first") -> np.ndarray:
    """(T, N) bool mask of scored frames for queries (N, 3) (t, x, y).

    'first': frames strictly after each query's frame; 'strided': every frame except the
    query frame.
    """
    t = _query_frames(queries, num_frames)
    frames = np.arange(num_frames)[:, None]  # (T, 1)
    if query_mode == "first":
        return frames > t[None, :]
    if query_mode == "strided":
        return frames != t[None, :]
    raise ValueError(f"query_mode must be 'first' or 'strided', got {query_mode!r}")


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den > 0 else float("nan")


def tapvid_metrics(
    queries: np.ndarray,
    gt_tracks: np.ndarray,
    gt_visible: np.ndarray,
    pred_tracks: np.ndarray,
    pred_visible: np.ndarray | None,
    width: float,
    height: float,
    query_mode: str = "first",
    thresholds: Iterable[float] = TAPVID_THRESHOLDS,
) -> dict[str, float]:
    """TAP-Vid metrics of one video (shapes in the module docstring).

    Coordinates are rescaled from (width, height) to 256x256 before distances are taken.
    ``pred_visible=None`` means the tracker predicts every point visible everywhere.

    Returns floats keyed:
      "occlusion_accuracy": share of evaluated (point, frame) pairs with
        pred_visible == gt_visible;
      "pts_within_{thr}": share of evaluated, gt-visible pairs with distance < thr;
      "jaccard_{thr}": TP / (TP + FP + FN), TP = gt vis & pred vis & within,
        FP = pred vis & (gt occluded | not within), FN = gt vis & (pred occluded | not within);
      "average_jaccard", "average_pts_within_thresh" (= "delta_avg"): means over thresholds.
    Threshold keys use ``int(thr)`` when integral ("pts_within_1", ...). A ratio with a
    zero denominator is NaN (as tapnet's division would give).
    """
    gt_tracks = np.asarray(gt_tracks, dtype=np.float64)
    pred_tracks = np.asarray(pred_tracks, dtype=np.float64)
    if gt_tracks.ndim != 3 or gt_tracks.shape[2] != 2:
        raise ValueError(f"gt_tracks must have shape (T, N, 2), got {gt_tracks.shape}")
    if pred_tracks.shape != gt_tracks.shape:
        raise ValueError(f"pred_tracks {pred_tracks.shape} != gt_tracks {gt_tracks.shape}")
    num_frames, n = gt_tracks.shape[:2]
    gt_vis = np.asarray(gt_visible, dtype=bool)
    pred_vis = (
        np.ones((num_frames, n), dtype=bool)
        if pred_visible is None
        else np.asarray(pred_visible, dtype=bool)
    )
    for name, v in (("gt_visible", gt_vis), ("pred_visible", pred_vis)):
        if v.shape != (num_frames, n):
            raise ValueError(f"{name} must have shape {(num_frames, n)}, got {v.shape}")
    if np.asarray(queries).shape[0:1] != (n,):
        raise ValueError(f"queries must have {n} rows, got {np.asarray(queries).shape}")
    if not (width > 0 and height > 0):
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    mask = evaluation_mask(queries, num_frames, query_mode)

    scale = np.array([TAPVID_SIZE / float(width), TAPVID_SIZE / float(height)])
    diff = (pred_tracks - gt_tracks) * scale
    sq_dist = np.sum(diff * diff, axis=-1)  # (T, N), in 256x256 pixels^2
    # Occluded ground truth may carry junk coordinates (NaN): they never count as within.
    sq_dist = np.where(np.isfinite(sq_dist), sq_dist, np.inf)

    out: dict[str, float] = {
        "occlusion_accuracy": _ratio(np.sum((pred_vis == gt_vis) & mask), np.sum(mask))
    }
    gt_pos = gt_vis & mask
    pos_acc, jac = [], []
    for thr in thresholds:
        key = str(int(thr)) if float(thr).is_integer() else str(thr)
        within = sq_dist < float(thr) ** 2
        tp = np.sum(gt_vis & pred_vis & within & mask)
        fp = np.sum(pred_vis & (~gt_vis | ~within) & mask)
        fn = np.sum(gt_vis & (~pred_vis | ~within) & mask)
        out[f"pts_within_{key}"] = _ratio(np.sum(within & gt_pos), np.sum(gt_pos))
        out[f"jaccard_{key}"] = _ratio(tp, tp + fp + fn)
        pos_acc.append(out[f"pts_within_{key}"])
        jac.append(out[f"jaccard_{key}"])
    out["average_jaccard"] = float(np.mean(jac)) if jac else float("nan")
    out["average_pts_within_thresh"] = float(np.mean(pos_acc)) if pos_acc else float("nan")
    out["delta_avg"] = out["average_pts_within_thresh"]
    return out


def mean_metrics(per_video: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Pool per-video metric dicts by averaging each key over videos (tapnet's way).

    Each video weighs the same regardless of its number of points or frames. NaN values
    (a video with nothing to score for that metric) are skipped; a key that is NaN in
    every video stays NaN. Keys are those of the first dict.
    """
    if not per_video:
        return {}
    out: dict[str, float] = {}
    for key in per_video[0]:
        vals = np.array([float(m[key]) for m in per_video], dtype=np.float64)
        finite = vals[~np.isnan(vals)]
        out[key] = float(np.mean(finite)) if finite.size else float("nan")
    return out


def sample_queries(
    gt_tracks: np.ndarray, gt_visible: np.ndarray, mode: str = "first", stride: int = 5
) -> tuple[np.ndarray, np.ndarray]:
    """Build queries from dense ground truth (T, N, 2) / (T, N).

    'first': one query per track at its first visible frame (never-visible tracks are
    dropped). 'strided': at frames 0, stride, 2*stride, ..., one query for every point
    visible there, ordered by frame then track.
    Returns queries (Q, 3) float64 (t, x, y) and track_index (Q,) int64 into N; score with
    ``gt_tracks[:, track_index]`` and ``gt_visible[:, track_index]``.
    """
    tracks = np.asarray(gt_tracks, dtype=np.float64)
    vis = np.asarray(gt_visible, dtype=bool)
    if tracks.ndim != 3 or tracks.shape[2] != 2 or vis.shape != tracks.shape[:2]:
        raise ValueError(
            f"need gt_tracks (T, N, 2) and gt_visible (T, N), got {tracks.shape}, {vis.shape}"
        )
    if mode == "first":
        idx = np.nonzero(vis.any(axis=0))[0]
        frames = np.argmax(vis[:, idx], axis=0)
    elif mode == "strided":
        if int(stride) < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        sub = vis[:: int(stride)]
        f, idx = np.nonzero(sub)  # row-major: by frame, then track
        frames = f * int(stride)
    else:
        raise ValueError(f"mode must be 'first' or 'strided', got {mode!r}")
    xy = tracks[frames, idx]
    queries = np.concatenate([frames[:, None].astype(np.float64), xy.reshape(-1, 2)], axis=1)
    return queries.reshape(-1, 3), idx.astype(np.int64)


# -------------------------------------------------------------------------- latency


def latency_summary(latency_ms: np.ndarray, warmup: int = 5) -> dict:
    """Summarise per-frame latency (T,) ms after skipping the first ``warmup`` frames.

    If T < warmup + 1 every frame is used. Returns {"median", "p95", "p99", "mean"} in ms,
    "stir_score" = (P99 + P95 + mean) / 3 ms (the STIR challenge admits a method below 200 ms
    on its GPU), "fps" = 1000 / median, "n_frames" used and "warmup" frames actually
    skipped. Empty input gives NaN statistics and n_frames 0.
    """
    lat = np.asarray(latency_ms, dtype=np.float64).reshape(-1)
    if warmup < 0:
        raise ValueError(f"warmup must be >= 0, got {warmup}")
    skip = int(warmup) if lat.size >= warmup + 1 else 0
    used = lat[skip:]
    if used.size == 0:
        nan = float("nan")
        return {"median": nan, "p95": nan, "p99": nan, "mean": nan, "stir_score": nan, "fps": nan, "n_frames": 0,
                "warmup": 0}
    median = float(np.median(used))
    p95, p99, mean = (float(np.percentile(used, 95)), float(np.percentile(used, 99)), float(np.mean(used)))
    return {
        "median": median,
        "p95": p95,
        "p99": p99,
        "mean": mean,
        "stir_score": (p99 + p95 + mean) / 3,
        "fps": 1000.0 / median if median > 0 else float("inf"),
        "n_frames": int(used.size),
        "warmup": skip,
    }
