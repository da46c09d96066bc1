"""`s3tracker track` frame by frame: a live source, or a recording with `--jsonl`,
`--frames`, `--duration`, `--pace` or `--realtime` (`tracking.live.track_live`): JSONL as it
goes, the npz and overlay on any stop, a summary line, and the exit status: 0 when the source
ended or a limit was reached; 2, after a warning and with every output written, when the
stream stalled (no frame for --timeout seconds), broke, changed its frame size or the
tracker failed; 130 after Ctrl-C and 143 after SIGTERM, outputs written.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import threading
import warnings

import numpy as np

from s3tracker.commands.outputs import announce, check_outputs
from s3tracker.commands.queries import prepare_queries
from s3tracker.commands.track import NO_OUTPUT, TrackRequest
from s3tracker.data.live import LiveSource, is_live, open_source
from s3tracker.errors import InputError
from s3tracker.tracking.live import END_TEXT, EXIT, FAULTS, FrameResult, JsonlWriter, LiveOverlay, LiveTrack, track_live


class _Signals:
    """SIGINT/SIGTERM set a flag (the run stops after the current frame and writes its
    outputs); a second Ctrl-C raises KeyboardInterrupt at once."""

    def __init__(self):
        self.received: int | None = None
        self._old: dict[int, object] = {}

    def __call__(self) -> bool:
        return self.received is not None

    def _handle(self, signum, _frame) -> None:
        if self.received == signal.SIGINT and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.received = signum

    def __enter__(self) -> "_Signals":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _summary(run: LiveTrack, req: TrackRequest) -> str:
    s = run.stats()
    lat = s["latency_ms"]
    parts = [f"{len(run.queries)} points", f"{s['frames_tracked']} of the {s['frames_received']} frames received "
                                           "tracked"]
    if req.realtime or s["frames_skipped"]:
        parts.append(f"{s['frames_skipped']} skipped ({100 * s['drop_rate']:.1f} %)")
    if s["step_ms"]["median"] is not None:
        parts.append(f"tracking {s['step_ms']['median']:.1f} ms a frame (median; P95 {s['step_ms']['p95']:.1f})")
    if lat["median"] is not None:
        parts.append(f"end-to-end latency, decoder to result, with any wait in the queue {lat['median']:.1f} ms "
                     f"(median; P95 {lat['p95']:.1f})")
    if s["result_rate_hz"]:
        parts.append(f"{s['result_rate_hz']:.1f} results/s")
    return f"{', '.join(parts)}; {END_TEXT[run.end]}"


def _timeout(req: TrackRequest) -> float:
    """The request's live settings checked -> the stall timeout, s."""
    live = is_live(req.source)
    if not req.output and not req.jsonl:
        raise InputError(NO_OUTPUT)
    if not live:
        if req.realtime and not req.pace:
            raise InputError("--realtime on a recording would skip almost every frame: add --pace to replay "
                             "it at its own frame rate")
        if req.timeout is not None:
            raise InputError("--timeout applies to live sources (camera, stream, '-') only")
    if req.duration is not None and not (math.isfinite(req.duration) and req.duration > 0):
        raise InputError(f"--duration must be a positive number of seconds, got {req.duration}")
    timeout = 10.0 if req.timeout is None else req.timeout
    if not (math.isfinite(timeout) and timeout > 0):
        raise InputError(f"--timeout must be a positive number of seconds, got {req.timeout}")
    if req.source == "-" and os.isatty(0):
        raise InputError("standard input is a terminal: pipe a stream into it (e.g. ffmpeg ... -f mpegts - | "
                         "s3tracker track - ...)")
    return timeout


def track_stream(req: TrackRequest) -> int:
    """`s3tracker track` through a `LiveSource` (the module notes say the exit status)."""
    from s3tracker.tracking import make_tracker

    timeout = _timeout(req)
    check_outputs(req.output, req.overlay, req.jsonl)
    tracker = make_tracker(req.tracker, **req.tracker_options)
    num_frames = None
    if not is_live(req.source):
        from s3tracker.data.video import open_video

        num_frames = len(open_video(req.source))
    # before the first frame a stop loses nothing: Ctrl-C and SIGTERM keep their usual effect until then
    source = open_source(req.source, realtime=req.realtime, pace=req.pace, timeout=timeout, options=req.source_options)
    with _Signals() as signals:
        with contextlib.ExitStack() as stack:
            stack.callback(source.close)
            queries, fov = prepare_queries(req.points, source.width, source.height, num_frames,
                                           lambda: source.peek().frame)
            jsonl = JsonlWriter(req.jsonl) if req.jsonl else None
            if jsonl is not None:
                stack.callback(jsonl.close)
            overlay = LiveOverlay(req.overlay) if req.overlay else None
            user_t = np.round(queries[:, 0]).astype(np.int64)
            progress = None
            if sys.stderr.isatty():
                from tqdm import tqdm

                progress = tqdm(total=num_frames, desc=f"track[{req.tracker}]", unit="frame", leave=False)
                stack.callback(progress.close)

            def on_result(r: FrameResult) -> None:
                if jsonl is not None:
                    jsonl.write(r)
                if overlay is not None:
                    overlay.write(r, user_t <= r.t)
                if progress is not None:
                    progress.update(1)

            try:
                run = track_live(source, tracker, queries, fov=fov, max_frames=req.frames, duration=req.duration,
                                 should_stop=signals, on_result=on_result)
            except BaseException:
                if overlay is not None:
                    overlay.abort()
                raise
            if signals.received is not None and run.end in ("closed", "end", "stalled"):
                run.end, run.message = ("interrupted" if signals.received == signal.SIGINT else "terminated"), None
            source.close()
            try:
                if req.output:
                    run.save_npz(req.output)
            finally:
                if overlay is not None:
                    overlay.commit()
    _report(run, req, source, overlay)
    return EXIT.get(run.end, 2 if run.end in FAULTS else 0)


def _report(run: LiveTrack, req: TrackRequest, source: LiveSource, overlay: LiveOverlay | None) -> None:
    if run.message:
        warnings.warn(f"{run.message}; {len(run)} frames tracked before it were kept and written")
    extra = run.extra
    damaged = int(run.corrupt.sum())
    if extra["corrupt_packets"] or extra["decode_errors"] or damaged or extra["missing"]:
        warnings.warn(f"{source.name}: damaged or missing data in the stream ({extra['corrupt_packets']} corrupt "
                      f"packets, {extra['decode_errors']} undecodable, {damaged} tracked frames flagged corrupt, "
                      f"{extra['missing']} frames missing from the timestamps); the npz 'corrupt' and the JSONL "
                      "mark flagged frames, pts_s shows the gaps")
    if not req.realtime and extra["backpressure_s"] > 0.5 and source.live:
        warnings.warn(f"the tracker fell behind {source.name} (the reader waited {extra['backpressure_s']:.1f} s "
                      "on a full buffer; a camera or UDP stream loses frames upstream then): use --realtime "
                      "for bounded latency")
    late = np.flatnonzero(np.round(run.queries[:, 0]) > (run.t[-1] if len(run) else -1))
    if len(late):
        warnings.warn(f"{len(late)} queries never started (the first has t = {run.queries[late[0], 0]:g}, "
                      f"the last frame tracked is {run.t[-1] if len(run) else 'none'})")
    announce(req.output or req.jsonl, _summary(run, req), req.overlay if overlay and overlay.frames_written else None,
             out=sys.stderr if req.jsonl == "-" else sys.stdout)
