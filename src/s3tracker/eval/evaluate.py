"""`s3tracker evaluate`: the STIR protocol over every clip of a dataset, plus TAP-Vid
metrics where a clip carries dense ground truth (`groundtruth.npz`), plus latency.

Each clip's video is streamed once: the STIR start points (frame 0) and, where present,
the dense ground truth's queries are tracked together. Output JSON:

    {"tracker": name, "n_clips": C,
     "stir": {"delta_avg", "acc": {"4", ...}, "epe", "n_points", ...},
     "stir_control": {... the zero-motion control, scored the same way ...},
     "stir_exact_truth": {... a perfect tracker: the dense ground truth's last frame, where
                          its queries are the start points (generated clips); else null ...},
     "tapvid": {"average_jaccard", "occlusion_accuracy", "delta_avg", ...} (or null),
     "latency_ms": {"median", "p95", "mean", "fps", "n_frames"},
     "positions": "<the STIRMetrics positions file>"}

NaN (a metric with nothing to average) is written as null.

With `three_d` (`evaluate --3d`) each clip is tracked in stereo (`s3tracker.tracking.stereo`,
disparity stage `disparity`) and the JSON adds the STIR 3-D protocol (`s3tracker.eval.stir3d`):
"stir3d", "stir3d_control" and "stir3d_exact_truth" (acc at 2-32 mm, delta_avg, epe in mm),
"dense3d" (depth error and 3-D EPE, mm, against `points_3d` where the clip has it),
"stereo_ms", and "positions3d", STIRMetrics' 3-D positions file OUT_positions3d.json.

A dataset of SurgT cases (folders with calibration.yaml and gt_rectified_*.yaml) is scored
by SurgT's ground truth instead (`s3tracker.eval.surgt`): {"tracker", "dataset", "protocol":
"surgt", "n_cases", "surgt": {2-D error and acc; with --3d the 3-D error (mm), acc at 2-32 mm
and coverage}, "cases": {case: its own summary}, "latency_ms"} (and "disparity", "stereo_ms"
with --3d).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from s3tracker.data.stir import find_stir_clips, write_positions_json
from s3tracker.data.video import open_video
from s3tracker.errors import atomic_output, check_writable
from s3tracker.eval.metrics import (latency_summary, mean_metrics, stir_clip_distances,
                                    stir_control_distances, stir_summary, tapvid_metrics)
from s3tracker.tracking import make_tracker

WARMUP_FRAMES = 5


def _clean(obj):
    """Replace NaN/inf floats by None, recursively, so the JSON is strict."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def _after_warmup(latency_ms: np.ndarray) -> np.ndarray:
    """A clip's per-frame latencies without its first WARMUP_FRAMES (all of them when the
    clip is no longer than that)."""
    return latency_ms[WARMUP_FRAMES:] if len(latency_ms) > WARMUP_FRAMES else latency_ms


def positions_path(json_path: str | Path) -> Path:
    """The positions file written beside OUT.json: OUT_positions.json."""
    p = Path(json_path)
    return p.with_name(p.stem + "_positions.json")


def positions3d_path(json_path: str | Path) -> Path:
    """The 3-D positions file written beside OUT.json by --3d: OUT_positions3d.json."""
    p = Path(json_path)
    return p.with_name(p.stem + "_positions3d.json")


def evaluate(dataset: str | Path, tracker_name: str, json_path: str | Path, tracker_options: dict | None = None,
             max_clips: int | None = None, progress: bool = True, three_d: bool = False,
             disparity: str = "s3") -> dict:
    """Run one tracker over every STIR clip (or SurgT case) under `dataset`; write and return
    the results. `three_d`: stereo tracking and the STIR 3-D protocol too (disparity stage
    `disparity`); SurgT's 3-D error for SurgT cases."""
    from s3tracker.eval.surgt import find_surgt_cases

    if Path(dataset).is_dir() and (cases := find_surgt_cases(dataset)):
        return evaluate_surgt(cases[:max_clips], tracker_name, json_path, tracker_options, progress, three_d,
                              disparity, dataset)
    clips = find_stir_clips(dataset)[:max_clips]
    tracker = make_tracker(tracker_name, **(tracker_options or {}))
    stereo = None
    if three_d:
        from s3tracker.eval.stir3d import Stereo3D

        for clip in clips:             # refuse a clip without a right view before loading networks
            Stereo3D.check(clip)
        stereo = Stereo3D(tracker, disparity, (tracker_options or {}).get("device", "cpu"))
    for out in (json_path, positions_path(json_path)) + ((positions3d_path(json_path),) if three_d else ()):
        check_writable(out)           # fail before the long work if an output cannot be written
    distances, control, exact, tapvid, latencies, positions = [], [], [], [], [], {}
    for clip in tqdm(clips, desc=f"evaluate[{tracker_name}]", unit="clip", disable=not progress):
        video = open_video(clip.video)
        start = np.concatenate([np.zeros((len(clip.start_points), 1)), clip.start_points], axis=1)
        queries = [start]
        if clip.dense_gt is not None:
            queries.append(np.asarray(clip.dense_gt["queries"], dtype=np.float64))
        if stereo is None:
            result = tracker.track(video, np.concatenate(queries), progress=progress)
        else:
            result = stereo.track(clip, video, np.concatenate(queries), progress=progress)
        n = len(start)
        if stereo is not None:
            stereo.score(clip, result, n)
        pred_end = result.tracks[-1, :n]
        distances.append(stir_clip_distances(pred_end, clip.end_points, width=video.width))
        control.append(stir_control_distances(clip.start_points, clip.end_points, width=video.width))
        if clip.dense_gt_tracks_start_points():
            exact.append(stir_clip_distances(clip.dense_gt["tracks"][-1], clip.end_points, width=video.width))
        positions[str(clip.seq_dir)] = pred_end
        if clip.dense_gt is not None:
            gt = clip.dense_gt
            t = min(len(result.tracks), len(gt["tracks"]))
            tapvid.append(tapvid_metrics(gt["queries"], gt["tracks"][:t], gt["visible"][:t],
                                         result.tracks[:t, n:], result.visible[:t, n:], video.width, video.height))
        latencies.append(_after_warmup(result.latency_ms))
    summary = {
        "tracker": tracker_name,
        "dataset": str(dataset),
        "n_clips": len(clips),
        "stir": stir_summary(distances),
        "stir_control": stir_summary(control),
        "stir_exact_truth": stir_summary(exact) if len(exact) == len(clips) else None,
        "tapvid": mean_metrics(tapvid) if tapvid else None,
        "latency_ms": latency_summary(np.concatenate(latencies), warmup=0),
        "positions": str(positions_path(json_path)),
    }
    if stereo is not None:
        from s3tracker.eval.stir3d import write_positions_3d

        summary.update(stereo.summary(str(positions3d_path(json_path))))
        write_positions_3d(positions3d_path(json_path), stereo.positions)
    write_positions_json(positions_path(json_path), positions)
    with atomic_output(json_path) as tmp:
        tmp.write_text(json.dumps(_clean(summary), indent=2))
    stir = summary["stir"]
    print(f"{tracker_name}: STIR delta_avg {stir['delta_avg']:.3f}, EPE {stir['epe']:.2f} px "
          f"over {stir['n_points']} points in {len(clips)} clips -> {json_path}")
    if stereo is not None:
        s3d = summary["stir3d"]
        print(f"{tracker_name} + {disparity} disparity: STIR 3-D delta_avg {s3d['delta_avg']:.3f}, "
              f"EPE {s3d['epe']:.2f} mm over {s3d['n_points']} points")
    return summary


