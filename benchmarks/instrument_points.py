"""Points on instruments, on real frames: positions placed by hand every 10 frames, scored per tracker.

    .venv/bin/python benchmarks/instrument_points.py                  # every tracker, beside a tissue grid
    .venv/bin/python benchmarks/instrument_points.py --grid 0 --trackers s3 lk   # the instrument points alone
    .venv/bin/python benchmarks/instrument_points.py sheet            # the labels drawn on zoomed crops

A user clicks where they like, an instrument tip included, beside the tissue they track.
`instrument_points_labels.json` (beside this script; how the positions were placed is in its
"how") holds 10 points on the instruments of the two EndoNeRF clips (the monopolar probe of
`endonerf_pulling`, the scissors, the black instrument and the beaded one of
`endonerf_cutting`), each at its query frame 0 and every 10th frame after it (and the last):
a position (x/y pixels of the clip as `roundtrip.CLIPS` crops it), "o" (occluded, or out of
the frame) or "?" (cannot tell; never scored).

Each tracker tracks, per clip, the clip's instrument points together with a `--grid` x
`--grid` grid of tissue points in the field of view (as `track --fov auto` places a grid; `--grid 0`: the instrument points alone), so that the tissue
is there to drag them along. Scores, over the instrument points' labelled frames after frame 0:

- STIR delta_avg: the share of labelled positions within tau of the tracker's position, tau
  in (4, 8, 16, 32, 64) px at 1280 px width (`eval.metrics.stir_summary`), averaged; EPE the mean
  distance (1280-scale px); whatever the tracker says of the point's visibility;
- OA: the share of labelled frames (position or "o") where the tracker's flag agrees
  (visible at a position, hidden at "o");
- the same per clip. The tissue grid is not scored here (`visibility_audit.py` judges it).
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
from roundtrip import CLIPS, _fmt, save_report, set_threads  # noqa: E402
from visibility_audit import DATA, load_clip, track_clip  # noqa: E402

from s3tracker.data.fov import auto_fov, grid_in_mask  # noqa: E402
from s3tracker.errors import InputError  # noqa: E402
from s3tracker.eval.metrics import STIR_REFERENCE_WIDTH, stir_summary  # noqa: E402
from s3tracker.tracking import parse_options, tracker_names  # noqa: E402

LABELS = Path(__file__).resolve().parent / "instrument_points_labels.json"


@dataclass(frozen=True)
class InstrumentPoint:
    """One labelled point. frames (K,) int, labelled frames in order, the first its query
    frame; xy (K, 2) float64 px, NaN where not placed; state (K,) str, "v" (placed), "o"
    (occluded or out of the frame) or "?" (cannot tell)."""

    id: str
    clip: str
    frames: np.ndarray
    xy: np.ndarray
    state: np.ndarray

    @property
    def query(self) -> np.ndarray:
        """(3,) float32 (t, x, y): the point at its first labelled frame."""
        return np.array([self.frames[0], *self.xy[0]], np.float32)


def load_labels(path: Path = LABELS) -> list[InstrumentPoint]:
    """The labelled points of `path` (the JSON described in the module docstring)."""
    try:
        doc = json.loads(Path(path).read_text())
        points = []
        for p in doc["points"]:
            items = sorted((int(t), v) for t, v in p["labels"].items())
            state = np.array(["v" if isinstance(v, list) else v for _, v in items])
            if p["clip"] not in CLIPS or state[0] != "v" or not set(state) <= {"v", "o", "?"}:
                raise ValueError(f"point {p['id']}: unknown clip, no position at its first frame, or a bad label")
            xy = np.array([v if isinstance(v, list) else [np.nan, np.nan] for _, v in items], np.float64)
            points.append(InstrumentPoint(p["id"], p["clip"], np.array([t for t, _ in items]), xy, state))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: cannot read the instrument labels ({exc})") from None
    return points


def clip_points(points: Sequence[InstrumentPoint], clip: str) -> list[InstrumentPoint]:
    return [p for p in points if p.clip == clip]


def point_scores(points: Sequence[InstrumentPoint], tracks: np.ndarray, visible: np.ndarray, width: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (their tracks (T, N, 2) px and flags (T, N), in the same order) -> (distances (M,),
    1280-scale px, at the labelled positions after the query frame; agreement (F,) bool of the
    flag with each labelled frame after it, "v" or "o"; the same frames' labels (F,) str)."""
    dist, agree, labels = [], [], []
    for i, p in enumerate(points):
        for t, xy, s in zip(p.frames[1:], p.xy[1:], p.state[1:]):
            if s == "?":
                continue
            if s == "v":
                dist.append(float(np.hypot(*(tracks[t, i] - xy))) * STIR_REFERENCE_WIDTH / width)
            agree.append(bool(visible[t, i]) == (s == "v"))
            labels.append(s)
    return np.array(dist), np.array(agree, bool), np.array(labels)


def summary(dist: np.ndarray, agree: np.ndarray, labels: np.ndarray) -> dict:
    """delta_avg, EPE (1280-scale px), the accuracies and OA (with its share on "v" and "o" frames)."""
    s = stir_summary([dist])
    v, o = labels == "v", labels == "o"
    return {"delta_avg": s["delta_avg"], "epe": s["epe"], "acc": s["acc"], "positions": int(dist.size),
            "oa": float(agree.mean()) if agree.size else None,
            "visible_called_visible": float(agree[v].mean()) if v.any() else None,
            "occluded_called_hidden": float(agree[o].mean()) if o.any() else None, "frames": int(agree.size)}


