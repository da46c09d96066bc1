"""Tracking a live source: one result per frame as it arrives, bounded latency, clean stops.

    from s3tracker import open_source
    from s3tracker.tracking import make_tracker
    from s3tracker.tracking.live import track_live

    with open_source("udp://127.0.0.1:5000", realtime=True) as source:
        run = track_live(source, make_tracker("lk"), queries, on_result=print)
    run.save_npz("tracks.npz")

`track_live` feeds every frame the source delivers (the newest one, in realtime mode) to
`tracker.online(queries).step` and stops when the source ends, stalls or breaks, after a
frame or time limit, when `should_stop()` turns true, or on Ctrl-C (KeyboardInterrupt); it
never raises for those, and the `LiveTrack` it returns holds every frame tracked so far.

Queries on a live source mean frames counted from the first frame received. When frames
are skipped (realtime mode), a query joins at the first tracked frame with t >= its t_k.
Points outside the field of view (`fov`), if one is given, count as hidden.

`commands.live` is the `s3tracker track` command on this loop.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from s3tracker.data.live import LiveSource
from s3tracker.errors import InputError, atomic_output, write_npz

FAULTS = ("stalled", "broken", "size", "error", "output")
"""End reasons that make `s3tracker track` exit with status 2 (after writing its outputs)."""

END_TEXT = {
    "end": "the source ended", "frames": "--frames limit reached", "duration": "--duration reached",
    "stalled": "the source stalled", "broken": "the stream broke", "size": "the frame size changed",
    "error": "the tracker failed", "output": "the JSONL output could not be written",
    "interrupted": "interrupted (Ctrl-C)", "terminated": "stopped by SIGTERM", "closed": "stopped",
}
EXIT = {"interrupted": 130, "terminated": 143}
_NEVER = -1          # a query_t no step index equals: the query has not joined yet


class FrameResult(NamedTuple):
    """The result for one tracked frame, as handed to `on_result`."""

    t: int                  # source frame index (0 = first frame received)
    pts_s: float | None     # the source's timestamp, seconds
    xy: np.ndarray          # (N, 2) float32 pixels
    visible: np.ndarray     # (N,) bool
    visible_prob: np.ndarray  # (N,) float32 in [0, 1] (`OnlineSession.visible_prob`)
    latency_ms: float       # frame out of the decoder -> result ready
    skipped: int            # source frames skipped just before this one (realtime mode)
    corrupt: bool           # the frame's data was flagged as damaged
    frame: np.ndarray       # (H, W, 3) uint8 RGB


@dataclass
class LiveTrack:
    """Everything tracked from a live source. T = frames tracked, N = queries.

    t (T,) int64 source frame index; pts_s (T,) float64 (NaN where unknown); tracks
    (T, N, 2) float32 px; visible (T, N) bool; visible_prob (T, N) float32 in [0, 1];
    latency_ms (T,) frame out of the decoder ->
    result ready; step_ms (T,) the tracker's own time; skipped (T,) int frames skipped
    just before each; corrupt (T,) bool; received: frames the source delivered; end: why
    it stopped (see `END_TEXT`), message: a one-line explanation of a fault."""

    queries: np.ndarray
    t: np.ndarray
    pts_s: np.ndarray
    tracks: np.ndarray
    visible: np.ndarray
    visible_prob: np.ndarray
    latency_ms: np.ndarray
    step_ms: np.ndarray
    skipped: np.ndarray
    corrupt: np.ndarray
    received: int
    end: str
    message: str | None = None
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def num_skipped(self) -> int:
        """Source frames up to the last tracked one that were not tracked."""
        return int(self.t[-1] + 1 - len(self.t)) if len(self.t) else 0

    @property
    def drop_rate(self) -> float:
        """num_skipped / source frames up to the last tracked one (0..1)."""
        return self.num_skipped / float(self.t[-1] + 1) if len(self.t) else 0.0

    def stats(self) -> dict:
        """{frames_received, frames_tracked, frames_skipped, drop_rate, result_rate_hz,
        latency_ms: {median, p95, max}, step_ms: {median, p95}, end}."""
        def pct(a: np.ndarray, q: float) -> float | None:
            return float(np.percentile(a, q)) if len(a) else None
        wall = float(self.extra.get("wall_s", 0.0))
        return {
            "frames_received": int(self.received), "frames_tracked": len(self), "frames_skipped": self.num_skipped,
            "drop_rate": self.drop_rate, "result_rate_hz": (len(self) - 1) / wall if wall > 0 and len(self) > 1 else None,
            "latency_ms": {"median": pct(self.latency_ms, 50), "p95": pct(self.latency_ms, 95),
                           "max": pct(self.latency_ms, 100)},
            "step_ms": {"median": pct(self.step_ms, 50), "p95": pct(self.step_ms, 95)},
            "end": self.end,
        }

    def save_npz(self, path: str | os.PathLike) -> None:
        """Write the npz atomically: the contract's tracks, visible, queries, latency_ms plus
        visible_prob, t, pts_s, step_ms, skipped, corrupt, frames_received and end."""
        write_npz(path, tracks=self.tracks, visible=self.visible, visible_prob=self.visible_prob,
                  queries=self.queries.astype(np.float32),
                  latency_ms=self.latency_ms, t=self.t, pts_s=self.pts_s, step_ms=self.step_ms,
                  skipped=self.skipped, corrupt=self.corrupt, frames_received=np.int64(self.received),
                  end=np.str_(self.end))


def track_live(source: LiveSource, tracker, queries: np.ndarray, *, fov=None, max_frames: int | None = None,
               duration: float | None = None, should_stop: Callable[[], bool] | None = None,
               on_result: Callable[[FrameResult], None] | None = None) -> LiveTrack:
    """Track queries (N, 3) (t, x, y) on a `LiveSource` (see the module notes).

    fov: a `FieldOfView` (points outside its region are hidden) or None; max_frames: stop
    before source frame t = max_frames; duration: stop this many seconds (wall time) after
    the first frame arrived; should_stop(): checked after each frame and while waiting;
    on_result(FrameResult): called for every tracked frame (an OSError from it stops the
    run with end = "output"). Returns the `LiveTrack` of every frame tracked."""
    queries = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    n = len(queries)
    session = tracker.online(queries)
    user_t = np.round(queries[:, 0]).astype(np.int64)
    session.query_t = np.full(n, _NEVER, dtype=np.int64)     # joins are scheduled frame by frame below
    rows: dict[str, list] = {k: [] for k in ("t", "pts", "xy", "vis", "prob", "lat", "step", "skip", "bad")}
    end, message = None, None
    start = time.perf_counter()
    deadline: list[float] = []

    def stop_now() -> bool:
        if should_stop is not None and should_stop():
            return True
        return bool(deadline) and time.perf_counter() > deadline[0]

    last_t = -1
    try:
        for rec in source.frames(stop_now):
            if max_frames is not None and rec.t >= max_frames:
                end = "frames"
                break
            if duration is not None:
                if not deadline:
                    deadline.append(rec.received_s + duration)
                elif rec.received_s > deadline[0]:
                    end = "duration"
                    break
            due = (session.query_t == _NEVER) & (user_t <= rec.t)
            session.query_t[due] = session.t
            t0 = time.perf_counter()
            try:
                xy, vis = session.step(rec.frame)
            except Exception as exc:            # keep what was tracked; report the failure in one line
                end, message = "error", f"the tracker failed at frame {rec.t}: {exc.__class__.__name__}: {exc}"
                break
            t1 = time.perf_counter()
            prob = session.visible_prob
            if fov is not None:
                vis, prob = fov.hide_outside(xy, vis, prob)
            latency = (t1 - rec.received_s) * 1000.0
            result = FrameResult(rec.t, rec.pts_s, xy, vis, prob, latency, rec.t - last_t - 1, rec.corrupt, rec.frame)
            last_t = rec.t
            for key, value in zip(rows, (rec.t, np.nan if rec.pts_s is None else rec.pts_s, xy, vis, prob, latency,
                                         (t1 - t0) * 1000.0, result.skipped, rec.corrupt)):
                rows[key].append(value)
            if on_result is not None:
                try:
                    on_result(result)
                except OSError as exc:
                    end, message = "output", f"cannot write results: {exc.strerror or exc}; stopping"
                    break
            if max_frames is not None and rec.t + 1 >= max_frames:
                end = "frames"
                break
            if should_stop is not None and should_stop():
                end = "closed"
                break
        else:
            end, message = source.end_reason or "end", source.end_message
            if end == "closed" and deadline and time.perf_counter() > deadline[0]:
                end, message = "duration", None
    except KeyboardInterrupt:
        end, message = "interrupted", None
    wall = time.perf_counter() - start
    m = min(len(v) for v in rows.values())          # an interrupt may land between two appends
    rows = {k: v[:m] for k, v in rows.items()}
    return LiveTrack(
        queries=queries,
        t=np.asarray(rows["t"], dtype=np.int64),
        pts_s=np.asarray(rows["pts"], dtype=np.float64),
        tracks=np.stack(rows["xy"]).astype(np.float32) if m else np.zeros((0, n, 2), np.float32),
        visible=np.stack(rows["vis"]).astype(bool) if m else np.zeros((0, n), bool),
        visible_prob=np.stack(rows["prob"]).astype(np.float32) if m else np.zeros((0, n), np.float32),
        latency_ms=np.asarray(rows["lat"], dtype=np.float64),
        step_ms=np.asarray(rows["step"], dtype=np.float64),
        skipped=np.asarray(rows["skip"], dtype=np.int64),
        corrupt=np.asarray(rows["bad"], dtype=bool),
        received=int(source.received), end=end or "end", message=message,
        extra={"wall_s": wall, "dropped_by_reader": int(source.dropped),
               "corrupt_packets": int(source.corrupt_packets), "decode_errors": int(source.decode_errors),
               "backpressure_s": float(source.backpressure_s), "missing": int(source.missing)})


# --------------------------------------------------------------------------- outputs as they go


class JsonlWriter:
    """One JSON line per tracked frame, flushed at once:
    {"t", "pts_s", "latency_ms", "skipped", "corrupt", "points": [[x, y, visible, prob], ...]}
    (x, y in px rounded to 1/1000; visible true/false; prob the visibility probability,
    rounded to 1/1000). `path` '-' = standard output."""

    def __init__(self, path: str):
        self.path = path
        self._stdout = path == "-"
        try:
            self._f = sys.stdout if self._stdout else open(path, "w", encoding="utf-8", buffering=1)
        except OSError as exc:
            raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None

    def write(self, r: FrameResult) -> None:
        points = [[round(float(x), 3), round(float(y), 3), bool(v), round(float(p), 3)]
                  for (x, y), v, p in zip(r.xy, r.visible, r.visible_prob)]
        line = {"t": int(r.t), "pts_s": None if r.pts_s is None else round(float(r.pts_s), 6),
                "latency_ms": round(float(r.latency_ms), 3), "skipped": int(r.skipped), "corrupt": bool(r.corrupt),
                "points": points}
        self._f.write(json.dumps(line, separators=(",", ":")) + "\n")
        self._f.flush()

    def close(self) -> None:
        if self._stdout:
            try:
                self._f.flush()
            except OSError:                 # the reader of our standard output went away
                with contextlib.suppress(OSError):
                    devnull = os.open(os.devnull, os.O_WRONLY)
                    os.dup2(devnull, sys.stdout.fileno())
        else:
            self._f.close()


class LiveOverlay:
    """The overlay video written as frames are tracked, with each frame's own timestamp
    (variable frame rate, so skipped frames show as the stutter they were). Writes to a
    temporary file beside `path`; `commit` renames it into place, `abort` removes it."""

    def __init__(self, path: str | os.PathLike, trail: int = 8):
        import av

        self._av = av
        self.path = Path(path)
        self.trail = trail
        self._ctx = atomic_output(self.path)
        self._tmp = self._ctx.__enter__()
        self._container = None
        self._stream = None
        self._rows: list[tuple[np.ndarray, np.ndarray]] = []
        self._join_row: np.ndarray | None = None
        self._row = 0
        self._pts0: float | None = None
        self._last_ms = -1

    def _open(self, width: int, height: int) -> None:
        av = self._av
        self._container = av.open(str(self._tmp), mode="w", format="mp4")
        s = self._container.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = width - width % 2, height - height % 2, "yuv420p"
        s.time_base = s.codec_context.time_base = Fraction(1, 1000)
        s.options = {"crf": "20", "preset": "veryfast"}
        self._stream = s

    def write(self, r: FrameResult, query_t_reached: np.ndarray) -> None:
        """Draw and encode one tracked frame. query_t_reached (N,) bool: points started."""
        from s3tracker.tracking.overlay import draw_points

        if self._container is None:
            self._open(r.frame.shape[1], r.frame.shape[0])
            self._join_row = np.full(len(r.xy), np.iinfo(np.int64).max // 2, dtype=np.int64)
        newly = query_t_reached & (self._join_row > self._row)
        self._join_row[newly] = self._row
        self._rows.append((r.xy, r.visible))
        del self._rows[: -(self.trail + 1)]
        k = len(self._rows) - 1
        tracks = np.stack([a for a, _ in self._rows])
        visible = np.stack([b for _, b in self._rows])
        img = draw_points(r.frame, k, tracks, visible, self._join_row - (self._row - k), self.trail)
        s = self._stream
        img = np.ascontiguousarray(img[: s.height, : s.width])
        when = r.pts_s if r.pts_s is not None else time.perf_counter()
        if self._pts0 is None:
            self._pts0 = when
        ms = max(self._last_ms + 1, int(round((when - self._pts0) * 1000)))
        self._last_ms = ms
        frame = self._av.VideoFrame.from_ndarray(img, format="rgb24")
        frame.pts, frame.time_base = ms, Fraction(1, 1000)
        for pkt in s.encode(frame):
            self._container.mux(pkt)
        self._row += 1

    @property
    def frames_written(self) -> int:
        return self._row

    def commit(self) -> None:
        """Finish the file and move it into place (nothing is written if no frame was)."""
        if self._container is None:
            self.abort()
            return
        try:
            for pkt in self._stream.encode():
                self._container.mux(pkt)
            self._container.close()
        except BaseException as exc:
            self._ctx.__exit__(type(exc), exc, exc.__traceback__)
            raise
        self._ctx.__exit__(None, None, None)

    def abort(self) -> None:
        if self._container is not None:
            with contextlib.suppress(Exception):
                self._container.close()
        err = RuntimeError("aborted")
        with contextlib.suppress(RuntimeError):
            self._ctx.__exit__(RuntimeError, err, None)
