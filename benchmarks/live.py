"""Live tracking under a real-time source: a 1280x1024 clip replayed at 30 fps over TCP on
127.0.0.1 into `s3tracker track --realtime`, for each tracker.

    .venv/bin/python benchmarks/live.py                                  # lk and s3, 10 s at 30 fps
    .venv/bin/python benchmarks/live.py --trackers lk --seconds 5 --size 640x512 --json live.json
    .venv/bin/python benchmarks/live.py --trackers s3 --device cuda      # on a GPU

The clip: `--clip-frames` (24) frames of the synthetic generator (seed 1500, an evaluation
seed, never used for training) played forwards and backwards ("ping-pong", so the motion
is continuous) for `--seconds` at `--fps`, encoded once with x264 (`tune=zerolatency`: no
B-frames, so the decoder holds no frame back) and muxed as MPEG-TS with the video PES
length written (so the demuxer need not wait for the next packet).

For each tracker a server thread on 127.0.0.1 accepts one connection and sends frame k's
bytes at t0 + k / fps; a child process runs the real command line,
`python -m s3tracker track tcp://127.0.0.1:PORT --realtime --grid G --tracker NAME --jsonl -`,
and this script reads its JSONL from a pipe and notes when each line arrives
(`time.perf_counter`, CLOCK_MONOTONIC, shared by both processes on Linux). Reported:

* delivered result rate: JSONL lines per second of stream;
* end-to-end latency: from sending frame t's first byte to its JSONL line's arrival here
  (median, P95; the first `--warmup` results, which include the model's warm-up, left out);
  it includes FFmpeg's H.264 parser, which hands a frame over when the next one starts
  (one frame interval, 33 ms at 30 fps);
* s3tracker's own latency (JSONL `latency_ms`: frame out of the decoder -> result ready);
* drop rate: frames skipped / frames up to the last one tracked;
* with lk among the trackers, each tracker's s3tracker median latency over lk's and its
  result rate over lk's, from the same run (the ratios to compare across hours).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import av
import numpy as np

from s3tracker.cli import parse_size

SEED = 1500
VIDEO_PID = 0x100


def make_stream(width: int, height: int, fps: float, seconds: float, clip_frames: int) -> list[bytes]:
    """Render, encode and mux the replayed stream -> one chunk of MPEG-TS bytes per frame."""
    from s3tracker.data.synthetic import render_clip

    frames = render_clip(SEED, clip_frames, width, height, crf=None).frames
    order = np.concatenate([np.arange(clip_frames), np.arange(clip_frames - 2, 0, -1)])
    n = int(round(seconds * fps))
    buf = io.BytesIO()
    with av.open(buf, "w", format="mpegts", options={"omit_video_pes_length": "0"}) as c:
        s = c.add_stream("libx264", rate=int(round(fps)))
        s.width, s.height, s.pix_fmt = width, height, "yuv420p"
        s.options = {"tune": "zerolatency", "preset": "veryfast", "crf": "20", "g": str(int(round(fps)))}
        for k in range(n):
            frame = av.VideoFrame.from_ndarray(frames[order[k % len(order)]], format="rgb24")
            for pkt in s.encode(frame):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    data = buf.getvalue()
    starts = [i for i in range(0, len(data), 188)
              if data[i + 1] & 0x40 and ((data[i + 1] & 0x1F) << 8 | data[i + 2]) == VIDEO_PID]
    cuts = starts[1:] + [len(data)]
    return [data[a:b] for a, b in zip([0] + cuts[:-1], cuts)]


class Replay(threading.Thread):
    """Send chunk k to the first client of 127.0.0.1:port at t0 + k / fps, then close."""

    def __init__(self, chunks: list[bytes], fps: float):
        super().__init__(daemon=True)
        self.chunks, self.fps = chunks, fps
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.sock.settimeout(300)
        self.url = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.sent_at: list[float] = []
        self.start()

    def run(self) -> None:
        conn, _ = self.sock.accept()
        self.sock.close()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        t0 = time.perf_counter()
        try:
            for k, chunk in enumerate(self.chunks):
                time.sleep(max(0.0, t0 + k / self.fps - time.perf_counter()))
                self.sent_at.append(time.perf_counter())
                conn.sendall(chunk)
        finally:
            conn.close()


def run_one(chunks: list[bytes], args: argparse.Namespace, tracker: str) -> dict:
    replay = Replay(chunks, args.fps)
    cmd = [sys.executable, "-m", "s3tracker", "track", replay.url, "--realtime", "--grid", str(args.grid),
           "--tracker", tracker, "--jsonl", "-", "--timeout", "120"]
    if args.device and tracker.startswith("s3"):
        cmd += ["--device", args.device]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
    arrivals: list[tuple[float, dict]] = []
    for line in proc.stdout:
        arrivals.append((time.perf_counter(), json.loads(line)))
    err = proc.stderr.read()
    proc.wait()
    if proc.returncode != 0:
        raise SystemExit(f"{tracker}: s3tracker exited with {proc.returncode}: {err.strip()[-2000:]}")
    replay.join(timeout=5)
    sent = replay.sent_at
    t = np.array([r["t"] for _, r in arrivals])
    e2e = np.array([(at - sent[r["t"]]) * 1000 for at, r in arrivals])
    own = np.array([r["latency_ms"] for _, r in arrivals])
    keep = slice(args.warmup if len(t) > args.warmup else 0, None)     # too few results: keep them all
    stream_s = len(chunks) / args.fps
    return {
        "tracker": tracker, "points": len(arrivals[0][1]["points"]), "frames_sent": len(chunks),
        "results": len(t), "result_rate_hz": len(t) / stream_s,
        "drop_rate": float(1 - len(t) / (t[-1] + 1)),
        "e2e_latency_ms": {"median": float(np.median(e2e[keep])), "p95": float(np.percentile(e2e[keep], 95))},
        "s3tracker_latency_ms": {"median": float(np.median(own[keep])), "p95": float(np.percentile(own[keep], 95))},
        "timed_results": len(e2e[keep]),
        "summary": err.strip().splitlines()[-1] if err.strip() else "",
    }


def add_ratios(rows: list[dict]) -> None:
    """Each row's s3tracker median latency over lk's and its result rate over lk's, lk run in
    the same invocation (the figures to compare across hours of a shared machine); None
    without an lk row."""
    lk = next((r for r in rows if r["tracker"] == "lk"), None)
    for r in rows:
        r["latency_ratio_to_lk"] = r["s3tracker_latency_ms"]["median"] / lk["s3tracker_latency_ms"]["median"] \
            if lk else None
        r["rate_ratio_to_lk"] = r["result_rate_hz"] / lk["result_rate_hz"] if lk else None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trackers", nargs="+", default=["lk", "s3"])
    p.add_argument("--size", type=parse_size, default=(1280, 1024))
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--clip-frames", type=int, default=24, help="frames rendered (replayed ping-pong)")
    p.add_argument("--grid", type=int, default=10, help="track a G x G grid (default 10: 100 points)")
    p.add_argument("--warmup", type=int, default=5, help="results left out of the latency statistics")
    p.add_argument("--device", choices=["cpu", "cuda"])
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args()
    w, h = args.size
    t0 = time.perf_counter()
    chunks = make_stream(w, h, args.fps, args.seconds, args.clip_frames)
    print(f"stream: {w}x{h}, {len(chunks)} frames at {args.fps:g} fps ({sum(map(len, chunks)) / 1e6:.1f} MB), "
          f"made in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    rows = [run_one(chunks, args, name) for name in args.trackers]
    add_ratios(rows)
    print(f"\n{w}x{h} at {args.fps:g} fps for {args.seconds:g} s over TCP on 127.0.0.1, --realtime, "
          f"{args.grid}x{args.grid} grid; {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs\n")
    print("| tracker | results/s | drop rate | end-to-end ms median | P95 | s3tracker ms median | P95 "
          "| s3tracker median × lk | results/s ÷ lk |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        e, o = r["e2e_latency_ms"], r["s3tracker_latency_ms"]
        ratios = " | ".join("–" if r[k] is None else f"{r[k]:.2f}" for k in ("latency_ratio_to_lk", "rate_ratio_to_lk"))
        print(f"| {r['tracker']} | {r['result_rate_hz']:.1f} | {100 * r['drop_rate']:.1f} % | {e['median']:.1f} | "
              f"{e['p95']:.1f} | {o['median']:.1f} | {o['p95']:.1f} | {ratios} |")
    if args.json:
        args.json.write_text(json.dumps({"size": [w, h], "fps": args.fps, "seconds": args.seconds, "rows": rows},
                                        indent=2))


if __name__ == "__main__":
    main()
