"""One browser tab's state: the video it opened, its tracking job, its last result.

A `Session` holds at most one job at a time (a `TrackJob` over the opened recording, or a
`LiveJob` on a live source), each in a thread of its own. A failed open or a failed job
leaves the video and the last result as they were: the result stays downloadable until a
new one replaces it. Every change bumps `version`, which the page's WebSocket watches.
"""

from __future__ import annotations

import json
import secrets
import shutil
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from s3tracker.errors import InputError
from s3tracker.serve.results import Result, live_result, track_result
from s3tracker.tracking.dynamic import DynamicSession

JPEG_QUALITY = 90
LIVE_HISTORY = 8
"""Frames a live session keeps, so that a point clicked on a frame shown a moment ago joins there."""


def jpeg(frame: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(frame[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


class OpenedVideo:
    """A recording opened for the page: path, name, width, height (px), fps, frames (T JPEGs)."""

    def __init__(self, path: Path, name: str):
        from s3tracker.data.video import open_video

        video = open_video(path)            # InputError: not a video, empty, undecodable
        self.path, self.name, self.key = Path(path), name, secrets.token_hex(4)
        self.width, self.height, self.fps = video.width, video.height, float(video.fps or 25.0)
        self.frames = [jpeg(f) for f in video]
        if not self.frames:
            raise InputError(f"no frame could be decoded from {name}")

    def info(self) -> dict:
        return {"key": self.key, "name": self.name, "width": self.width, "height": self.height, "fps": self.fps,
                "frames": len(self.frames)}


class _Job(threading.Thread):
    """A job's thread and its public state: kind, state (running / done / failed / ended),
    message (one line, for the page), done / total frames."""

    kind = "job"

    def __init__(self, session: "Session"):
        super().__init__(daemon=True, name=f"s3tracker-serve-{self.kind}")
        self.session = session
        self.state, self.message, self.done, self.total = "running", None, 0, None
        self.cancelled = threading.Event()

    def info(self) -> dict:
        return {"kind": self.kind, "state": self.state, "message": self.message, "done": self.done,
                "total": self.total}

    def run(self) -> None:
        try:
            self.work()
        except InputError as exc:
            self.state, self.message = "failed", str(exc)
        except Exception as exc:                       # the page shows it; the server keeps serving
            self.state, self.message = "failed", f"{exc.__class__.__name__}: {exc}"
        self.session.changed()


class _Counted:
    """A video that reports each frame handed out (progress) and ends early when cancelled."""

    def __init__(self, video, job: _Job):
        self.video, self.job = video, job

    def __len__(self) -> int:
        return len(self.video)

    def __iter__(self):
        for k, frame in enumerate(self.video):
            if self.job.cancelled.is_set():
                return
            yield frame
            self.job.done = k + 1
            self.job.session.changed()


class TrackJob(_Job):
    """Track `queries` (N, 3) through the session's recording on the CLI's own path
    (`track_recording`: the same tracks as `s3tracker track --queries ... [--fov auto]`)."""

    kind = "track"

    def __init__(self, session: "Session", video: OpenedVideo, tracker: str, tracker_options: dict,
                 queries: np.ndarray, fov):
        super().__init__(session)
        self.video, self.tracker, self.options, self.queries, self.fov = video, tracker, tracker_options, queries, fov
        self.total = len(video.frames)

    def work(self) -> None:
        from s3tracker.data.video import open_video
        from s3tracker.tracking import make_tracker
        from s3tracker.tracking.recorded import track_recording

        tracker = make_tracker(self.tracker, **self.options)
        result = track_recording(tracker, _Counted(open_video(self.video.path), self), self.queries, self.fov,
                                 name=self.video.name)
        if self.cancelled.is_set():
            self.state, self.message = "ended", "tracking was stopped"
            return
        self.session.keep(track_result(result, self.queries, self.video.name, self.tracker,
                                       self.session.dir / "result", video=self.video.key))
        self.state = "done"


class LiveJob(_Job):
    """Track a live source at the tracker's own rate (realtime: the newest frame), with
    points added and dropped while it runs (`DynamicSession`)."""

    kind = "live"

    def __init__(self, session: "Session", source: str, tracker: str, tracker_options: dict, grid: int,
                 fov: bool, timeout: float):
        super().__init__(session)
        self.source, self.tracker, self.options = source, tracker, tracker_options
        self.grid, self.use_fov, self.timeout = grid, fov, timeout
        self.width = self.height = 0
        self.frame: dict | None = None                  # the latest: t, jpeg, ids, points [[x, y, vis, prob]]
        self.frame_version = 0
        self._ops: list[tuple[str, object]] = []
        self._lock = threading.Lock()
        self._steps: dict[int, int] = {}                # source frame t -> the session's frame index

    def add(self, t: int | None, x: float, y: float) -> None:
        """Queue a point clicked at (x, y) px on source frame t (None: the latest)."""
        if self.state != "running" or not self.width:
            raise InputError("the live source is not running: start it first")
        if not (0 <= x <= self.width - 1 and 0 <= y <= self.height - 1):
            raise InputError(f"({x:g}, {y:g}) is outside the {self.width}x{self.height} frame")
        with self._lock:
            self._ops.append(("add", (t, x, y)))

    def drop(self, point_id: int) -> None:
        with self._lock:
            self._ops.append(("drop", int(point_id)))

    def _apply(self, session: DynamicSession) -> None:
        """Add and drop the points the page asked for since the last frame."""
        with self._lock:
            ops, self._ops = self._ops, []
        for op, arg in ops:
            if op == "add":
                t, x, y = arg
                step = self._steps.get(t, session.current) if t is not None else session.current
                session.add([[max(step, session.earliest), x, y]])
            elif arg in session.ids:
                session.drop([arg])

    def work(self) -> None:
        from s3tracker.data.fov import auto_fov, grid_in_mask
        from s3tracker.data.live import open_source
        from s3tracker.data.queries import grid_queries
        from s3tracker.tracking import make_tracker

        tracker = make_tracker(self.tracker, **self.options)
        source = open_source(self.source, realtime=True, timeout=self.timeout)
        try:
            self.width, self.height = source.width, source.height
            fov = auto_fov(source.peek().frame) if self.use_fov else None
            session = DynamicSession(tracker, history=LIVE_HISTORY)
            if self.grid:
                session.add(grid_queries(self.grid, self.width, self.height) if fov is None
                            else grid_in_mask(self.grid, fov.placement))
            rows: list[tuple] = []
            self.session.changed()
            for rec in source.frames(self.cancelled.is_set):
                self._apply(session)
                t0 = time.perf_counter()
                out = session.step(rec.frame)
                step_ms = (time.perf_counter() - t0) * 1000.0
                self._steps[rec.t] = session.t - 1
                self._steps = {k: v for k, v in self._steps.items() if v >= session.earliest}
                vis, prob = out.visible, out.visible_prob
                if fov is not None:
                    vis, prob = fov.hide_outside(out.xy, vis, prob)
                rows.append((rec.t, out.ids, out.xy, vis, prob, step_ms,
                             (time.perf_counter() - rec.received_s) * 1000.0))
                self.done = len(rows)
                points = [[float(x), float(y), bool(v), round(float(p), 3)] for (x, y), v, p in zip(out.xy, vis, prob)]
                self.frame = {"t": int(rec.t), "jpeg": jpeg(rec.frame), "ids": out.ids.tolist(), "points": points}
                self.frame_version += 1
                if len(rows) % 25 == 1:                 # the result so far, downloadable while it runs
                    self.session.keep(live_result(rows, session.queries, self.source, self.tracker,
                                                  self.session.dir / "result"))
                self.session.changed()
        finally:
            source.close()
        if rows:
            self.session.keep(live_result(rows, session.queries, self.source, self.tracker,
                                          self.session.dir / "result"))
        reason = source.end_reason or "end"
        if self.cancelled.is_set() or reason == "closed":
            self.state, self.message = "ended", f"stopped after {len(rows)} frames"
        elif reason == "end":
            self.state, self.message = "ended", f"the source ended after {len(rows)} frames"
        else:
            self.state = "failed"
            self.message = f"{source.end_message or 'the stream stopped'} ({len(rows)} frames tracked were kept)"


class Session:
    """A tab's state (see the module notes). `dir`: its own temporary folder."""

    def __init__(self, session_id: str, parent: Path):
        self.id = session_id
        self.dir = Path(tempfile.mkdtemp(prefix=f"session-{session_id[:8]}-", dir=parent))
        self.video: OpenedVideo | None = None
        self.job: _Job | None = None
        self.result: Result | None = None
        self.version = 0
        self.touched = time.monotonic()
        self._lock = threading.Lock()

    def changed(self) -> None:
        self.version += 1

    def keep(self, result: Result) -> None:
        """Make `result` the session's last result (it replaces the previous one)."""
        with self._lock:
            old, self.result = self.result, result
        if old is not None and old.folder != result.folder:
            shutil.rmtree(old.folder, ignore_errors=True)
        self.changed()

    def busy(self) -> bool:
        return self.job is not None and self.job.is_alive()

    def open(self, path: Path, name: str) -> OpenedVideo:
        """Open a recording; on failure the video shown before stays (InputError)."""
        if self.busy():
            raise InputError("a job is running in this tab: wait for it or stop it first")
        try:
            video = OpenedVideo(path, name)
        except InputError as exc:       # name the file as the page knows it, not the server's path
            raise InputError(str(exc).replace(str(path), name)) from None
        self.video = video
        self.changed()
        return video

    def track(self, tracker: str, tracker_options: dict, points: list, grid: int, fov: bool) -> TrackJob:
        """Start tracking the clicked points [[t, x, y], ...] and an N x N grid (0: none) on
        the opened recording, checked as the CLI checks them (InputError)."""
        from s3tracker.data.queries import read_queries
        from s3tracker.commands.queries import QuerySpec, prepare_queries

        if self.video is None:
            raise InputError("open a video first")
        if self.busy():
            raise InputError("a job is running in this tab: wait for it or stop it first")
        video = self.video
        clicked = np.zeros((0, 3))
        if points:
            qpath = self.dir / "clicked.json"
            qpath.write_text(json.dumps({"queries": points}), encoding="utf-8")
            try:
                clicked = read_queries(qpath, video.width, video.height, len(video.frames))
            except InputError as exc:
                raise InputError(str(exc).replace(f"{qpath}: ", "clicked points: ")) from None
        grid_q, field = np.zeros((0, 3)), None
        if grid:                        # the CLI's --grid N [--fov auto]
            spec = QuerySpec(grid=grid, fov="auto" if fov else None)
            grid_q, field = prepare_queries(spec, video.width, video.height, len(video.frames),
                                            lambda: _first_frame(video))
        elif fov:
            from s3tracker.data.fov import auto_fov

            field = auto_fov(_first_frame(video))
        queries = np.concatenate([clicked, grid_q]).astype(np.float64)
        if not len(queries):
            raise InputError("no query points: click on the frame to place some, or choose a grid")
        self.job = TrackJob(self, video, tracker, tracker_options, queries, field)
        self.job.start()
        self.changed()
        return self.job

    def live(self, source: str, tracker: str, tracker_options: dict, grid: int, fov: bool,
             timeout: float) -> LiveJob:
        if self.busy():
            raise InputError("a job is running in this tab: wait for it or stop it first")
        from s3tracker.data.live import is_live

        if not is_live(source.strip()):
            raise InputError(f"{source.strip()!r} is not a live source: give camera:N, /dev/videoN or a stream URL "
                             "(rtsp/rtmp/udp/tcp/srt/http(s)://...); open a recording above")
        self.job = LiveJob(self, source.strip(), tracker, tracker_options, grid, fov, timeout)
        self.job.start()
        self.changed()
        return self.job

    def live_job(self) -> LiveJob:
        if not isinstance(self.job, LiveJob) or not self.job.is_alive():
            raise InputError("the live source is not running: start it first")
        return self.job

    def stop(self) -> None:
        if self.job is not None:
            self.job.cancelled.set()

    def state(self) -> dict:
        """What the page shows: video, job, last result (JSON-able)."""
        return {"version": self.version, "video": self.video.info() if self.video else None,
                "job": self.job.info() if self.job else None,
                "result": self.result.info() if self.result else None}

    def close(self) -> None:
        self.stop()
        if self.job is not None:
            self.job.join(timeout=5)
        shutil.rmtree(self.dir, ignore_errors=True)


def _first_frame(video: OpenedVideo) -> np.ndarray:
    """The recording's first frame, decoded again as the CLI decodes it (for --fov auto)."""
    from s3tracker.data.video import open_video

    return next(iter(open_video(video.path)))
