"""Visibility audit on real frames: contact sheets a person judges, and scores from those labels.

    .venv/bin/python benchmarks/visibility_audit.py render            # sheets to outputs/visibility_audit/
    .venv/bin/python benchmarks/visibility_audit.py score             # the table, from the committed labels
    .venv/bin/python benchmarks/visibility_audit.py score --trackers s3 lk s3-novis

What is judged. For each of the four shared clips (`roundtrip.CLIPS`: the EndoNeRF clips with
their status bar cropped, the laparoscopy clip, the left view of the SurgT sample), a
`--grid` x `--grid` grid of queries at frame 0 inside the clip's field of view (`auto_fov`'s
placement, as `track --fov auto` places a grid) is tracked by `--tracker` (default `s3`).
At `AUDIT_FRACTIONS` of the clip (frames round(f (T - 1)): the middle, three quarters and
the last frame), each point's cell shows, side by side at the same scale, the patch around
its query at frame 0 and the patch around its reported position, both with `CONTEXT`
x width of context and a ring at the point. The tracker's verdict is *not* drawn: the
judge sees positions only. Each cell gets one label:

- ``v`` visible: the point's own tissue, in view, under the ring (within a few pixels);
- ``o`` occluded: an instrument, smoke or glare covers it, or it has left the field of view
  or the frame;
- ``l`` lost: tissue in plain view under the ring, but not the point's;
- ``?`` cannot tell (left out of every score).

Labels (`visibility_audit_labels.json` beside this script) record, per cell, the position
judged; a tracker whose position there moved more than `MOVED_PX` x width / 640 px from it
is not scored on that cell (reported as "moved": `render --moved-only` draws those, and
`merge TEMPLATE` adds their judgements to the labels as further positions of the same
cells, so one set of labels serves every tracker judged so far). The labels
are for evaluation only: no threshold or training run may read them, and the frames they
use (`audit_frames`) are left out of any tuning on these clips.

`--split tune` does the same on other frames of the same clips, `TUNE_FRACTIONS` (a
quarter, two fifths and nine tenths of the way), with their own labels (`visibility_tune_labels.json`):
the frames on which a decision may be tuned and compared. None of them is an audit frame.

`--split roundtrip` judges the round trip of `benchmarks/roundtrip.py` at its defaults (60
steps at most, 64 queries, warp seed 0; tracked as it tracks, without a field of view):
every `ROUNDTRIP_EVERY`-th query at `ROUNDTRIP_FRACTIONS` of the sequence (frames
round(f (S - 1))), labels in `visibility_roundtrip_labels.json`. The round trip's own
"hidden all" counts every point-frame as in view, but between its ends a sequence frame
shows the clip's real frame, where instruments cover points and the camera takes them out
of the endoscope's circle: these cells say which points are in view, so their false hidden
is the round trip's hidden share over the point-frames really in view. Evaluation only,
like the audit.

Scores, per clip and over all cells (labels ``?`` and moved cells excluded):
false hidden = share of ``v`` cells called hidden; false visible = share of ``o`` cells
called visible; OA = share of ``v`` and ``o`` cells called right (``v`` visible, ``o`` hidden);
lost = share of all judged cells labelled ``l``, and of those, the share called visible.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from roundtrip import CLIPS, build_tracker, load_clips, read_forward_frames  # noqa: E402
from roundtrip import parse_args as roundtrip_defaults  # noqa: E402

from s3tracker.data.fov import FieldOfView, auto_fov, grid_in_mask  # noqa: E402
from s3tracker.errors import InputError  # noqa: E402
from s3tracker.tracking import parse_options  # noqa: E402

HERE = Path(__file__).resolve().parent
LABELS = {"audit": HERE / "visibility_audit_labels.json", "tune": HERE / "visibility_tune_labels.json",
          "roundtrip": HERE / "visibility_roundtrip_labels.json"}
DATA = HERE.parents[1] / "shared" / "data"
AUDIT_FRACTIONS = (0.5, 0.75, 1.0)
TUNE_FRACTIONS = (0.25, 0.4, 0.9)
ROUNDTRIP_FRACTIONS = (0.1, 0.3, 0.5, 0.7, 0.9)
ROUNDTRIP_EVERY = 4     # every 4th of the round trip's queries is judged (all 64 are tracked)
CONTEXT = 0.08          # half the side of a cell's patch, x the frame width
CELL_PX = 128           # a patch's side on the sheet
MOVED_PX = 3.0          # at 640 px width: a position further than this from the judged one is not scored
LABEL_NAMES = {"v": "visible", "o": "occluded", "l": "lost", "?": "cannot tell"}


def audit_frames(num_frames: int, split: str = "audit") -> list[int]:
    """The frames judged in a clip (or round trip, split "roundtrip") of num_frames:
    round(f (T - 1)) for f in AUDIT_FRACTIONS (split "audit"), ROUNDTRIP_FRACTIONS, or
    TUNE_FRACTIONS ("tune", less any audit frame); never the query frame 0."""
    def at(fractions: Sequence[float]) -> set[int]:
        return {int(round(f * (num_frames - 1))) for f in fractions} - {0}

    if split == "tune":
        return sorted(at(TUNE_FRACTIONS) - at(AUDIT_FRACTIONS))
    return sorted(at(ROUNDTRIP_FRACTIONS if split == "roundtrip" else AUDIT_FRACTIONS))


def _shared_clip(name: str, data: Path) -> Path:
    """The shared clip's file; `InputError` if it is missing."""
    path = data / CLIPS[name][0]
    if not path.is_file():
        raise InputError(f"{path}: the shared clip is missing")
    return path


