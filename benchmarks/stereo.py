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

`--surgt DIR` also writes every clip as a SurgT case under DIR (`write_case_from_stereo_clip`:
side-by-side video, calibration.yaml, a box per point and view from the exact truth) and
scores each stage there by SurgT's ground truth (`s3tracker evaluate DIR --3d`: 2-D error
and 3-D error over every frame a keypoint is visible in both views; a frame without a 3-D
position is a miss).

`--figures DIR` (default docs/) draws the first clip: stereo_overlay.png (its last frame,
left | right, each dense ground-truth point where s3 put it in both views, coloured by its
depth, joined by its epipolar match) and stereo_depth.png (depth against time of a few
points: truth, s3 and SGBM).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from s3tracker.cli import parse_size
from s3tracker.data.seeds import EVALUATION_START
from s3tracker.data.stir import find_stir_clips
from s3tracker.data.surgt import write_case_from_stereo_clip
from s3tracker.data.synthetic import make_dataset
from s3tracker.data.video import open_video
from s3tracker.eval.evaluate import evaluate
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
    root = Path(args.data or f"data/stereo_eval_{w}x{h}_{args.clips}x{args.frames}_seed{args.seed}")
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


def figures(folder: Path, clip, results: dict, n: int) -> None:
    """The overlay with both views and the depth-against-time plot of one clip."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from s3tracker.data.video import read_frames

    folder.mkdir(parents=True, exist_ok=True)
    gt = clip.dense_gt
    res = results["s3"]
    left, right = read_frames(clip.video)[-1], read_frames(clip.right_video)[-1]
    w = left.shape[1]
    img = np.hstack([left, right]).copy()
    xy, xr, z = res.tracks[-1, n:], res.tracks_right[-1, n:], res.points_3d[-1, n:, 2]
    ok = np.isfinite(z) & res.visible[-1, n:]
    cmap = plt.get_cmap("viridis")
    lo, hi = (np.nanpercentile(z[ok], [2, 98]) if ok.any() else (0.0, 1.0))
    for i in np.flatnonzero(ok):
        c = tuple(int(255 * v) for v in cmap(float(np.clip((z[i] - lo) / max(hi - lo, 1e-6), 0, 1)))[:3])
        a, b = (int(round(xy[i, 0])), int(round(xy[i, 1]))), (int(round(xr[i, 0])) + w, int(round(xr[i, 1])))
        cv2.line(img, a, b, c, 1, cv2.LINE_AA)
        for p in (a, b):
            cv2.circle(img, p, max(3, w // 200), c, -1, cv2.LINE_AA)
    fig, ax = plt.subplots(figsize=(12, 5.2))
    ax.imshow(img)
    ax.set_axis_off()
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(lo, hi))
    fig.colorbar(sm, ax=ax, fraction=0.025, label="depth (mm), s3")
    ax.set_title(f"{clip.name}, last frame: left | right, each point where s3 found it in both views")
    fig.tight_layout()
    fig.savefig(folder / "stereo_overlay.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    both = gt["visible"] & gt["visible_right"]
    pick = np.argsort(-both.sum(0))[:4]
    for k, i in enumerate(pick):
        col = f"C{k}"
        ax.plot(gt["points_3d"][:, i, 2], color=col, lw=2.5, alpha=0.35, label="truth" if k == 0 else None)
        ax.plot(results["s3"].points_3d[:, n + i, 2], color=col, lw=1.2, label="s3" if k == 0 else None)
        ax.plot(results["sgbm"].points_3d[:, n + i, 2], color=col, lw=1.0, ls="--", label="SGBM" if k == 0 else None)
    ax.set_xlabel("frame")
    ax.set_ylabel("depth Z (mm, left camera)")
    ax.set_title(f"{clip.name}: depth of 4 points against time (gaps: no valid disparity)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "stereo_depth.png", dpi=110)
    plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="stereo evaluation set (default data/stereo_eval_<W>x<H>_<clips>x<frames>_seed<seed>)")
    p.add_argument("--clips", type=int, default=8)
    p.add_argument("--frames", type=int, default=48)
    p.add_argument("--size", type=parse_size, default=(1280, 1024))
    p.add_argument("--seed", type=int, default=EVALUATION_START)
    p.add_argument("--points", type=int, default=48)
    p.add_argument("--tracker", default="s3", help="the 2-D tracker whose tracks both stages share")
    p.add_argument("--json", help="also write the figures here")
    p.add_argument("--surgt", metavar="DIR", help="also score the clips as SurgT cases written under DIR")
    p.add_argument("--figures", default="docs", help="folder for stereo_overlay.png and stereo_depth.png ('' = none)")
    args = p.parse_args()
    if args.seed < EVALUATION_START:
        p.error(f"evaluation seeds are >= {EVALUATION_START}")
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
        first = {}
        for s in STAGES:
            ev = evals[s]
            ev.tracker = ReplayTracker(res2d.tracks, res2d.visible)
            first[s] = ev.track(clip, open_video(clip.video), queries)
            ev.score(clip, first[s], len(start))
            errs[s].append(disparity_alone(clip, alone[s], stereo_pairs(open_video(clip.video),
                                                                         open_video(clip.right_video))[0]))
        if i == 0 and args.figures:
            figures(Path(args.figures), clip, first, len(start))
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
    e = out["stages"]["s3"]["stir3d_exact_truth"]
    if e is not None:
        print(f"| *exact 3-D truth (the ceiling)* | {e['delta_avg']:.3f} | {e['epe']:.2f} | | | | |")
    print("\nDisparity stage alone, at the ground-truth left positions of points visible in both views:\n")
    print("| disparity | median abs error (px) | within 0.5 px | over 2 px | valid |")
    print("|---|---|---|---|---|")
    for s in STAGES:
        a = out["stages"][s]["alone"]
        print(f"| {s} | {a['median_abs_px']:.3f} | {a['within_0_5px']:.1%} | {a['over_2px']:.1%} | {a['valid']:.1%} |")
    if args.surgt:
        out["surgt"] = surgt_table(Path(args.surgt), clips, args.tracker)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
    return 0


def surgt_table(folder: Path, clips, tracker: str) -> dict:
    """The clips as SurgT cases under folder (written once), each stage scored there by
    `evaluate --3d`; prints the table and returns the summaries."""
    for clip in clips:
        case = folder / clip.name.split("/")[0]
        if not (case / "info.yaml").is_file():
            write_case_from_stereo_clip(clip.seq_dir, case)
    print(f"\nThe same clips as SurgT cases ({folder}), 2-D tracks from {tracker}, scored by SurgT's ground truth "
          "(every frame a keypoint is visible in both views):\n")
    print("| disparity | 2-D error, mean (px) | 3-D error, mean / median (mm) | 3-D δavg (2-32 mm) | 3-D for |")
    print("|---|---|---|---|---|")
    results = {}
    for s in STAGES:
        r = evaluate(folder, tracker, folder / f"{tracker}_{s}.json", progress=False, three_d=True,
                     disparity=s)["surgt"]
        results[s] = r
        e3 = r["error_3d_mm"]
        print(f"| {s} | {r['error_2d_px']['mean']:.2f} | {e3['mean']:.2f} / {e3['median']:.2f} | "
              f"{r['delta_avg_3d']:.3f} | {r['coverage_3d']:.1%} |")
    return results


if __name__ == "__main__":
    sys.exit(main())
