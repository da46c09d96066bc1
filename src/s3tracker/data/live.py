"""Live sources: cameras, network streams and standard input, read by a reader thread.

    with open_source("udp://127.0.0.1:5000") as source:      # or camera:0, /dev/video0, -, a file
        for t, pts_s, frame in source:                       # frame (H, W, 3) uint8 RGB
            ...

SOURCE may be

* ``camera:N`` (V4L2 ``/dev/videoN`` on Linux, AVFoundation device N on macOS, DirectShow
  ``video=N`` on Windows) or a ``/dev/videoN`` path;
* a URL that FFmpeg opens: ``rtsp://``, ``rtmp://``, ``udp://``, ``tcp://``, ``srt://``,
  ``http(s)://``, ...;
* ``-``: a container stream (MPEG-TS, Matroska, mp4 with its index first, ...) on standard
  input;
* a video file or frame folder (as `open_video` takes), so one loop serves recordings too.

A reader thread opens the source, decodes and converts to RGB, so decoding overlaps
tracking. What it hands over:

* ``t``: the index of the frame among those received (0 = the first frame received);
* ``pts_s``: the source's own timestamp in seconds (None where the source gives none);
* the frame itself, and (through `LiveSource.frames`) the `time.perf_counter()` at which it
  left the decoder (`received_s`) and whether the decoder flagged it as corrupt.

Two hand-over modes:

* default (lossless): every frame is delivered, through a bounded buffer (at most
  `buffer_frames`, by default about 256 MB of frames). When the buffer is full the reader
  waits: a pipe or a TCP stream is then slowed down, while a camera or a UDP stream loses
  frames upstream, before they reach s3tracker. `backpressure_s` says how long it waited.
* ``realtime=True``: the reader never waits, and the consumer gets the oldest waiting
  frame that is at most one frame interval old (1 / fps; 1/30 s when the rate is unknown),
  or else the newest: older frames are dropped (counted in `dropped`; their ``t`` is
  skipped). At most `REALTIME_FRAMES` frames wait; the oldest goes when one more arrives.
  So a tracker that keeps up on average tracks every frame despite jittery arrival, and
  one that falls behind tracks the newest frames, never a backlog.

``pace=True`` delivers frames no faster than their timestamps (as ``ffmpeg -re``), which
replays a file or a piped recording as if it were live.

Faults never raise while iterating: iteration just ends, and `end_reason` says why:
``"end"`` (the source ended, e.g. standard input closed), ``"stalled"`` (no frame for
`timeout` seconds), ``"broken"`` (a read error, e.g. a connection reset, or a run of
undecodable data), ``"size"`` (the frame size changed) or ``"closed"`` (`close` was
called); `end_message` is a one-line explanation for the last three. Garbage in a stream
that the demuxer and decoder recover from is counted (`corrupt_packets`, `decode_errors`,
frames flagged ``corrupt``) but does not end it. Opening fails with `InputError` (one
line) when the source cannot be opened or yields no frame within `timeout` seconds.
"""

from __future__ import annotations

import collections
import re
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

import av
import numpy as np

from s3tracker.errors import InputError

DEFAULT_TIMEOUT_S = 10.0
"""Seconds without a frame after which a source counts as stalled (and opening fails)."""

BUFFER_BYTES = 256 * 2**20
"""Memory the lossless buffer may hold by default (bytes of RGB frames)."""

REALTIME_FRAMES = 4
"""Frames that may wait in realtime mode (the oldest is dropped when one more arrives)."""

MAX_DECODE_ERRORS = 100
"""Consecutive packets that fail to decode after which a stream counts as broken."""

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
_CAMERA = re.compile(r"^camera:(.+)$")
_DEV_VIDEO = re.compile(r"^/dev/video\d+$")
_POLL_S = 0.05            # the consumer's wait slice: signals and stop requests are seen this often