def load_clip(name: str, data: Path = DATA) -> np.ndarray:
    """Every frame of a shared clip, cropped as the round trip crops it -> (T, H, W, 3) uint8."""
    return read_forward_frames(_shared_clip(name, data), CLIPS[name][1], 0)[0]


def clip_queries(frame0: np.ndarray, grid: int) -> tuple[np.ndarray, FieldOfView]:
    """(queries (N, 3) at t = 0 on the field of view's placement grid, the field of view)."""
    fov = auto_fov(frame0)
    return grid_in_mask(grid, fov.placement), fov


def track_clip(frames: np.ndarray, queries: np.ndarray, fov: FieldOfView | None, tracker: str,
               s3_options: dict | None = None) -> dict:
    """Track a clip as `track --fov auto` does -> {"tracks" (T, N, 2), "visible" (T, N)}:
    a point outside the field of view (if one is given) is hidden. `s3_options`:
    `S3Options` fields for the s3 trackers."""
    res = build_tracker(tracker, s3_options).track(frames, queries)
    return {"tracks": res.tracks, "visible": res.visible & fov.contains(res.tracks) if fov is not None else res.visible}


@dataclass
class JudgedClip:
    """What a split judges on one clip: frames (T, H, W, 3) uint8 (for `roundtrip`, the
    round trip's sequence), queries (N, 3) at t = 0, the field of view (None: none is
    applied), the judged frames and the judged points (indices into queries)."""

    name: str
    frames: np.ndarray
    queries: np.ndarray
    fov: FieldOfView | None
    judged_frames: list[int]
    points: list[int]

    def track(self, tracker: str, s3_options: dict | None = None) -> dict:
        return track_clip(self.frames, self.queries, self.fov, tracker, s3_options)


def judged_clip(name: str, split: str, grid: int, data: Path = DATA) -> JudgedClip:
    """The clip's frames, queries and judged cells for `split` (the module docstring)."""
    if split == "roundtrip":
        _shared_clip(name, data)
        d = roundtrip_defaults([])
        clip = load_clips(data, [name], d.max_frames, d.seed, d.points)[0]
        return JudgedClip(name, clip.frames, clip.queries, None, audit_frames(len(clip.frames), split),
                          list(range(0, len(clip.queries), ROUNDTRIP_EVERY)))
    frames = load_clip(name, data)
    queries, fov = clip_queries(frames[0], grid)
    return JudgedClip(name, frames, queries, fov, audit_frames(len(frames), split), list(range(len(queries))))