def evaluate_surgt(cases: list[Path], tracker_name: str, json_path: str | Path, tracker_options: dict | None = None,
                   progress: bool = True, three_d: bool = False, disparity: str = "s3",
                   dataset: str | Path | None = None) -> dict:
    """SurgT cases (folders) scored by their ground truth (`s3tracker.eval.surgt`); write and
    return the results. `three_d`: stereo tracking (disparity stage `disparity`) and the
    3-D error too."""
    from s3tracker.data.surgt import read_surgt
    from s3tracker.eval.surgt import case_errors, surgt_summary, surgt_truth
    from s3tracker.tracking.stereo import StereoTracker, make_disparity, open_stereo

    tracker = make_tracker(tracker_name, **(tracker_options or {}))
    stage = make_disparity(disparity, tracker, (tracker_options or {}).get("device", "cpu")) if three_d else None
    check_writable(json_path)
    e2s, e3s, widths, latencies, stereo_ms, per_case = [], [], [], [], [], {}
    for case_dir in tqdm(cases, desc=f"evaluate[{tracker_name}]", unit="case", disable=not progress):
        src = open_stereo(case_dir)
        truth = surgt_truth(read_surgt(case_dir), src.rect)
        if stage is None:
            result = tracker.track((left for left, _ in src.pairs()), truth.queries, progress=progress)
            e2, e3 = case_errors(truth, result.tracks)
        else:
            result = StereoTracker(tracker, src.rect, stage).track(src.pairs(), truth.queries, total=src.length,
                                                                   progress=progress)
            e2, e3 = case_errors(truth, result.tracks, result.points_3d)     # NaN where hidden
            e3s.append(e3)
            stereo_ms.append(result.stereo_ms)
        e2s.append(e2)
        widths.append(src.width)
        latencies.append(_after_warmup(result.latency_ms))
        per_case[str(case_dir)] = surgt_summary([e2], None if stage is None else [e3], [src.width])
    summary = {"tracker": tracker_name, "dataset": str(dataset if dataset is not None else cases[0].parent),
               "protocol": "surgt", "n_cases": len(cases),
               "surgt": surgt_summary(e2s, None if stage is None else e3s, widths), "cases": per_case,
               "latency_ms": latency_summary(np.concatenate(latencies), warmup=0)}
    if stage is not None:
        summary.update(disparity=disparity, stereo_ms=latency_summary(np.concatenate(stereo_ms), warmup=0))
    with atomic_output(json_path) as tmp:
        tmp.write_text(json.dumps(_clean(summary), indent=2))
    s = summary["surgt"]
    who = tracker_name if stage is None else f"{tracker_name} + {disparity} disparity"
    line = (f"{who}: SurgT 2-D error {_fmt(s['error_2d_px'])} px, delta_avg {s['delta_avg_2d']:.3f} "
            f"over {s['n_scored']} keypoint-frames in {len(cases)} cases")
    if stage is not None:
        line += (f"; 3-D error {_fmt(s['error_3d_mm'])} mm, delta_avg {s['delta_avg_3d']:.3f}, "
                 f"3-D for {s['coverage_3d']:.0%}")
    print(line + f" -> {json_path}")
    return summary


def _fmt(stats: dict | None) -> str:
    """'mean (median m)' of an error summary, or 'n/a'."""
    return "n/a" if stats is None else f"{stats['mean']:.2f} (median {stats['median']:.2f})"