class LiveFrame(NamedTuple):
    """One frame as delivered by a `LiveSource`."""

    t: int                  # index among the frames received (0 = first)
    pts_s: float | None     # the source's timestamp, seconds (None if it has none)
    frame: np.ndarray       # (H, W, 3) uint8 RGB
    received_s: float       # time.perf_counter() when the frame left the decoder
    corrupt: bool           # the demuxer or decoder flagged the frame's data as damaged


def is_live(source: str | Path) -> bool:
    """True for a camera (``camera:N``, ``/dev/videoN``), a URL or ``-`` (standard input):
    sources with no known length that `open_video` does not read."""
    s = str(source)
    return s == "-" or bool(_CAMERA.match(s) or _DEV_VIDEO.match(s) or _URL.match(s))


def describe(source: str | Path) -> str:
    """A short name of a source for messages."""
    s = str(source)
    return "standard input" if s == "-" else s


def _strerror(exc: BaseException) -> str:
    """An FFmpeg/OS error as a short phrase, without its errno number or repeated URL."""
    text = str(getattr(exc, "strerror", None) or exc or exc.__class__.__name__).strip()
    if len(text) > 1 and text[0].isupper() and text[1].islower():     # "Connection refused" -> "connection ..."
        text = text[0].lower() + text[1:]
    return text


def _open_container(source: str, options: dict[str, str], timeout: float):
    """Open a live source with PyAV -> an input container."""
    opts = dict(options)
    # no 20-frame frame-rate probe before the first frame is handed over (it costs 20 frames of latency)
    kwargs: dict = {"timeout": (timeout, timeout), "container_options": {"fpsprobesize": "0"}}
    cam = _CAMERA.match(source)
    if source == "-":
        return av.open("pipe:0", options=opts, **kwargs)
    if cam or _DEV_VIDEO.match(source):
        dev = cam.group(1) if cam else source
        if sys.platform.startswith("linux"):
            path = f"/dev/video{dev}" if cam else dev
            if not Path(path).exists():
                raise InputError(f"no such camera: {source} ({path} does not exist)")
            return av.open(path, format="v4l2", options=opts, **kwargs)
        if sys.platform == "darwin":
            return av.open(str(dev), format="avfoundation", options={"framerate": "30", **opts}, **kwargs)
        if sys.platform == "win32":
            return av.open(f"video={dev}", format="dshow", options=opts, **kwargs)
        raise InputError(f"{source}: cameras are supported on Linux, macOS and Windows only")
    if source.lower().startswith("udp://"):
        # a slow consumer must not end the stream: FFmpeg's receive buffer overrun is fatal by default
        opts = {"overrun_nonfatal": "1", "fifo_size": "100000", **opts}
    return av.open(source, options=opts, **kwargs)