# ---- rendering -------------------------------------------------------------------------
def _patch(frame: np.ndarray, xy: np.ndarray, r: int) -> np.ndarray:
    """(CELL_PX, CELL_PX, 3) uint8: the (2r+1)^2 window around xy (px; black past the frame),
    scaled up, with a ring (a gap at its centre so the pixel under it stays visible)."""
    s = CELL_PX / (2 * r + 1)
    m = np.float32([[s, 0, s * (r - xy[0]) + (s - 1) / 2], [0, s, s * (r - xy[1]) + (s - 1) / 2]])
    out = cv2.warpAffine(frame, m, (CELL_PX, CELL_PX), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    c = CELL_PX // 2
    cv2.circle(out, (c, c), 9, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.circle(out, (c, c), 9, (0, 255, 255), 1, cv2.LINE_AA)
    return out


def render_sheet(frame0: np.ndarray, frame: np.ndarray, queries: np.ndarray, xy: np.ndarray,
                 points: Sequence[int], title: str, context: float = CONTEXT, cols: int = 6) -> np.ndarray:
    """A contact sheet (RGB uint8): per point, its query patch (frame 0) | its patch now, each
    the window of half side `context` x the frame width."""
    r = max(8, int(round(context * frame.shape[1])))
    cw, ch = 2 * CELL_PX + 14, CELL_PX + 20
    rows = max(1, -(-len(points) // cols))
    sheet = np.full((30 + rows * ch, cols * cw, 3), 255, np.uint8)
    cv2.putText(sheet, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    for k, i in enumerate(points):
        x0, y0 = (k % cols) * cw + 4, 30 + (k // cols) * ch
        cv2.putText(sheet, f"p{i}", (x0, y0 + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (200, 0, 0), 1, cv2.LINE_AA)
        sheet[y0 + 18:y0 + 18 + CELL_PX, x0:x0 + CELL_PX] = _patch(frame0, queries[i, 1:3], r)
        sheet[y0 + 18:y0 + 18 + CELL_PX, x0 + CELL_PX + 4:x0 + 2 * CELL_PX + 4] = _patch(frame, xy[i], r)
    return sheet


def render(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    old = _read_labels(Path(args.labels)) if args.moved_only else None
    template = {}
    for name in args.clips:
        clip = judged_clip(name, args.split, args.grid, Path(args.data))
        frames, queries = clip.frames, clip.queries
        res = clip.track(args.tracker, parse_options(args.s3_options))
        for t in clip.judged_frames:
            points = clip.points
            if old is not None:
                points = [i for i in points if _moved(old, name, t, i, res["tracks"][t, i], frames.shape[2])]
            if not points:
                continue
            sheet = render_sheet(frames[0], frames[t], queries, res["tracks"][t], points,
                                 f"{name}  frame {t} of {len(frames) - 1}  (left: query at frame 0, right: now)",
                                 args.context)
            cv2.imwrite(str(out / f"{name}_t{t:03d}{args.suffix}.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
            template.setdefault(name, {})[str(t)] = {
                str(i): {"xy": [round(float(v), 2) for v in res["tracks"][t, i]], "label": ""} for i in points}
    (out / "labels_template.json").write_text(json.dumps(template, indent=1))
    print(f"sheets and labels_template.json in {out}")
    return 0


# ---- scoring ---------------------------------------------------------------------------
def _read_labels(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read the labels ({exc})") from None
    return doc["cells"]


def _judged(cells: dict, clip: str, t: int, i: int, xy: np.ndarray, width: int) -> str | None:
    """The label judged for point i on frame t of clip at a position within MOVED_PX x
    width / 640 px of xy (the nearest, when a cell was judged at several positions: its
    "xy" and "label", then each {"xy", "label"} of its "more"), None if none is that near."""
    cell = cells.get(clip, {}).get(str(t), {}).get(str(i))
    if cell is None:
        return None
    judged = [cell] + cell.get("more", [])
    d = [float(np.hypot(*(xy - j["xy"]))) for j in judged]
    k = int(np.argmin(d))
    return judged[k]["label"] if d[k] <= MOVED_PX * width / 640 else None


def _moved(cells: dict, clip: str, t: int, i: int, xy: np.ndarray, width: int) -> bool:
    return _judged(cells, clip, t, i, xy, width) is None


def label_counts(cells: dict) -> dict[str, int]:
    """How many judgements of each label the cells hold, every position of a cell counted."""
    labels = [j["label"] for frames in cells.values() for pts in frames.values() for c in pts.values()
              for j in [c] + c.get("more", [])]
    return {name: labels.count(name) for name in LABEL_NAMES}


def merge(args: argparse.Namespace) -> int:
    """Judgements of a `render --moved-only` template (its "label"s filled in) join the
    labels as further positions of their cells ("more"); "counts" is counted again."""
    doc = json.loads(Path(args.labels).read_text())
    new = json.loads(Path(args.judged).read_text())
    added = 0
    for clip, frames in new.items():
        for t, points in frames.items():
            for i, cell in points.items():
                if cell["label"] not in LABEL_NAMES:
                    raise InputError(f"{args.judged}: {clip} frame {t} point {i}: label {cell['label']!r} is not one "
                                     f"of {', '.join(LABEL_NAMES)}")
                doc["cells"][clip][t][i].setdefault("more", []).append({"xy": cell["xy"], "label": cell["label"]})
                added += 1
    doc["counts"] = label_counts(doc["cells"])
    Path(args.labels).write_text(json.dumps(doc, indent=1))
    print(f"{added} judgements added to {args.labels}")
    return 0


def score_cells(labels: list[str], called_visible: Sequence[bool]) -> dict:
    """Scores of judged cells: labels (n,) in {"v", "o", "l"}, called_visible (n,) bool."""
    lab, vis = np.asarray(labels), np.asarray(called_visible, bool)
    v, o, lost = lab == "v", lab == "o", lab == "l"

    def share(num: np.ndarray, den: np.ndarray) -> float | None:
        return float(num.sum() / den.sum()) if den.any() else None

    return {"cells": int(len(lab)), "visible": int(v.sum()), "occluded": int(o.sum()), "lost": int(lost.sum()),
            "false_hidden": share(v & ~vis, v), "false_visible": share(o & vis, o),
            "oa": share((v & vis) | (o & ~vis), v | o), "lost_share": share(lost, np.ones(len(lab), bool)),
            "lost_called_visible": share(lost & vis, lost)}


def score(args: argparse.Namespace) -> int:
    cells = _read_labels(Path(args.labels))
    report = {}
    for tracker in args.trackers:
        rows, pooled_lab, pooled_vis = {}, [], []
        for name in args.clips:
            clip = judged_clip(name, args.split, args.grid, Path(args.data))
            frames, res = clip.frames, clip.track(tracker, parse_options(args.s3_options))
            lab, vis, moved = [], [], 0
            for t, points in cells.get(name, {}).items():
                for i, cell in points.items():
                    label = _judged(cells, name, int(t), int(i), res["tracks"][int(t), int(i)], frames.shape[2])
                    if label is None:
                        moved += 1
                        continue
                    if label not in ("v", "o", "l"):
                        continue
                    lab.append(label)
                    vis.append(bool(res["visible"][int(t), int(i)]))
            rows[name] = {**score_cells(lab, vis), "moved": moved}
            pooled_lab += lab
            pooled_vis += vis
        rows["all"] = {**score_cells(pooled_lab, pooled_vis), "moved": sum(r["moved"] for r in rows.values())}
        report[tracker] = rows
    print(table(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


def table(report: dict) -> str:
    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    lines = ["| tracker | clip | cells (v/o/l) | false hidden | false visible | OA | lost | lost called visible "
             "| moved |", "|---|---|---|---|---|---|---|---|---|"]
    for tracker, rows in report.items():
        for clip, r in rows.items():
            lines.append(f"| {tracker} | {clip} | {r['cells']} ({r['visible']}/{r['occluded']}/{r['lost']}) | "
                         f"{f(r['false_hidden'])} | {f(r['false_visible'])} | {f(r['oa'])} | {f(r['lost_share'])} | "
                         f"{f(r['lost_called_visible'])} | {r['moved']} |")
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for cmd in ("render", "score", "merge"):
        s = sub.add_parser(cmd)
        s.add_argument("--clips", nargs="+", default=list(CLIPS), choices=list(CLIPS), help="clips (default: all four)")
        s.add_argument("--grid", type=int, default=6, help="grid side of the queries at frame 0 (default 6)")
        s.add_argument("--data", default=str(DATA), help=f"the shared clips' folder (default {DATA})")
        s.add_argument("--split", choices=list(LABELS), default="audit",
                       help="the audit's frames, the round trip's (both evaluation only) or the tuning frames "
                            "(default audit)")
        s.add_argument("--labels", help="the labels (default: the split's JSON beside this script)")
        s.add_argument("--s3-options", nargs="+", default=[], metavar="KEY=VALUE",
                       help="S3Options fields for the s3 trackers, values in JSON (e.g. appearance_lag=0)")
    r = sub.choices["render"]
    r.add_argument("--tracker", default="s3", help="the tracker whose positions are judged (default s3)")
    r.add_argument("--out", default="outputs/visibility_audit", help="where the sheets go")
    r.add_argument("--context", type=float, default=CONTEXT,
                   help=f"half the side of a cell's window, x the frame width (default {CONTEXT})")
    r.add_argument("--suffix", default="", help="appended to the sheets' names (e.g. a wider context's)")
    r.add_argument("--moved-only", action="store_true", help="only the cells whose position moved from the labels'")
    s = sub.choices["score"]
    s.add_argument("--trackers", nargs="+", default=["s3"], help="trackers to score (default s3)")
    s.add_argument("--json", help="also write the scores here")
    sub.choices["merge"].add_argument("judged", help="a render --moved-only labels_template.json, labels filled in")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    args.labels = args.labels or str(LABELS[args.split])
    try:
        return {"render": render, "score": score, "merge": merge}[args.command](args)
    except InputError as exc:
        print(f"visibility_audit: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
