"""Stereo 3-D benchmark: the learned disparity (s3) against OpenCV SGBM on the same 2-D tracks.

    .venv/bin/python benchmarks/stereo.py                       # 8 clips x 48 frames, 1280x1024
    .venv/bin/python benchmarks/stereo.py --clips 2 --frames 12 # a quick run

Makes the stereo evaluation set if it is not there (`s3tracker make-data --stereo` with
evaluation seeds >= 1000, into data/stereo_eval_<W>x<H>_<clips>x<frames>), tracks every clip
once in 2-D with `--tracker` (s3 by default; the STIR start points and the dense ground
truth's queries together, as `evaluate` does), then replays those 2-D tracks through each
disparity stage and prints, per stage:

1. the STIR 3-D protocol (delta_avg over 2-32 mm, end-point EPE in mm), the depth error
   (median |Z - Z_true|, mm) and the 3-D EPE (median |p - p_true|, mm) over every frame
   where a dense ground-truth point is visible in both views, and the share of those with a
   valid disparity;
2. the disparity stage alone, given the ground-truth left positions of points visible in
   both views: median |disparity error| px, share within 0.5 px, share over 2 px, valid share.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from s3tracker.cli import parse_size
from s3tracker.data.stir import find_stir_clips
from s3tracker.data.synthetic import make_dataset
from s3tracker.data.video import open_video
from s3tracker.eval.metrics import stir_clip_distances, stir_summary
from s3tracker.eval.stir3d import Stereo3D
from s3tracker.tracking import make_tracker
from s3tracker.tracking.base import Tracker
from s3tracker.tracking.stereo import make_disparity, stereo_pairs

STAGES = ("s3", "sgbm")


class ReplaySession:
    """What `StereoSession` needs of a 2-D session (`queries`, `step`), from tracks computed before."""

    def __init__(self, queries: np.ndarray, tracks: np.ndarray, visible: np.ndarray):
        self.queries, self.tracks, self.vis, self.t = queries, tracks, visible, 0

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = min(self.t, len(self.tracks) - 1)
        self.t += 1
        return self.tracks[t].copy(), self.vis[t].copy()


class ReplayTracker(Tracker):
    """Returns tracks (T, N, 2) and visibility (T, N) computed before, frame by frame."""

    name = "replay"

    def __init__(self, tracks: np.ndarray, visible: np.ndarray):
        self.tracks, self.visible = tracks, visible

    def online(self, queries: np.ndarray) -> ReplaySession:
        return ReplaySession(queries, self.tracks, self.visible)


def dataset(args) -> Path:
    w, h = args.size
    root = Path(args.data or f"data/stereo_eval_{w}x{h}_{args.clips}x{args.frames}")
    have = sorted(root.glob("synth_*/left/seq00")) if root.is_dir() else []
    if len(have) < args.clips:
        print(f"making {args.clips} stereo clips in {root} ...", file=sys.stderr)
        make_dataset(root, clips=args.clips, frames=args.frames, width=w, height=h, seed=args.seed,
                     points=args.points, progress=sys.stderr.isatty(), stereo=True)
    return root


def disparity_alone(clip, stage, tracker_pairs) -> np.ndarray:
    """Errors (K,) px of a stage at the ground-truth left positions (NaN where invalid)."""
    gt = clip.dense_gt
    stage.reset(gt["tracks"].shape[1])
    errs = []
    for t, (left, right) in enumerate(tracker_pairs):
        xy, both = gt["tracks"][t], gt["visible"][t] & gt["visible_right"][t]
        true = xy[:, 0] - gt["tracks_right"][t][:, 0]
        found = stage(left, right, xy.astype(np.float32), both)
        errs.append((found - true)[both])
    return np.concatenate(errs)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="stereo evaluation set (default data/stereo_eval_<W>x<H>_<clips>x<frames>)")
    p.add_argument("--clips", type=int, default=8)
    p.add_argument("--frames", type=int, default=48)
    p.add_argument("--size", type=parse_size, default=(1280, 1024))
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--points", type=int, default=48)
    p.add_argument("--tracker", default="s3", help="the 2-D tracker whose tracks both stages share")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args()
    if args.seed < 1000:
        p.error("evaluation seeds are >= 1000")
    root = dataset(args)
    clips = find_stir_clips(root)[:args.clips]
    tracker = make_tracker(args.tracker)
    evals = {s: Stereo3D(tracker, s) for s in STAGES}
    alone = {s: make_disparity(s, tracker) for s in STAGES}
    errs: dict[str, list[np.ndarray]] = {s: [] for s in STAGES}
    d2 = []
    t0 = time.time()
    for i, clip in enumerate(clips):
        video = open_video(clip.video)
        start = np.concatenate([np.zeros((len(clip.start_points), 1)), clip.start_points], 1)
        queries = np.concatenate([start, clip.dense_gt["queries"].astype(np.float64)])
        res2d = tracker.track(video, queries)
        d2.append(stir_clip_distances(res2d.tracks[-1, :len(start)], clip.end_points, width=video.width))
        for s in STAGES:
            ev = evals[s]
            ev.tracker = ReplayTracker(res2d.tracks, res2d.visible)
            ev.score(clip, ev.track(clip, open_video(clip.video), queries), len(start))
            errs[s].append(disparity_alone(clip, alone[s], stereo_pairs(open_video(clip.video),
                                                                         open_video(clip.right_video))[0]))
        print(f"clip {i + 1}/{len(clips)} done ({time.time() - t0:.0f} s)", file=sys.stderr)
    out = {"dataset": str(root), "tracker": args.tracker, "clips": len(clips),
           "stir2d_delta_avg": stir_summary(d2)["delta_avg"], "stages": {}}
    print(f"\n{len(clips)} clips of {root} ({args.size[0]}x{args.size[1]}), 2-D tracks from {args.tracker} "
          f"(STIR 2-D delta_avg {out['stir2d_delta_avg']:.3f}), shared by both disparity stages\n")
    print("| disparity | 3-D δavg | 3-D EPE, end points (mm) | depth error, median (mm) | 3-D error, median (mm) "
          "| valid 3-D | ms/frame (stereo) |")
    print("|---|---|---|---|---|---|---|")
    for s in STAGES:
        r = evals[s].summary("")
        d = r["dense3d"]
        e = np.concatenate(errs[s])
        f = e[np.isfinite(e)]
        r["alone"] = {"median_abs_px": float(np.median(np.abs(f))), "within_0_5px": float(np.mean(np.abs(f) <= 0.5)),
                      "over_2px": float(np.mean(np.abs(f) > 2)), "valid": float(np.mean(np.isfinite(e))),
                      "n": int(e.size)}
        out["stages"][s] = r
        print(f"| {s} | {r['stir3d']['delta_avg']:.3f} | {r['stir3d']['epe']:.2f} | "
              f"{d['depth_error_mm']['median']:.2f} | {d['epe3d_mm']['median']:.2f} | {d['valid_share']:.1%} | "
              f"{r['stereo_ms']['median']:.0f} |")
    c = out["stages"]["s3"]["stir3d_control"]
    print(f"| *control (start points)* | {c['delta_avg']:.3f} | {c['epe']:.2f} | | | | |")
    print("\nDisparity stage alone, at the ground-truth left positions of points visible in both views:\n")
    print("| disparity | median abs error (px) | within 0.5 px | over 2 px | valid |")
    print("|---|---|---|---|---|")
    for s in STAGES:
        a = out["stages"][s]["alone"]
        print(f"| {s} | {a['median_abs_px']:.3f} | {a['within_0_5px']:.1%} | {a['over_2px']:.1%} | {a['valid']:.1%} |")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