def evaluate(points: Sequence[InstrumentPoint], trackers: Sequence[str], grid: int, data: Path = DATA,
             s3_options: dict | None = None) -> dict:
    """{tracker: {"all": summary, clip: summary}} over the clips that hold the points."""
    clips = sorted({p.clip for p in points})
    frames = {c: load_clip(c, data) for c in clips}
    report = {}
    for tracker in trackers:
        pooled, rows = ([], [], []), {}
        for clip in clips:
            pts = clip_points(points, clip)
            fov = auto_fov(frames[clip][0])
            tissue = grid_in_mask(grid, fov.placement) if grid else np.zeros((0, 3), np.float32)
            queries = np.concatenate([np.stack([p.query for p in pts]), tissue]).astype(np.float32)
            res = track_clip(frames[clip], queries, fov, tracker, s3_options)
            n = len(pts)
            parts = point_scores(pts, res["tracks"][:, :n], res["visible"][:, :n], frames[clip].shape[2])
            rows[clip] = summary(*parts)
            for acc, part in zip(pooled, parts):
                acc.append(part)
        report[tracker] = {"all": summary(*(np.concatenate(a) for a in pooled)), **rows}
    return report


def table(report: dict) -> str:
    clips = [k for k in next(iter(report.values())) if k != "all"]
    head = f"{'tracker':<10} {'delta_avg':>9} {'EPE px':>7} {'OA':>6} {'vis->vis':>8} {'occ->hid':>8}"
    head += "".join(f" {c[:16] + ' d/OA':>22}" for c in clips)
    lines = [head]
    for tracker, rows in report.items():
        a = rows["all"]
        line = (f"{tracker:<10} {_fmt(a['delta_avg']):>9} {a['epe']:7.1f} {_fmt(a['oa']):>6} "
                f"{_fmt(a['visible_called_visible']):>8} {_fmt(a['occluded_called_hidden']):>8}")
        line += "".join(f" {_fmt(rows[c]['delta_avg']) + ' / ' + _fmt(rows[c]['oa']):>22}" for c in clips)
        lines.append(line)
    a = next(iter(report.values()))["all"]
    lines.append(f"({a['positions']} labelled positions and {a['frames']} labelled frames after the query frame; "
                 "EPE in px at 1280 width)")
    return "\n".join(lines)


def sheet(points: Sequence[InstrumentPoint], out: Path, data: Path = DATA, half: int = 24, zoom: int = 4) -> list[Path]:
    """Per point, its labelled frames as zoomed crops with a ring at the position ("o" and
    "?" frames show the crop at the last position, titled with the label) -> the PNG paths."""
    out.mkdir(parents=True, exist_ok=True)
    frames = {c: load_clip(c, data) for c in sorted({p.clip for p in points})}
    side, paths = (2 * half + 1) * zoom, []
    for p in points:
        cells, last = [], p.xy[0]
        for t, xy, s in zip(p.frames, p.xy, p.state):
            at = xy if s == "v" else last
            last = at
            m = np.float32([[zoom, 0, zoom * (half - at[0]) + (zoom - 1) / 2],
                            [0, zoom, zoom * (half - at[1]) + (zoom - 1) / 2]])
            img = cv2.warpAffine(frames[p.clip][t], m, (side, side), flags=cv2.INTER_NEAREST)
            if s == "v":
                cv2.circle(img, (side // 2, side // 2), 2 * zoom, (0, 255, 255), 1, cv2.LINE_AA)
            bar = np.full((18, side, 3), 255, np.uint8)
            cv2.putText(bar, f"t{t} {s}", (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
            cells.append(np.vstack([bar, img]))
        cells += [np.full_like(cells[0], 255)] * (-len(cells) % 6)
        img = np.vstack([np.hstack(cells[k:k + 6]) for k in range(0, len(cells), 6)])
        paths.append(out / f"{p.id}.png")
        cv2.imwrite(str(paths[-1]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return paths


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("command", nargs="?", default="score", choices=["score", "sheet"])
    p.add_argument("--trackers", nargs="+", default=tracker_names(), choices=tracker_names())
    p.add_argument("--grid", type=int, default=8, help="tissue grid tracked beside the points (0: none)")
    p.add_argument("--clips", nargs="+", choices=list(CLIPS), help="only these clips' points (default: all)")
    p.add_argument("--labels", default=str(LABELS))
    p.add_argument("--data", default=str(DATA))
    p.add_argument("--s3-options", nargs="*", default=[], metavar="KEY=VALUE",
                   help="S3Options fields for the s3 trackers")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="outputs/instrument_points")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        points = [p for p in load_labels(Path(args.labels)) if not args.clips or p.clip in args.clips]
        if args.command == "sheet":
            paths = sheet(points, Path(args.out) / "sheets", Path(args.data))
            print(f"{len(paths)} sheets in {Path(args.out) / 'sheets'}")
            return 0
        set_threads(args.threads)
        report = evaluate(points, args.trackers, args.grid, Path(args.data), parse_options(args.s3_options))
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = table(report)
    print(text)
    path = save_report(Path(args.out), f"instrument_points_grid{args.grid}.json",
                       {"grid": args.grid, "s3_options": args.s3_options, "trackers": report}, text)
    print(f"report: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
