"""A session's last result and its downloads: the CLI's npz, a CSV, the STIR positions JSON
and the queries (a file `s3tracker track --queries` takes, to repeat the run).

T = frames tracked, N = points. A recording's result holds the track command's arrays
(`npz_arrays`). A live result adds the points' stable ids (N,), `reported` (T, N) (the
point was reported on that frame: added and not yet dropped) and `dropped_t` (N,) (the
source frame from which it no longer was, -1: never dropped); its `queries` t count
source frames, and a point's row before it joins repeats its query position, after its
drop its last position, hidden both times.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from s3tracker.data.stir import write_positions_json
from s3tracker.errors import write_npz

FILES = {"npz": "tracks.npz", "csv": "tracks.csv", "json": "positions.json", "queries": "queries.json"}
"""Download name of each format."""


@dataclass
class Result:
    """kind: "track" or "live"; source: the video's name or the live URL; arrays: the npz's;
    folder: where its files are written (`FILES`); video: the key of the recording tracked."""

    kind: str
    source: str
    tracker: str
    arrays: dict
    folder: Path
    video: str | None = None

    @property
    def ids(self) -> np.ndarray:
        return self.arrays.get("ids", np.arange(self.arrays["tracks"].shape[1]))

    def info(self) -> dict:
        tracks = self.arrays["tracks"]
        return {"kind": self.kind, "source": self.source, "tracker": self.tracker, "frames": int(tracks.shape[0]),
                "points": int(tracks.shape[1]), "folder": self.folder.name, "video": self.video}

    def drawing(self) -> dict:
        """What the page draws: t (T,), ids (N,), tracks (T, N, 2) px, visible (T, N),
        visible_prob (T, N), queries (N, 3), reported (T, N) (live) as lists."""
        a = self.arrays
        out = {"kind": self.kind, "source": self.source, "video": self.video, "t": a["t"].tolist(), "ids": self.ids.tolist(),
               "tracks": a["tracks"].astype(np.float64).tolist(), "visible": a["visible"].tolist(),
               "visible_prob": np.round(a["visible_prob"].astype(np.float64), 3).tolist(),
               "queries": a["queries"].astype(np.float64).tolist()}
        if "reported" in a:
            out["reported"] = a["reported"].tolist()
        return out

    def write(self) -> "Result":
        """Write the files of every format into `folder` (a new one); returns self."""
        tmp = self.folder.with_name(self.folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        write_npz(tmp / FILES["npz"], **self.arrays)
        (tmp / FILES["csv"]).write_text(self.csv(), encoding="utf-8")
        write_positions_json(tmp / FILES["json"], {self.source: self.arrays["tracks"][-1]})
        queries = self.arrays["queries"].astype(np.float64)
        (tmp / FILES["queries"]).write_text(json.dumps({"queries": queries.tolist()}), encoding="utf-8")
        tmp.rename(self.folder)
        return self

    def csv(self) -> str:
        """t,id,x,y,visible,visible_prob: one row per frame and point."""
        a, buf = self.arrays, io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["t", "id", "x", "y", "visible", "visible_prob"])
        ids = self.ids
        for k, t in enumerate(a["t"]):
            for j, i in enumerate(ids):
                x, y = a["tracks"][k, j]
                w.writerow([int(t), int(i), f"{x:.3f}", f"{y:.3f}", int(a["visible"][k, j]),
                            f"{a['visible_prob'][k, j]:.3f}"])
        return buf.getvalue()


_counter = iter(range(1, 1 << 62))


def _folder(base: Path) -> Path:
    """A new folder name beside `base` for each result (the old one is removed once replaced)."""
    return base.with_name(f"{base.name}-{next(_counter)}")


def track_result(result, queries: np.ndarray, source: str, tracker: str, base: Path,
                 video: str | None = None) -> Result:
    """A recording's `TrackResult` and queries (N, 3) -> its written `Result` (the CLI's npz arrays)."""
    from s3tracker.tracking.recorded import npz_arrays

    return Result("track", source, tracker, npz_arrays(result, queries), _folder(base), video).write()


def live_result(rows: list[tuple], queries: dict[int, np.ndarray], source: str, tracker: str,
                base: Path) -> Result:
    """Live rows (t, ids (M,), xy (M, 2), visible (M,), prob (M,), step_ms, latency_ms), one
    per frame tracked, and the queries {id: (t as frames stepped, x, y)} -> a written `Result`."""
    n = max(queries) + 1 if queries else 0
    t = np.array([r[0] for r in rows], np.int64)
    q = np.zeros((n, 3), np.float64)
    for i, row in queries.items():
        q[i] = row
    step = np.clip(q[:, 0].astype(np.int64), 0, max(len(t) - 1, 0))
    if len(t):
        q[:, 0] = t[step]                           # frames stepped -> source frame index
    last = q[:, 1:3].astype(np.float32).copy()
    tracks = np.zeros((len(rows), n, 2), np.float32)
    visible = np.zeros((len(rows), n), bool)
    prob = np.zeros((len(rows), n), np.float32)
    reported = np.zeros((len(rows), n), bool)
    for k, (_, ids, xy, vis, p, _, _) in enumerate(rows):
        last[ids] = xy
        tracks[k], visible[k, ids], prob[k, ids], reported[k, ids] = last, vis, p, True
    seen = reported.any(axis=0)
    last_row = np.where(seen, len(rows) - 1 - np.argmax(reported[::-1], axis=0), -1)
    dropped_t = np.full(n, -1, np.int64)
    gone = seen & (last_row < len(rows) - 1)
    dropped_t[gone] = t[last_row[gone] + 1]
    arrays = dict(tracks=tracks, visible=visible, visible_prob=prob, queries=q.astype(np.float32),
                  latency_ms=np.array([r[6] for r in rows], np.float64),
                  step_ms=np.array([r[5] for r in rows], np.float64), t=t, ids=np.arange(n, dtype=np.int64),
                  reported=reported, dropped_t=dropped_t)
    return Result("live", source, tracker, arrays, _folder(base)).write()