class LiveSource:
    """A live source (or a recording) read by a background thread; see the module notes.

    Attributes once open: `width`, `height` (pixels), `fps` (float, the source's nominal
    rate, or None), `name`; counters `received` (frames decoded), `dropped` (realtime mode:
    frames skipped as stale), `corrupt_packets`, `decode_errors`, `backpressure_s`,
    `missing` (frames absent from the source's timestamps: lost upstream or to damaged
    data); `end_reason` / `end_message` once iteration has ended.
    """

    def __init__(self, source: str | Path, *, realtime: bool = False, pace: bool = False,
                 timeout: float = DEFAULT_TIMEOUT_S, options: dict[str, str] | None = None,
                 buffer_frames: int | None = None):
        if not timeout > 0:
            raise ValueError(f"timeout must be positive, got {timeout}")
        self.source = str(source)
        self.name = describe(source)
        self.live = is_live(self.source)
        self.realtime, self.pace, self.timeout = bool(realtime), bool(pace), float(timeout)
        self.options = dict(options or {})
        self._buffer_frames = buffer_frames
        self.width = self.height = 0
        self.fps: float | None = None
        self.stale_s = 1.0 / 30                 # realtime: a waiting frame older than this is skipped
        self.received = self.dropped = self.corrupt_packets = self.decode_errors = self.missing = 0
        self._prev_pts: float | None = None
        self.backpressure_s = 0.0
        self.end_reason: str | None = None
        self.end_message: str | None = None

        self._cond = threading.Condition()
        self._queue: collections.deque[LiveFrame] = collections.deque()
        self._capacity = 1
        self._reader_done = False          # the reader has delivered its last frame
        self._reader_reason: tuple[str, str | None] = ("end", None)
        self._open_error: BaseException | None = None
        self._stop = False
        self._last_arrival = time.perf_counter()
        self._first: LiveFrame | None = None   # a frame taken by `peek`, delivered first
        # a URL's reader times out by itself and then flushes the decoder: let it, before calling a stall
        self._grace = 0.5 if _URL.match(self.source) else 0.0

        video = None
        if not self.live:
            from s3tracker.data.video import open_video

            video = open_video(self.source)          # InputError for a missing or undecodable file
            if video.path.is_dir():                  # a frame folder: the Video reads it
                self.fps = video.fps
            else:
                self.source = str(video.path)        # a STIR sequence folder -> its mp4
                video = None
        self._thread = threading.Thread(target=self._run, args=(video,), name=f"s3tracker-reader[{self.name}]",
                                        daemon=True)
        self._thread.start()
        self._wait_first()

    # ------------------------------------------------------------------ reader thread

    def _run(self, video) -> None:
        try:
            if video is not None:
                self._read_folder(video)
            else:
                self._read_container()
        except BaseException as exc:            # never let the thread die silently
            if self.received == 0:
                self._open_error = exc
            self._finish("broken", f"{self.name}: reading stopped after {self.received} frames "
                                   f"({exc.__class__.__name__}: {_strerror(exc)})")
            return
        self._finish(*self._reader_reason)

    def _read_folder(self, video) -> None:
        for i, img in enumerate(video):
            if self._stop:
                return
            if not self._deliver(img, i / video.fps, False):
                return

    def _read_container(self) -> None:
        try:
            container = (_open_container(self.source, self.options, self.timeout) if self.live
                         else av.open(self.source, options=self.options))
        except InputError as exc:
            self._open_error = exc
            return
        except av.error.ExitError:
            self._open_error = InputError(f"{self.name}: no stream arrived within {self.timeout:g} s "
                                          "(nothing sent, or the wrong address?)")
            return
        except FileNotFoundError:
            self._open_error = InputError(f"cannot open {self.name}: no such file, device or stream")
            return
        except (av.error.FFmpegError, OSError) as exc:
            what = ("standard input holds no video container FFmpeg can read" if self.source == "-"
                    else f"cannot open {self.name}")
            self._open_error = InputError(f"{what}: {_strerror(exc)}")
            return
        with container:
            if not container.streams.video:
                self._open_error = InputError(f"{self.name}: no video stream in the source")
                return
            stream = container.streams.video[0]
            stream.thread_type = "SLICE" if self.live else "AUTO"     # frame threads add frames of latency
            rate = stream.average_rate or stream.codec_context.framerate or stream.guessed_rate
            self.fps = float(rate) if rate else None
            self._demux(container, stream)

    def _demux(self, container, stream) -> None:
        failures = 0
        try:
            for packet in container.demux(stream):
                if self._stop:
                    self._reader_reason = ("closed", None)
                    return
                if packet.is_corrupt:
                    self.corrupt_packets += 1
                try:
                    frames = packet.decode()
                except av.error.ExitError:
                    raise
                except av.error.FFmpegError:
                    self.decode_errors += 1
                    failures += 1
                    if failures >= MAX_DECODE_ERRORS:
                        self._reader_reason = ("broken", f"{self.name}: {failures} packets in a row could not "
                                                         f"be decoded after {self.received} frames")
                        return
                    continue
                failures = 0
                for f in frames:
                    if not self._deliver_av(f, packet.is_corrupt):
                        return
            self._reader_reason = ("end", None)
            return
        except av.error.ExitError:               # PyAV's read timeout: nothing arrived for `timeout` s
            self._reader_reason = ("stalled", f"{self.name}: no data for {self.timeout:g} s after "
                                              f"{self.received} frames; the source stalled or stopped")
        except (av.error.FFmpegError, OSError) as exc:
            self._reader_reason = ("broken", f"{self.name}: the stream broke after {self.received} frames "
                                             f"({_strerror(exc)})")
        try:                                     # frames still inside the decoder
            for f in stream.codec_context.decode(None):
                if not self._deliver_av(f, False):
                    return
        except (av.error.FFmpegError, OSError):
            pass

    def _deliver_av(self, f: "av.VideoFrame", packet_corrupt: bool) -> bool:
        img = f.to_ndarray(format="rgb24")
        pts_s = float(f.time) if f.time is not None else None
        return self._deliver(img, pts_s, bool(packet_corrupt or getattr(f, "is_corrupt", False)))

    def _deliver(self, img: np.ndarray, pts_s: float | None, corrupt: bool) -> bool:
        """Hand one frame over; False when reading must stop (size change, close)."""
        h, w = img.shape[:2]
        if self.received == 0:
            self.height, self.width = h, w
            per = max(1, img.nbytes)
            self._capacity = REALTIME_FRAMES if self.realtime else (
                self._buffer_frames or int(np.clip(BUFFER_BYTES // per, 4, 128)))
            self.stale_s = 1.0 / self.fps if self.fps else 1.0 / 30
            self._pace0 = (time.perf_counter(), pts_s)
        elif (h, w) != (self.height, self.width):
            self._reader_reason = ("size", f"{self.name}: frame {self.received} is {w}x{h}, earlier frames are "
                                           f"{self.width}x{self.height}; the stream's frame size changed")
            return False
        if pts_s is not None:
            if self._prev_pts is not None and self.fps:
                self.missing += max(0, round((pts_s - self._prev_pts) * self.fps) - 1)
            self._prev_pts = pts_s
        if self.pace:
            self._sleep_until_due(pts_s)
        rec = LiveFrame(self.received, pts_s, img, time.perf_counter(), corrupt)
        with self._cond:
            if self.realtime:
                if len(self._queue) >= self._capacity:
                    self._queue.popleft()
                    self.dropped += 1
            else:
                t_wait = None
                while len(self._queue) >= self._capacity and not self._stop:
                    t_wait = t_wait or time.perf_counter()
                    self._cond.wait(_POLL_S)
                if t_wait is not None:
                    self.backpressure_s += time.perf_counter() - t_wait
                if self._stop:
                    self._reader_reason = ("closed", None)
                    return False
            self._queue.append(rec)
            self.received += 1
            self._last_arrival = rec.received_s
            self._cond.notify_all()
        return True

    def _sleep_until_due(self, pts_s: float | None) -> None:
        wall0, pts0 = self._pace0
        if pts_s is not None and pts0 is not None:
            offset = pts_s - pts0
        else:
            offset = self.received / (self.fps or 25.0)
        while not self._stop:
            left = wall0 + offset - time.perf_counter()
            if left <= 0:
                return
            time.sleep(min(left, _POLL_S))

    def _finish(self, reason: str, message: str | None) -> None:
        with self._cond:
            if not self._reader_done:
                self._reader_done = True
                self._reader_reason = (reason, message)
            self._cond.notify_all()

    # ------------------------------------------------------------------ consumer side

    def _wait_first(self) -> None:
        """Block until the first frame (or a failure); `InputError` if none comes."""
        deadline = time.perf_counter() + self.timeout
        with self._cond:
            while not self._queue and not self._reader_done and self._open_error is None:
                left = deadline - time.perf_counter()
                if left <= 0:
                    break
                self._cond.wait(min(left, _POLL_S))
            if self._queue:
                return
        self._stop = True
        if self._open_error is not None:
            err = self._open_error
            raise err if isinstance(err, InputError) else InputError(f"cannot open {self.name}: {_strerror(err)}")
        if self._reader_done:
            reason, message = self._reader_reason
            raise InputError(message if message and reason != "end" else f"{self.name}: the source ended "
                             "before any frame could be decoded")
        raise InputError(f"{self.name}: no frame arrived within {self.timeout:g} s")

    def next_frame(self, should_stop: Callable[[], bool] | None = None) -> LiveFrame | None:
        """The next frame (lossless mode; realtime: the next one not stale); None when the source
        has ended, stalled (no frame for `timeout` s) or `should_stop()` became true. Waits
        in slices of 50 ms, so signals and stop requests are seen promptly."""
        if self._first is not None:
            rec, self._first = self._first, None
            return rec
        with self._cond:
            while True:
                if self._queue:
                    if self.realtime:           # skip stale frames when a newer one waits
                        now = time.perf_counter()
                        while len(self._queue) > 1 and now - self._queue[0].received_s > self.stale_s:
                            self._queue.popleft()
                            self.dropped += 1
                    rec = self._queue.popleft()
                    self._cond.notify_all()
                    return rec
                if self.end_reason is not None:
                    return None
                if self._reader_done:
                    self.end_reason, self.end_message = self._reader_reason
                    return None
                if self._stop or (should_stop is not None and should_stop()):
                    self._end("closed", None)
                    return None
                idle = time.perf_counter() - self._last_arrival
                if idle > self.timeout + self._grace:
                    self._end("stalled", f"{self.name}: no frame for {self.timeout:g} s after {self.received} "
                                         "frames; the source stalled or stopped")
                    return None
                self._cond.wait(min(_POLL_S, self.timeout + self._grace - idle + 1e-3))

    def peek(self) -> LiveFrame:
        """The first frame, without consuming it (it is delivered first by `frames`)."""
        if self._first is None:
            rec = self.next_frame()
            if rec is None:
                raise InputError(self.end_message or f"{self.name}: the source ended before any frame")
            self._first = rec
        return self._first

    def frames(self, should_stop: Callable[[], bool] | None = None) -> Iterator[LiveFrame]:
        """Iterate `LiveFrame` records until the source ends, stalls, breaks or
        `should_stop()` is true (checked while waiting for a frame)."""
        while (rec := self.next_frame(should_stop)) is not None:
            yield rec

    def __iter__(self) -> Iterator[tuple[int, float | None, np.ndarray]]:
        """Yield (t, pts_s, frame (H, W, 3) uint8 RGB)."""
        for rec in self.frames():
            yield rec.t, rec.pts_s, rec.frame

    def _end(self, reason: str, message: str | None) -> None:
        self.end_reason, self.end_message = reason, message
        self._stop = True
        self._cond.notify_all()

    def close(self) -> None:
        """Stop reading (the reader thread ends at its next packet) and drop buffered frames."""
        with self._cond:
            if self.end_reason is None:
                self._end("closed", None)
            self._stop = True
            self._queue.clear()
            self._cond.notify_all()
        self._thread.join(timeout=0.5)

    def __enter__(self) -> "LiveSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"LiveSource({self.name!r}, {self.width}x{self.height}, fps={self.fps}, "
                f"realtime={self.realtime}, received={self.received}, dropped={self.dropped})")


def open_source(source: str | Path, *, realtime: bool = False, pace: bool = False,
                timeout: float = DEFAULT_TIMEOUT_S, options: dict[str, str] | None = None,
                buffer_frames: int | None = None) -> LiveSource:
    """Open a camera, stream URL, ``-`` (standard input), video file or frame folder.

    Returns a `LiveSource` (iterate it for ``(t, pts_s, frame)``; close it, or use it as a
    context manager). `realtime`: when the consumer falls behind, skip frames older than
    one frame interval in favour of newer ones (dropped, never queued without bound). `pace`: deliver frames no faster
    than their timestamps. `timeout`: seconds to wait for the first frame and, later,
    without a frame before the source counts as stalled. `options`: FFmpeg options for
    the input (e.g. ``{"rtsp_transport": "tcp"}``, ``{"video_size": "1280x1024"}``).
    `InputError` (one line) if the source cannot be opened or sends no frame in time.
    """
    return LiveSource(source, realtime=realtime, pace=pace, timeout=timeout, options=options,
                      buffer_frames=buffer_frames)
