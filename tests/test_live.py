"""Live sources: real MPEG-TS streams over TCP and UDP on 127.0.0.1 (never another address),
a pipe on standard input, an abrupt server stop, a packet lost mid-frame, a frame size change, SIGTERM
mid-stream, realtime dropping, limits, and grids confined to the field of view.

Every server is a Python thread on the loopback interface that stops by itself after its
clip (a few seconds at most); every test is bounded by timeouts. The `lk` tracker keeps them
fast and free of torch.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from conftest import HANG_S, texture, write_moving_video
from s3tracker import open_source
from s3tracker.cli import main
from s3tracker.data.fov import auto_fov, grid_in_mask
from s3tracker.data.queries import grid_queries
from s3tracker.data.video import VideoWriter
from s3tracker.tracking import make_tracker
from s3tracker.tracking.base import OnlineSession, Tracker
from s3tracker.tracking.live import track_live

HOST = "127.0.0.1"             # loopback only
FRAMES, W, H = 40, 96, 80
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
VIDEO_PID = 0x100              # FFmpeg's mpegts muxer puts the first stream on PID 256


# --------------------------------------------------------------------------- clips and servers


def mpegts(mp4: Path) -> tuple[bytes, list[int]]:
    """Remux an mp4 into MPEG-TS -> (bytes, offsets): offsets[k] is where video frame k's PES
    starts (in decode order), so a server can send the stream frame by frame."""
    buf = io.BytesIO()
    with av.open(str(mp4)) as src, av.open(buf, "w", format="mpegts",
                                           options={"omit_video_pes_length": "0"}) as dst:
        ins = src.streams.video[0]
        out = dst.add_stream_from_template(ins)
        for pkt in src.demux(ins):
            if pkt.dts is None:
                continue
            pkt.stream = out
            dst.mux(pkt)
    data = buf.getvalue()
    starts = [i for i in range(0, len(data), 188)
              if data[i + 1] & 0x40 and ((data[i + 1] & 0x1F) << 8 | data[i + 2]) == VIDEO_PID]
    return data, starts


def frame_chunks(data: bytes, starts: list[int]) -> list[bytes]:
    """The stream cut before each frame's PES: chunk k ends where frame k+1 begins."""
    cuts = starts[1:] + [len(data)]
    return [data[a:b] for a, b in zip([0] + cuts[:-1], cuts)]


class TcpServer(threading.Thread):
    """Serve `chunks` to the first client that connects to 127.0.0.1:port, one per 1/fps s
    (fps None: at once), then end: 'close' (a clean end of stream), 'reset' (an abrupt stop:
    TCP RST) or 'hold' (keep the connection open, silent, for `hold_s`). Stops by itself:
    it waits at most `accept_s` for a client."""

    def __init__(self, chunks: list[bytes], fps: float | None = None, end: str = "close",
                 hold_s: float = 3.0, accept_s: float = 15.0):
        super().__init__(daemon=True)
        self.chunks, self.fps, self.end, self.hold_s = chunks, fps, end, hold_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.bind((HOST, 0))
        self.sock.listen(1)
        self.sock.settimeout(accept_s)
        self.url = f"tcp://{HOST}:{self.sock.getsockname()[1]}"
        self.sent_at: list[float] = []
        self.start()

    def run(self) -> None:
        try:
            conn, _ = self.sock.accept()
        except OSError:
            return
        finally:
            self.sock.close()
        t0 = time.perf_counter()
        try:
            for k, chunk in enumerate(self.chunks):
                if self.fps:
                    time.sleep(max(0.0, t0 + k / self.fps - time.perf_counter()))
                self.sent_at.append(time.perf_counter())
                conn.sendall(chunk)
            if self.end == "hold":
                time.sleep(self.hold_s)
            if self.end == "reset":
                conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        except OSError:
            pass
        finally:
            conn.close()


