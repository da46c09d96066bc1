"""How the s3 tracker's defaults were chosen: sweeps on validation clips.

    .venv/bin/python benchmarks/tune_visibility.py                 # 6 clips, seeds 900-905, 1280x1024
    .venv/bin/python benchmarks/tune_visibility.py --sweep fine    # the fine stage's settings
    .venv/bin/python benchmarks/tune_visibility.py --sweep support # neighbour support's settings
    .venv/bin/python benchmarks/tune_visibility.py --clips 2 --size 320x256 --frames 12
    .venv/bin/python benchmarks/tune_visibility.py --first 906 --only "s3 (defaults)"
    .venv/bin/python benchmarks/tune_visibility.py --only "s3 (defaults)" --without specular

Clips are rendered in memory with `render_clip` from the validation seeds (900..), never
from the evaluation seeds (>= 1000) that the README's table uses, and go through H.264 at
the quality `make-data` writes each seed at (`disk_crf`, CRF 23-28) as the evaluation
clips do (`--raw`: not; the defaults until 2026-12-17 were chosen on raw clips). Each row
runs the whole clip set through one tracker setting and prints TAP-Vid occlusion accuracy
(OA), average Jaccard (AJ), delta_avg and STIR delta_avg of the end positions, as a
Markdown table. The rows: `lk` and `s3-novis` (the bars to beat), the `s3` defaults, each
signal alone, no rollback (`max_anchors=0`), re-detection from the query frame off, on
every frame, for hidden points only, or with a looser consensus, and the thresholds on
either side of the defaults. `--sweep fine`: the fine stage's forward-backward threshold,
its references (a milestone every 4, 8, 16 frames; the chained reference moved on every
frame or only after 4 or 8 samples of motion, against the default 2), the fine stage's
low-pass off or doubled, and refinement on/off.
`--sweep decision`: the reported flag's parts added one at a time from the decision
before 2026-12-18 (`docs/visibility_real.md`), then its recent look (`appearance_lag`) and
its way back (`refind_frames`) on either side of the default, and the look that outweighs
a failed cycle check (`override_threshold`) at 0.8 and at 0.97 (the bar before 2026-12-19).
`--sweep instruments` (with `--instrument-points`; seeds 904-911 are the first eight with an
instrument in view at frame 0): each point's own track (`own_track`, on by default) off and
its bars (`own_frames`, `own_similarity`, `own_look`, `own_cycle`, `own_beats_track`) on
either side, a point whose own track won not moving on its own afterwards (`own_moves`),
keeping a point's own match against its neighbours' motion (`own_after`), and neighbours
weighed by how alike their moves have been (`motion_tau`, `motion_memory`) or their colours
at their queries (`colour_sigma`), scored on the
instrument points apart.
`--sweep support`: neighbour support off, the velocity guess, the slip check off or at 2
samples, and sigma. `--without`: the clips rendered without some nuisances (a diagnosis:
which of them costs the accuracy); `--fine-checkpoint`: other fine-stage weights for the
s3 rows.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from s3tracker.cli import parse_size
from s3tracker.data.seeds import VALIDATION
from s3tracker.data.synthetic import NUISANCES, disk_crf, instrument_points, render_clip
from s3tracker.eval.metrics import mean_metrics, stir_clip_distances, stir_summary, tapvid_metrics
from s3tracker.tracking import make_tracker

SETTINGS: list[tuple[str, str, dict]] = [
    ("lk", "lk", {}),
    ("s3-novis", "s3-novis", {}),
    ("s3 (defaults)", "s3", {}),
    ("cycle check only", "s3", {"classifier": False}),
    ("classifier only", "s3", {"fine_threshold": float("inf")}),
    ("no rollback", "s3", {"max_anchors": 0}),
    ("forward-backward 1 sample", "s3", {"fine_threshold": 1.0}),
    ("forward-backward 4 samples", "s3", {"fine_threshold": 4.0}),
    ("classifier 0.3", "s3", {"classifier_threshold": 0.3}),
    ("classifier 0.8", "s3", {"classifier_threshold": 0.8}),
    ("re-find 0.5 (no hysteresis)", "s3", {"refind_threshold": 0.5}),
    ("re-find 0.9", "s3", {"refind_threshold": 0.9}),
    ("re-find 0.99", "s3", {"refind_threshold": 0.99}),
    ("re-find every frame", "s3", {"refind_every": 1}),
    ("4 anchors", "s3", {"max_anchors": 4}),
    ("no re-detection", "s3", {"redetect_every": 0}),
    ("re-detection every frame", "s3", {"redetect_every": 1}),
    ("consensus within 0.5 node", "s3", {"consensus_tolerance": 0.5}),
    ("consensus share 0.3", "s3", {"consensus_share": 0.3}),
    ("re-detection of hidden points only", "s3", {"redetect_visible": False}),
]

FINE_SETTINGS: list[tuple[str, str, dict]] = [
    ("lk", "lk", {}),
    ("s3 (defaults)", "s3", {}),
    ("s3-lk (with the Lucas-Kanade polish)", "s3-lk", {}),
    ("fine FB 1 sample", "s3", {"fine_threshold": 1.0}),
    ("fine FB 4 samples", "s3", {"fine_threshold": 4.0}),
    ("fine FB 8 samples", "s3", {"fine_threshold": 8.0}),
    ("chained only", "s3", {"references": "chain"}),
    ("direct only", "s3", {"references": "direct"}),
    ("milestone every 4 frames", "s3", {"milestone_every": 4}),
    ("milestone every 8 frames", "s3", {"milestone_every": 8}),
    ("milestone every 16 frames", "s3", {"milestone_every": 16}),
    ("no re-centred read", "s3", {"recentre": False}),
    ("chained reference moved every frame", "s3", {"chain_step": 0.0}),
    ("chained reference moved after 4 samples", "s3", {"chain_step": 4.0}),
    ("chained reference moved after 8 samples", "s3", {"chain_step": 8.0}),
    ("fine stage's frame not low-passed", "s3", {"antialias": 0.0}),
    ("fine stage's frame low-passed twice as much", "s3", {"antialias": 2.0}),
]

SUPPORT_SETTINGS: list[tuple[str, str, dict]] = [
    ("s3 (defaults)", "s3", {}),
    ("no neighbour support", "s3", {"support": False}),
    ("velocity guess", "s3", {"guess": "velocity"}),
    ("no slip check", "s3", {"slip_threshold": 0.0}),
    ("slip 2 samples", "s3", {"slip_threshold": 2.0}),
    ("sigma 0.1", "s3", {"support_sigma": 0.1}),
    ("sigma 0.3", "s3", {"support_sigma": 0.3}),
    ("sigma 0.5", "s3", {"support_sigma": 0.5}),
]

DECISION_SETTINGS: list[tuple[str, str, dict]] = [
    ("s3 (defaults)", "s3", {}),
    ("before: the query patch only, 0.97 to come back", "s3",
     {"appearance_lag": 0, "refind_frames": 0, "cycle_override": False}),
    ("+ back after 3 frames seen", "s3", {"appearance_lag": 0, "cycle_override": False}),
    ("+ a recent look 8-16 frames old", "s3", {"cycle_override": False}),
    ("recent look 1-2 frames old", "s3", {"appearance_lag": 1, "cycle_override": False}),
    ("recent look 16-32 frames old", "s3", {"appearance_lag": 16, "cycle_override": False}),
    ("back only at the re-find bar", "s3", {"refind_frames": 0, "cycle_override": False}),
    ("back after 2 frames seen", "s3", {"refind_frames": 2, "cycle_override": False}),
    ("back after 5 frames seen", "s3", {"refind_frames": 5, "cycle_override": False}),
    ("a look at 0.97 outweighs the cycle check (before 2026-12-19)", "s3", {"override_threshold": 0.97}),
    ("a look at 0.8 outweighs the cycle check", "s3", {"override_threshold": 0.8}),
    ("recent look kept at 0.9", "s3", {"recent_threshold": 0.9}),
    ("recent look kept at 0.8", "s3", {"recent_threshold": 0.8}),
    ("recent look kept at 0.97 (before 2026-12-20)", "s3", {"recent_threshold": 0.97}),
]
INSTRUMENT_SETTINGS: list[tuple[str, str, dict]] = [
    ("lk", "lk", {}),
    ("s3 (defaults)", "s3", {}),
    ("no neighbour support", "s3", {"support": False}),
    ("no slip check", "s3", {"slip_threshold": 0.0}),
    ("support by distance only", "s3", {"motion_tau": 0.0}),
    ("own motion after 2 slips", "s3", {"own_after": 2}),
    ("own motion after 3 slips", "s3", {"own_after": 3}),
    ("own motion after 5 slips", "s3", {"own_after": 5}),
    ("alike motion, tau 0.5", "s3", {"motion_tau": 0.5}),
    ("alike motion, tau 1", "s3", {"motion_tau": 1.0}),
    ("alike motion, tau 2", "s3", {"motion_tau": 2.0}),
    ("alike motion, tau 2.5", "s3", {"motion_tau": 2.5}),
    ("alike motion, tau 3", "s3", {"motion_tau": 3.0}),
    ("alike motion, tau 4", "s3", {"motion_tau": 4.0}),
    ("alike motion, tau 6", "s3", {"motion_tau": 6.0}),
    ("alike motion, tau 4, memory 4", "s3", {"motion_tau": 4.0, "motion_memory": 4}),
    ("alike motion, tau 4, memory 16", "s3", {"motion_tau": 4.0, "motion_memory": 16}),
    ("alike colour, sigma 5", "s3", {"colour_sigma": 5.0}),
    ("alike colour, sigma 10", "s3", {"colour_sigma": 10.0}),
    ("alike colour, sigma 20", "s3", {"colour_sigma": 20.0}),
    ("no own track (the defaults before 2026-12-20)", "s3", {"own_track": False}),
    ("own track at any similarity, 1 frame", "s3", {"own_similarity": -1.0, "own_frames": 1}),
    ("own track, 1 frame", "s3", {"own_frames": 1}),
    ("own track, 2 frames", "s3", {"own_frames": 2}),
    ("own track, 5 frames", "s3", {"own_frames": 5}),
    ("own track, similarity 0.75", "s3", {"own_similarity": 0.75}),
    ("own track, similarity 0.85", "s3", {"own_similarity": 0.85}),
    ("own track, look 0.8", "s3", {"own_look": 0.8}),
    ("own track, cycle 1", "s3", {"own_cycle": 1.0}),
    ("own track, not beating the track", "s3", {"own_beats_track": False}),
    ("own track, not moving on its own after a win (the defaults before 2026-12-21)", "s3", {"own_moves": False}),
]
SWEEPS = {"visibility": SETTINGS, "fine": FINE_SETTINGS, "support": SUPPORT_SETTINGS, "decision": DECISION_SETTINGS,
          "instruments": INSTRUMENT_SETTINGS}


def build(name: str, options: dict, fine_checkpoint: str | None = None):
    """One row's tracker: `make_tracker` with the row's options ("classifier": False drops
    the visibility classifier; `fine_checkpoint`, other fine-stage weights for the s3 rows)."""
    options = dict(options)
    use_classifier = options.pop("classifier", True)
    if fine_checkpoint and name.startswith("s3"):
        options["fine_checkpoint"] = fine_checkpoint
    tracker = make_tracker(name, **options)
    if not use_classifier:
        tracker.classifier = None
    return tracker


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--clips", type=int, default=6, help=f"validation clips, seeds {VALIDATION.start}.. (6)")
    p.add_argument("--frames", type=int, default=48, help="frames per clip (48)")
    p.add_argument("--points", type=int, default=64, help="query points per clip (64)")
    p.add_argument("--size", type=parse_size, default=(1280, 1024), metavar="WxH", help="frame size (1280x1024)")
    p.add_argument("--sweep", choices=list(SWEEPS), default="visibility")
    p.add_argument("--first", type=int, default=VALIDATION.start,
                   help=f"first validation seed ({VALIDATION.start}; 906: the second set of six)")
    p.add_argument("--only", nargs="+", metavar="LABEL", help="run only the rows with these labels")
    p.add_argument("--without", nargs="+", default=[], choices=NUISANCES, metavar="NUISANCE",
                   help=f"render the clips without these ({', '.join(NUISANCES)})")
    p.add_argument("--raw", action="store_true", help="skip the H.264 round trip the evaluation clips go through")
    p.add_argument("--fine-checkpoint", help="fine-stage weights for the s3 rows (default: the packaged ones)")
    p.add_argument("--instrument-points", action="store_true",
                   help="also track points on the clips' instruments (`instrument_points`) and score them apart")
    args = p.parse_args()
    w, h = args.size
    seeds = range(args.first, args.first + args.clips)
    if args.clips < 1 or seeds[0] < VALIDATION.start or seeds[-1] >= VALIDATION.stop:
        p.error(f"--first and --clips must stay within the validation seeds {VALIDATION.start}-{VALIDATION.stop - 1}")
    rows = SWEEPS[args.sweep]
    if args.only:
        unknown = set(args.only) - {label for label, _, _ in rows}
        if unknown:
            p.error(f"no such rows in --sweep {args.sweep}: {sorted(unknown)}")
        rows = [r for r in rows if r[0] in args.only]
    nuisances = [n for n in NUISANCES if n not in args.without]
    clips = [render_clip(seed, args.frames, w, h, points=args.points, nuisances=nuisances,
                         crf=None if args.raw else disk_crf(seed)) for seed in seeds]
    print(f"{args.clips} validation clips (seeds {seeds[0]}-{seeds[-1]}), {args.frames} frames at {w}x{h}, "
          f"{args.points} points each, {'raw' if args.raw else 'H.264 as on disk'}, without: {', '.join(args.without) or 'nothing'}; "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads\n")
    extra = [instrument_points(c) if args.instrument_points else None for c in clips]
    if args.instrument_points:
        clips, extra = [c for c, e in zip(clips, extra) if len(e[0])], [e for e in extra if len(e[0])]
        print(f"instrument points on {len(clips)} of the clips: {sum(len(e[0]) for e in extra)}\n")
    head = "| setting | OA | AJ | TAP-Vid δavg | STIR δavg |" + (" instr. OA | instr. AJ | instr. δavg |" if
                                                             args.instrument_points else "") + " s |"
    print(head + "\n" + "|---" * (head.count("|") - 1) + "|")
    for label, name, options in rows:
        tracker = build(name, options, args.fine_checkpoint)
        start, per_clip, per_instr, dists = time.perf_counter(), [], [], []
        for c, e in zip(clips, extra):
            n = len(c.queries)
            queries = c.queries if e is None else np.concatenate([c.queries, e[0]])
            tracks, visible = tracker.track(c.frames, queries)
            per_clip.append(tapvid_metrics(c.queries, c.tracks, c.visible, tracks[:, :n], visible[:, :n], w, h))
            if e is not None:
                per_instr.append(tapvid_metrics(e[0], e[1], e[2], tracks[:, n:], visible[:, n:], w, h))
            end = c.visible[-1]
            dists.append(stir_clip_distances(tracks[-1, :n][end], c.tracks[-1][end], width=w))
        m = mean_metrics(per_clip)
        row = (f"| {label} | {m['occlusion_accuracy']:.3f} | {m['average_jaccard']:.3f} | {m['delta_avg']:.3f} | "
               f"{stir_summary(dists)['delta_avg']:.3f} |")
        if per_instr:
            i = mean_metrics(per_instr)
            row += f" {i['occlusion_accuracy']:.3f} | {i['average_jaccard']:.3f} | {i['delta_avg']:.3f} |"
        print(f"{row} {time.perf_counter() - start:.0f} |", flush=True)


if __name__ == "__main__":
    main()
