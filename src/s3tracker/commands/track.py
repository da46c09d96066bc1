"""`s3tracker track`: a recording in one call, a live source (or a recording frame by frame)
through `commands.live`, a stereo pair through `commands.stereo`."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np

from s3tracker.commands.outputs import announce, check_outputs
from s3tracker.commands.queries import QuerySpec, prepare_queries
from s3tracker.errors import InputError, write_npz

NO_OUTPUT = ("the following arguments are required: --output (or --jsonl PATH, - for standard output, for "
             "results frame by frame)")
"""The refusal of a request that writes no tracks (a recording's, or a stream's without --jsonl)."""

STREAM_ONLY = ("jsonl", "frames", "duration", "pace", "realtime")
"""Request fields that take the frame-by-frame path (`commands.live`) on a recording too."""


@dataclass(frozen=True)
class TrackRequest:
    """What `s3tracker track` was asked (the CLI's help says what each is): source (a video,
    image folder, camera:N, stream URL or '-'), points, tracker and its options (keywords of
    `make_tracker`), the outputs (npz, overlay mp4, JSONL or '-'), stereo (with disparity
    "s3" or "sgbm" on device), and the live settings (realtime, pace, duration s, frames,
    timeout s, source_options for the demuxer)."""

    source: str
    points: QuerySpec
    tracker: str = "s3"
    tracker_options: dict = field(default_factory=dict)
    output: str | None = None
    overlay: str | None = None
    jsonl: str | None = None
    stereo: bool = False
    disparity: str | None = None
    device: str | None = None
    realtime: bool = False
    pace: bool = False
    duration: float | None = None
    frames: int | None = None
    timeout: float | None = None
    source_options: dict = field(default_factory=dict)

    def streams(self) -> bool:
        """True when the frame-by-frame path is taken: a live source, or a recording with
        --jsonl, --frames, --duration, --pace or --realtime."""
        from s3tracker.data.live import is_live

        return is_live(self.source) or any(getattr(self, k) not in (None, False) for k in STREAM_ONLY)


def run(req: TrackRequest) -> int:
    """Run the request -> the exit status (`commands.live` says when it is not 0)."""
    if req.disparity and not req.stereo:
        raise InputError("--disparity applies to --stereo only")
    if req.stereo:
        if req.streams():
            raise InputError("--stereo takes a recorded STIR sequence or SurgT case, not a live source or "
                             "--jsonl/--frames/--pace/--realtime/--duration")
        if not req.output:
            raise InputError("the following arguments are required: --output")
        from s3tracker.commands.stereo import track_stereo

        return track_stereo(req)
    if req.streams():
        from s3tracker.commands.live import track_stream

        return track_stream(req)
    if req.timeout is not None or req.source_options:
        flag = "--timeout" if req.timeout is not None else "--source-option"
        raise InputError(f"{flag} applies to live sources (camera:N, /dev/videoN, a stream URL, '-') only")
    if not req.output:
        raise InputError(NO_OUTPUT)
    return _track_recording(req)


def _track_recording(req: TrackRequest) -> int:
    from s3tracker.data.video import open_video
    from s3tracker.tracking import make_tracker
    from s3tracker.tracking.overlay import write_overlay
    from s3tracker.tracking.recorded import npz_arrays, track_recording

    video = open_video(req.source)
    queries, fov = prepare_queries(req.points, video.width, video.height, len(video), lambda: next(iter(video)))
    tracker = make_tracker(req.tracker, **req.tracker_options)
    check_outputs(req.output, req.overlay)
    result = track_recording(tracker, video, queries, fov, progress=sys.stderr.isatty(), name=req.source)
    write_npz(req.output, **npz_arrays(result, queries))
    if req.overlay:
        write_overlay(video, result.tracks, result.visible, req.overlay, fps=video.fps, query_t=queries[:, 0])
    announce(req.output, f"{len(queries)} points, {len(result.tracks)} frames, "
                         f"median {np.median(result.latency_ms):.1f} ms/frame", req.overlay)
    return 0