def _udp_bound(port: int) -> bool:
    """Whether some socket is bound to UDP `port` (read from /proc; no probing bind)."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return True
    return any(line.split()[1].endswith(f":{port:04X}") for line in lines)


class UdpSender(threading.Thread):
    """Send `chunks` as 1316-byte datagrams to 127.0.0.1:port at `fps` chunks per second,
    once the receiver has bound the port (at most `wait_s`), then stop (a UDP stream has
    no end: the receiver sees it stall)."""

    def __init__(self, chunks: list[bytes], fps: float, wait_s: float = 15.0):
        super().__init__(daemon=True)
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind((HOST, 0))
        self.port = probe.getsockname()[1]
        probe.close()
        self.url = f"udp://{HOST}:{self.port}"
        self.chunks, self.fps, self.wait_s = chunks, fps, wait_s
        self.start()

    def run(self) -> None:
        deadline = time.perf_counter() + self.wait_s
        while not _udp_bound(self.port):
            if time.perf_counter() > deadline:
                return
            time.sleep(0.01)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            t0 = time.perf_counter()
            for k, chunk in enumerate(self.chunks):
                time.sleep(max(0.0, t0 + k / self.fps - time.perf_counter()))
                for i in range(0, len(chunk), 1316):
                    s.sendto(chunk[i:i + 1316], (HOST, self.port))


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> dict:
    """A 40-frame 96x80 clip (mp4 and MPEG-TS) and the lk tracks of a 3x3 grid on the file."""
    d = tmp_path_factory.mktemp("live")
    mp4 = write_moving_video(d / "clip.mp4", frames=FRAMES, width=W, height=H)
    data, starts = mpegts(mp4)
    assert len(starts) == FRAMES
    (d / "clip.ts").write_bytes(data)
    queries = grid_queries(3, W, H)
    ref = make_tracker("lk").track(mp4, queries)
    return {"dir": d, "mp4": mp4, "ts": d / "clip.ts", "data": data, "chunks": frame_chunks(data, starts),
            "queries": queries, "tracks": ref.tracks, "visible": ref.visible}


def _track(source: str, out: Path, *extra: str) -> int:
    return main(["track", source, "--grid", "3", "--tracker", "lk", "--output", str(out), *extra])


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _same_as_file(z, clip: dict, upto: int | None = None) -> int:
    """The live tracks equal tracking the file, frame for frame (the same decoded frames),
    up to the first frame missing from the stream (found from pts_s: a frame lost to a cut
    or to damage shifts the count of frames received). Returns how many rows matched."""
    t, pts = z["t"][:upto], z["pts_s"][:upto]
    assert (t == np.arange(len(t))).all()                  # t counts the frames received
    source_index = np.round((pts - pts[0]) * 25).astype(int)
    n = int(np.argmax(source_index != t)) if (source_index != t).any() else len(t)
    assert np.abs(z["tracks"][:n] - clip["tracks"][:n]).max() < 1e-4
    assert (z["visible"][:n] == clip["visible"][:n]).all()
    return n


# --------------------------------------------------------------------------- streams


def test_tcp_stream_tracks_like_the_file(clip, tmp_path):
    server = TcpServer(clip["chunks"])
    out, jl, ov = tmp_path / "t.npz", tmp_path / "t.jsonl", tmp_path / "t.mp4"
    assert _track(server.url, out, "--jsonl", str(jl), "--overlay", str(ov), "--timeout", "10") == 0
    with np.load(out) as z:
        assert z["tracks"].shape == (FRAMES, 9, 2) and z["visible"].shape == (FRAMES, 9)
        assert z["latency_ms"].shape == (FRAMES,) and str(z["end"]) == "end"
        assert _same_as_file(z, clip) == len(z["t"])
        assert np.allclose(np.diff(z["pts_s"]), 1 / 25, atol=1e-6)      # the source's own timestamps
        lines = _jsonl(jl)
        assert [r["t"] for r in lines] == list(range(FRAMES))
        assert set(lines[0]) == {"t", "pts_s", "latency_ms", "skipped", "corrupt", "points"}
        pts = np.array([[p[:2] for p in r["points"]] for r in lines])
        assert np.abs(pts - z["tracks"]).max() <= 6e-4
        assert [[p[2:] for p in r["points"]] for r in lines] == \
            [[[bool(v), round(float(p), 3)] for v, p in zip(*row)] for row in zip(z["visible"], z["visible_prob"])]
        assert all(r["skipped"] == 0 and r["latency_ms"] >= 0 for r in lines)
    with av.open(str(ov)) as c:
        assert sum(1 for _ in c.decode(video=0)) == FRAMES


def test_udp_stream_tracks_like_the_file_then_stalls(clip, tmp_path, capsys):
    sender = UdpSender(clip["chunks"], fps=50)
    out = tmp_path / "u.npz"
    with pytest.warns(UserWarning, match="no data|no frame"):
        rc = _track(sender.url, out, "--timeout", "1")
    assert rc == 2                          # a UDP stream never ends: it stalls, a warning, outputs written
    with np.load(out) as z:
        assert str(z["end"]) == "stalled"
        assert len(z["t"]) >= FRAMES - 4    # at most the frames held by the demuxer and decoder at the stall
        assert _same_as_file(z, clip) == len(z["t"])
    assert "the source stalled" in capsys.readouterr().out


def test_the_summary_separates_tracking_time_from_latency_and_counts_frames_received(clip, tmp_path, capsys):
    assert _track(str(clip["mp4"]), tmp_path / "f.npz", "--frames", "12") == 0
    summary = capsys.readouterr().out
    received = re.search(r"12 of the (\d+) frames received tracked", summary)
    assert received and int(received.group(1)) >= 12                 # the reader may have read ahead
    assert "tracking " in summary and "ms a frame" in summary and "end-to-end latency" in summary


def test_open_source_feeds_an_online_session(clip):
    """The live loop of docs/usage.md, on a TCP stream."""
    server = TcpServer(clip["chunks"])
    session = make_tracker("lk").online(clip["queries"])
    rows, stamps = [], []
    with open_source(server.url, timeout=10) as source:
        assert (source.width, source.height) == (W, H)
        for t, pts_s, frame in source:
            xy, visible = session.step(frame)
            rows.append(xy)
            stamps.append((t, pts_s))
        assert source.end_reason == "end"
    assert [t for t, _ in stamps] == list(range(FRAMES))
    assert np.abs(np.stack(rows) - clip["tracks"]).max() < 1e-4


def test_pipe_on_standard_input(clip, tmp_path):
    out = tmp_path / "p.npz"
    cat = subprocess.Popen(["cat", str(clip["ts"])], stdout=subprocess.PIPE)
    proc = subprocess.run([sys.executable, "-m", "s3tracker", "track", "-", "--grid", "3", "--tracker", "lk",
                           "--output", str(out), "--jsonl", "-"], stdin=cat.stdout, capture_output=True,
                          text=True, timeout=HANG_S, env=ENV)
    cat.stdout.close()
    cat.wait(timeout=10)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]      # standard output is pure JSONL
    assert [r["t"] for r in lines] == list(range(FRAMES))
    assert "tracks:" in proc.stderr and "Traceback" not in proc.stderr
    with np.load(out) as z:
        assert _same_as_file(z, clip) == len(z["t"])


def test_abrupt_server_stop_keeps_what_was_tracked(clip, tmp_path):
    server = TcpServer(clip["chunks"][:20], fps=50, end="reset")
    out, jl = tmp_path / "a.npz", tmp_path / "a.jsonl"
    with pytest.warns(UserWarning, match="broke.*kept and written"):
        rc = _track(server.url, out, "--jsonl", str(jl), "--timeout", "10")
    assert rc == 2
    with np.load(out) as z:
        assert str(z["end"]) == "broken"
        n = len(z["t"])
        assert 12 <= n <= 20 and _same_as_file(z, clip) >= 12
        assert [r["t"] for r in _jsonl(jl)] == list(z["t"])


def test_a_packet_lost_mid_frame_is_flagged(clip, tmp_path):
    """One 188-byte transport packet of frame 15's PES lost on the way (as UDP loses them):
    the demuxer's continuity check sees the gap, so the damage is flagged every time (random
    bytes, by contrast, may be absorbed by the decoder's resync without a trace)."""
    chunks = list(clip["chunks"])
    n = len(chunks[15]) // 188
    assert n >= 3
    chunks[15] = chunks[15][:188 * (n // 2)] + chunks[15][188 * (n // 2 + 1):]
    server = TcpServer(chunks)
    out, jl = tmp_path / "g.npz", tmp_path / "g.jsonl"
    with pytest.warns(UserWarning, match=r"damaged or missing data in the stream \([1-9]\d* corrupt packets"):
        rc = _track(server.url, out, "--jsonl", str(jl), "--timeout", "10")
    assert rc == 0                           # the stream recovered and ended normally
    with np.load(out) as z:
        assert len(z["t"]) >= FRAMES - 4 and str(z["end"]) == "end"
        assert _same_as_file(z, clip, upto=12) == 12       # untouched before the damage
        assert np.isfinite(z["tracks"]).all()
        lines = _jsonl(jl)
        assert [r["t"] for r in lines] == list(z["t"])
        assert [bool(r["corrupt"]) for r in lines] == list(z["corrupt"])     # the JSONL marks what the npz does


def test_frame_size_change_ends_with_a_warning(clip, tmp_path):
    other, _ = mpegts(write_moving_video(tmp_path / "big.mp4", frames=10, width=128, height=96))
    server = TcpServer(clip["chunks"][:12] + [other])
    out = tmp_path / "s.npz"
    with pytest.warns(UserWarning, match="frame size changed"):
        rc = _track(server.url, out, "--timeout", "10")
    assert rc == 2
    with np.load(out) as z:
        assert str(z["end"]) == "size" and 10 <= len(z["t"]) <= 12
        assert _same_as_file(z, clip) >= 10


def test_sigterm_mid_stream_writes_every_frame_tracked(clip, tmp_path):
    server = TcpServer(clip["chunks"], fps=10)                 # 4 s of stream
    out, jl, ov = tmp_path / "k.npz", tmp_path / "k.jsonl", tmp_path / "k.mp4"
    proc = subprocess.Popen([sys.executable, "-m", "s3tracker", "track", server.url, "--grid", "3", "--tracker", "lk",
                             "--output", str(out), "--jsonl", str(jl), "--overlay", str(ov)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        deadline = time.time() + HANG_S
        while time.time() < deadline and (not jl.exists() or len(jl.read_text().splitlines()) < 8):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        summary, err = proc.communicate(timeout=HANG_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "stopped by SIGTERM" in summary
    lines = _jsonl(jl)
    with np.load(out) as z:
        assert str(z["end"]) == "terminated"
        assert 8 <= len(z["t"]) < FRAMES
        assert list(z["t"]) == [r["t"] for r in lines]          # every frame tracked so far, nothing else
        assert _same_as_file(z, clip) == len(z["t"])
    with av.open(str(ov)) as c:
        assert sum(1 for _ in c.decode(video=0)) == len(lines)


# --------------------------------------------------------------------------- bad sources


@pytest.fixture
def stdin_bytes():
    """Replace file descriptor 0 (what FFmpeg's pipe:0 reads) by a pipe holding `data`."""
    saved = os.dup(0)

    def feed(data: bytes) -> None:
        r, w = os.pipe()
        os.write(w, data)
        os.close(w)
        os.dup2(r, 0)
        os.close(r)

    yield feed
    os.dup2(saved, 0)
    os.close(saved)


@pytest.mark.parametrize("case, message", [
    ("refused", "connection refused"),
    ("no-camera", "no such camera"),
    ("silent-udp", "no frame arrived|no stream arrived"),
    ("empty-stdin", "standard input"),
    ("garbage-stdin", "standard input holds no video"),
])
def test_bad_source_is_one_line_exit_2_and_no_output(case, message, tmp_path, capsys, stdin_bytes):
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if case == "silent-udp" else socket.SOCK_STREAM)
    probe.bind((HOST, 0))
    port = probe.getsockname()[1]
    probe.close()                                   # nothing listens or sends there now
    source = {"refused": f"tcp://{HOST}:{port}", "no-camera": "camera:97", "silent-udp": f"udp://{HOST}:{port}"}
    if case == "empty-stdin":
        stdin_bytes(b"")
    elif case == "garbage-stdin":
        stdin_bytes(np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8).tobytes())
    out, jl = tmp_path / "o.npz", tmp_path / "o.jsonl"
    rc = _track(source.get(case, "-"), out, "--jsonl", str(jl), "--timeout", "0.7")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("s3tracker: error:"), err
    assert re.search(message, err[0]), err[0]
    assert not out.exists() and not jl.exists() and not list(tmp_path.iterdir())


# --------------------------------------------------------------------------- realtime, pacing, limits


class SlowTracker(Tracker):
    """lk with a fixed extra delay per step: a tracker slower than its source."""

    name = "slow-lk"

    def __init__(self, delay_s: float):
        self.inner, self.delay_s = make_tracker("lk"), delay_s

    def online(self, queries: np.ndarray) -> OnlineSession:
        inner = self.inner.online(queries)
        delay = self.delay_s

        class Session(type(inner)):
            def _advance(self, frame):
                time.sleep(delay)
                super()._advance(frame)

        inner.__class__ = Session
        return inner


def test_realtime_drops_frames_instead_of_queueing(clip):
    """A tracker at ~12 steps/s on a 25 fps stream: realtime keeps latency bounded by skipping
    frames; the lossless mode tracks every frame and its latency grows with the backlog."""
    q = np.array([[0, 40.0, 40.0], [5, 50.0, 30.0]])
    with open_source(clip["mp4"], realtime=True, pace=True) as source:
        rt = track_live(source, SlowTracker(0.08), q)
    with open_source(clip["mp4"], pace=True) as source:
        full = track_live(source, SlowTracker(0.08), q)
    assert rt.end == "end" and full.end == "end"
    assert (full.t == np.arange(FRAMES)).all() and full.num_skipped == 0
    assert rt.num_skipped > 10 and rt.drop_rate > 0.25 and (np.diff(rt.t) >= 1).all()
    assert rt.skipped.sum() == rt.num_skipped
    assert full.latency_ms[-1] > 800                                 # 40 x 80 ms of work on a 1.6 s stream
    assert np.percentile(rt.latency_ms, 95) < full.latency_ms[-1] / 3   # bounded: ~ one step plus one frame
    j = int(np.argmax(rt.t >= 5))                                    # a query joins at the first tracked t >= 5
    assert not rt.visible[:j, 1].any() and rt.visible[j, 1] and np.allclose(rt.tracks[j, 1], [50, 30])
    still_in = 40 + 1.5 * rt.t < W - 12                              # point 0 leaves the 96 px frame at t ~ 37
    assert np.abs(rt.tracks[still_in, 0, 0] - (40 + 1.5 * rt.t[still_in])).max() < 1.0   # tracked across the skips


def test_frames_and_duration_limits(clip, tmp_path):
    out = tmp_path / "l.npz"
    assert _track(str(clip["mp4"]), out, "--frames", "10") == 0
    with np.load(out) as z:
        assert list(z["t"]) == list(range(10)) and str(z["end"]) == "frames"
        assert _same_as_file(z, clip) == len(z["t"])
    assert _track(str(clip["mp4"]), out, "--pace", "--duration", "0.5") == 0
    with np.load(out) as z:
        assert str(z["end"]) == "duration" and 8 <= len(z["t"]) <= 16       # 0.5 s at 25 fps


def test_options_that_do_not_fit_a_recording(clip, tmp_path, capsys):
    out = tmp_path / "x.npz"
    assert _track(str(clip["mp4"]), out, "--realtime") == 2
    assert "--pace" in capsys.readouterr().err
    assert _track(str(clip["mp4"]), out, "--timeout", "3") == 2
    assert main(["track", str(clip["mp4"]), "--grid", "3", "--tracker", "lk"]) == 2       # no output at all
    assert "required: --output" in capsys.readouterr().err and not out.exists()


# --------------------------------------------------------------------------- field of view


def endoscope_frame(width: int = 160, height: int = 128, seed: int = 0) -> tuple[np.ndarray, np.ndarray, tuple]:
    """A synthetic endoscope-style frame: dark-red-to-bright tissue texture in an octagon on
    black, with a black anonymisation box cut into it -> (frame, inside (H, W) bool, box)."""
    tex = texture(height, width, seed).astype(np.float32)
    tissue = np.clip(tex * [1.0, 0.55, 0.45] + [40, 10, 10], 0, 255).astype(np.uint8)
    cx, cy, r = width / 2, height / 2, 0.46 * height
    angles = np.deg2rad(22.5 + 45 * np.arange(8))
    octagon = np.stack([cx + r * np.cos(angles), cy + r * np.sin(angles)], 1).astype(np.int32)
    inside = np.zeros((height, width), np.uint8)
    cv2.fillPoly(inside, [octagon], 1)
    box = (int(cx - r * 0.7), int(cy - r * 0.8), int(cx - r * 0.1), int(cy - r * 0.45))   # x0, y0, x1, y1
    x0, y0, x1, y1 = box
    inside[y0:y1, x0:x1] = 0
    frame = tissue * inside[:, :, None].astype(bool)
    noise = np.random.default_rng(seed).integers(0, 4, frame.shape, dtype=np.uint8)    # sensor noise on the black
    return np.maximum(frame, noise), inside.astype(bool), box


def test_fov_auto_puts_no_grid_point_on_black():
    frame, inside, (x0, y0, x1, y1) = endoscope_frame()
    fov = auto_fov(frame)
    q = grid_in_mask(10, fov.placement)
    assert 70 <= len(q) <= 130                                     # about 10 x 10
    xi, yi = np.round(q[:, 1]).astype(int), np.round(q[:, 2]).astype(int)
    margin = 3                                                     # >= 3 px inside the tissue, never on black
    near_black = cv2.dilate((~inside).astype(np.uint8), np.ones((2 * margin + 1,) * 2, np.uint8)).astype(bool)
    assert not near_black[yi, xi].any()
    assert not ((xi >= x0 - margin) & (xi < x1 + margin) & (yi >= y0 - margin) & (yi < y1 + margin)).any()
    assert (fov.region <= cv2.dilate(inside.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)).all()
    # a plain grid, for contrast, has points on the black
    g = grid_queries(10, frame.shape[1], frame.shape[0])
    assert (~inside[np.round(g[:, 2]).astype(int), np.round(g[:, 1]).astype(int)]).sum() >= 15


def test_fov_on_the_real_laparoscopy_clip(shared_data):
    from s3tracker.data.video import open_video

    frame = next(iter(open_video(shared_data / "laparoscopy_abdomen.mp4")))
    q = grid_in_mask(10, auto_fov(frame).placement)
    value = frame.max(axis=2)
    xi, yi = np.round(q[:, 1]).astype(int), np.round(q[:, 2]).astype(int)
    assert len(q) >= 80 and (value[yi, xi] >= 25).all()            # a plain 10 x 10 grid puts 34 points on black


def _masked_clip(path: Path, frames: int = 12) -> tuple[Path, np.ndarray]:
    """Tissue translating right at 2 px/frame seen through a fixed octagon on black."""
    _, inside, _ = endoscope_frame()
    big = texture(128 + 40, 160 + 80)
    with VideoWriter(path, 25, 160, 128, crf=10) as w:
        for t in range(frames):
            img = big[20:148, 40 - 2 * t:200 - 2 * t]
            w.write(img * inside[:, :, None])
    return path, inside


@pytest.mark.parametrize("how", ["fov", "mask"])
def test_grid_starts_on_tissue_and_stays_visible_only_there(how, tmp_path):
    video, inside = _masked_clip(tmp_path / "m.mp4")
    out = tmp_path / "m.npz"
    if how == "mask":
        cv2.imwrite(str(tmp_path / "mask.png"), inside.astype(np.uint8) * 255)
        extra = ["--mask", str(tmp_path / "mask.png")]
    else:
        extra = ["--fov", "auto"]
    assert main(["track", str(video), "--grid", "8", "--tracker", "lk", "--output", str(out), *extra]) == 0
    with np.load(out) as z:
        tracks, visible = z["tracks"], z["visible"]
    xi, yi = np.round(tracks[0, :, 0]).astype(int), np.round(tracks[0, :, 1]).astype(int)
    assert inside[yi, xi].all() and 40 <= tracks.shape[1] <= 90             # about 8 x 8, all on tissue
    tol = cv2.dilate(inside.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    xt = np.clip(np.round(tracks[..., 0]).astype(int), 0, 159)
    yt = np.clip(np.round(tracks[..., 1]).astype(int), 0, 127)
    assert not (visible & ~tol[yt, xt]).any()                               # visible only on tissue


def test_fov_auto_on_a_live_stream(tmp_path):
    video, inside = _masked_clip(tmp_path / "m.mp4")
    data, starts = mpegts(video)
    server = TcpServer(frame_chunks(data, starts))
    jl = tmp_path / "m.jsonl"
    assert main(["track", server.url, "--grid", "8", "--tracker", "lk", "--fov", "auto", "--jsonl", str(jl),
                 "--timeout", "10"]) == 0
    lines = _jsonl(jl)
    first = np.array([p[:2] for p in lines[0]["points"]])
    assert len(lines) == 12 and 40 <= len(first) <= 90
    assert inside[np.round(first[:, 1]).astype(int), np.round(first[:, 0]).astype(int)].all()


def test_points_that_leave_the_mask_count_as_hidden(moving_video, tmp_path):
    """The texture moves 1.5 px/frame to the right; the mask is x < 60."""
    mask = np.zeros((H, W), np.uint8)
    mask[:, :60] = 255
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    q = tmp_path / "q.csv"
    q.write_text("t,x,y\n0,50,40\n0,20,40\n0,80,40\n")       # crosses x = 60 at t ~ 7; stays in; outside
    outs = {}
    for path, extra in (("file", []), ("stream", ["--jsonl", str(tmp_path / "s.jsonl")])):
        outs[path] = tmp_path / f"{path}.npz"
        assert main(["track", str(moving_video), "--queries", str(q), "--tracker", "lk", "--mask",
                     str(tmp_path / "mask.png"), "--output", str(outs[path]), *extra]) == 0
    with np.load(outs["file"]) as a, np.load(outs["stream"]) as b:
        assert (a["visible"] == b["visible"]).all() and np.allclose(a["tracks"], b["tracks"])
        vis, x = a["visible"], a["tracks"][..., 0]
    assert vis[:, 1].all() and not vis[:, 2].any()
    assert (vis[:, 0] == (x[:, 0] < 59.5)).all() and vis[0, 0] and not vis[-1, 0]


@pytest.mark.slow
def test_live_benchmark_end_to_end(tmp_path):
    """benchmarks/live.py at a tiny size: a paced TCP replay into the real `--realtime` CLI."""
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "live.py"
    out = tmp_path / "live.json"
    proc = subprocess.run([sys.executable, str(script), "--trackers", "lk", "--size", "160x128", "--seconds", "1",
                           "--clip-frames", "4", "--grid", "3", "--warmup", "2", "--json", str(out)],
                          capture_output=True, text=True, timeout=HANG_S, env=ENV)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "| lk |" in proc.stdout
    (row,) = json.loads(out.read_text())["rows"]
    assert row["frames_sent"] == 30 and row["points"] == 9 and 0 < row["results"] <= 30
    assert 0 <= row["drop_rate"] < 1 and row["e2e_latency_ms"]["median"] > 0
    assert row["e2e_latency_ms"]["p95"] >= row["e2e_latency_ms"]["median"]
    assert row["latency_ratio_to_lk"] == 1.0 and row["rate_ratio_to_lk"] == 1.0     # lk against itself
