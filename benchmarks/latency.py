"""Streaming latency of the trackers on one generated clip: ms/frame, FPS, peak memory.

    .venv/bin/python benchmarks/latency.py                        # s3, lk, dis at 1280x1024, 60 frames
    .venv/bin/python benchmarks/latency.py --profile              # + where the s3 time goes
    .venv/bin/python benchmarks/latency.py --device cuda --half   # s3 under fp16 autocast on a GPU
    .venv/bin/python benchmarks/latency.py --memory               # s3 memory over 1,000 frames
    .venv/bin/python benchmarks/latency.py --size 160x128 --frames 8 --trackers lk dis --json out.json
    .venv/bin/python benchmarks/latency.py --trackers s3 lk --s3-options own_track=false   # a setting's cost

One clip (`--seed`, default 1500: an evaluation seed, never used for training) is rendered once, in
memory, with `render_clip`, and streamed through every tracker: `--points` (32) query
points, and for the s3 trackers and lk also a `--grid` x `--grid` (30 x 30) grid; the s3
trackers take `--s3-options` (as `roundtrip.py`'s: a setting that does nothing for a variant
is left out, said on stderr; one that no variant takes ends the script, exit status 2). Every
tracker runs in a fresh process of its own (this script re-invoked with a hidden `--one`),
so that its peak resident memory is its own (VmHWM of /proc/self/status: getrusage's
ru_maxrss survives fork and exec, so a child would report at least this parent's size; it
is kept in the JSON as ru_maxrss_mb). A child reads each frame from a raw file just before
its step (page cache, not the child's memory).

Each step is timed with time.perf_counter around `session.step(frame)` (on CUDA with
torch.cuda.synchronize() before both clock readings); the first `--warmup` frames are left
out of the statistics. Printed: one Markdown table (tracker, device, resolution, points,
ms/frame median, P95 and P99, the STIR challenge's score (P99 + P95 + mean) / 3, FPS =
1000 / median, peak RSS, the median and that score relative to lk's median at the same
point count in the same run (the figures to compare across hours of a shared machine),
mean error against the clip's exact ground truth for the query points), and the machine,
torch version and thread counts.

`--profile`: a second, separate pass of each s3 row with the tracker's section timer on
(`session.timer`), fed from an H.264 .mp4 of the clip written with `VideoWriter` and read
with `open_video`: ms/frame per section, plus `decode` (reading the frame from the file),
which is timed apart and is not part of the tracker's latency.

`--stereo`: what `track --stereo` adds per frame, in this process: a stereo clip
(`render_clip(..., stereo=True)`, `--points` points) is streamed through s3 with each
disparity stage (`StereoTracker`); printed per stage: ms/frame of the whole stereo step and
of its disparity part (rectification, matching, triangulation), median and P95 after the
warm-up, and the disparity part as a share of the step.

`--memory`: the s3 tracker streams `--memory-frames` (1,000) frames, cycling forwards and
backwards over the clip's frames (continuous motion, no frames stored); the current RSS
(/proc/self/statm) and the peak (VmHWM) are sampled every `--memory-sample` (100)
frames; the ratio of the RSS after 1,000 frames to that after 100 should stay within 1.10.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from s3tracker.cli import parse_size
from s3tracker.errors import InputError
from s3tracker.tracking import make_tracker, parse_options

S3_FAMILY = ("s3", "s3-lk", "s3-novis", "s3-coarse")
CLASSICAL = ("lk", "dis", "zero")
GRID_TRACKERS = S3_FAMILY + ("lk",)          # the trackers also run on the grid
SECTIONS = ("resize", "encoder", "transformer", "matching", "fine", "refinement", "visibility", "rollback transformer",
            "re-detection transformer")
SEED = 1500


# ---- small helpers ----------------------------------------------------------------------
def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def rss_now_mb() -> float:
    """Current resident set size of this process, MB (from /proc/self/statm)."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def rss_peak_mb() -> float:
    """Peak resident set size of this process so far, MB.

    getrusage's ru_maxrss (KiB on Linux) is kept across fork and exec: a child started by a
    big parent reports at least the parent's size. So on Linux the peak is VmHWM from
    /proc/self/status (the high-water mark of this process's own address space, which
    starts anew at exec); ru_maxrss elsewhere."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def ru_maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class FrameFile:
    """Frames (T, H, W, 3) uint8 in a .npy file, read one at a time with plain reads (no
    memory map, so the frames do not count in this process's resident memory)."""

    def __init__(self, path: str | Path):
        self.file = open(path, "rb")
        version = np.lib.format.read_magic(self.file)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(self.file)
        if fortran or dtype != np.uint8 or len(shape) != 4:
            raise ValueError(f"{path}: expected a C-order (T, H, W, 3) uint8 array, got {shape} {dtype}")
        self.offset, self.shape = self.file.tell(), tuple(shape)
        self.frame_bytes = int(np.prod(shape[1:]))

    def __len__(self) -> int:
        return self.shape[0]

    def read(self, i: int) -> np.ndarray:
        frame = np.empty(self.shape[1:], np.uint8)          # a fresh array, as a decoder gives
        self.file.seek(self.offset + i * self.frame_bytes)
        if self.file.readinto(frame.reshape(-1)) != self.frame_bytes:
            raise EOFError(f"frame {i} is truncated")
        return frame


# ---- the child: one tracker in a fresh process -----------------------------------------
def child(spec_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text())
    out = Path(spec["out"])
    try:
        result = _child_run(spec)
    except BaseException as exc:                              # reported in the table, not fatal
        import traceback

        traceback.print_exc()
        out.write_text(json.dumps({"error": f"{exc.__class__.__name__}: {exc}"}))
        return 1
    out.write_text(json.dumps(result))
    return 0


def _child_run(spec: dict) -> dict:
    import cv2

    name, threads = spec["tracker"], spec["threads"]
    uses_torch = name in S3_FAMILY
    if threads:
        cv2.setNumThreads(threads)
    torch = None
    if uses_torch:
        import torch

        if threads:
            torch.set_num_threads(threads)

    cuda = uses_torch and spec["device"] == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    half = {"fp16": "float16", "bf16": "bfloat16"}.get(spec["precision"]) if cuda else None

    def autocast():
        if half is None:
            return contextlib.nullcontext()
        return torch.autocast("cuda", dtype=getattr(torch, half))

    if uses_torch:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from roundtrip import build_tracker

        tracker = build_tracker(name, spec["s3_options"], device=spec["device"])
    else:
        tracker = make_tracker(name)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    queries = np.asarray(spec["queries"], np.float64)
    frames = FrameFile(spec["frames"])
    result = {"torch_threads": torch.get_num_threads() if torch else None, "cv2_threads": cv2.getNumThreads()}
    if spec["mode"] == "memory":
        result.update(_memory_pass(tracker, queries, frames, spec, sync, autocast, torch if cuda else None))
        return result

    session = tracker.online(queries)
    latency, tracks, visible = [], [], []
    for i in range(len(frames)):
        frame = frames.read(i)
        sync()
        t0 = time.perf_counter()
        with autocast():
            xy, vis = session.step(frame)
        sync()
        latency.append((time.perf_counter() - t0) * 1000.0)
        tracks.append(xy)
        visible.append(vis)
    result["latency_ms"] = latency
    result["peak_rss_mb"] = rss_peak_mb()
    result["ru_maxrss_mb"] = ru_maxrss_mb()
    result["gpu_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20 if cuda else None
    np.savez(spec["tracks_out"], tracks=np.stack(tracks), visible=np.stack(visible))
    del session, tracks, visible
    gc.collect()
    if spec.get("video"):
        result["profile"] = _profile_pass(tracker, queries, spec, sync, autocast)
    return result


def _profile_pass(tracker, queries, spec, sync, autocast) -> dict:
    """Second pass with the section timer on, frames decoded from the .mp4 (decode timed
    apart from the steps)."""
    from s3tracker.data.video import open_video

    video = open_video(spec["video"])
    it = iter(video)
    session = tracker.online(queries)
    if spec["device"] == "cuda" and "torch" in sys.modules:
        session.timer.sync = sys.modules["torch"].cuda.synchronize
    warmup, decode, step, n = spec["warmup"], 0.0, 0.0, 0
    for i in range(spec["n_frames"]):
        t0 = time.perf_counter()
        frame = next(it, None)
        t_decode = (time.perf_counter() - t0) * 1000.0
        if frame is None:
            break
        counted = i >= warmup or spec["n_frames"] <= warmup
        session.timer.enabled = counted
        sync()
        t0 = time.perf_counter()
        with autocast():
            session.step(frame)
        sync()
        if counted:
            step += (time.perf_counter() - t0) * 1000.0
            decode += t_decode
            n += 1
    sections = {k: v / max(n, 1) for k, v in session.timer.ms.items()}
    return {"frames": n, "decode_ms": decode / max(n, 1), "step_ms": step / max(n, 1), "sections_ms": sections}


def _memory_pass(tracker, queries, frames, spec, sync, autocast, torch) -> dict:
    total, every = spec["memory_frames"], spec["memory_sample"]
    t = len(frames)
    period = max(2 * (t - 1), 1)
    session = tracker.online(queries)
    samples, latency = [], []
    for i in range(total):
        k = i % period
        frame = frames.read(k if k < t else period - k)      # forwards, then backwards
        sync()
        t0 = time.perf_counter()
        with autocast():
            session.step(frame)
        sync()
        latency.append((time.perf_counter() - t0) * 1000.0)
        del frame
        if (i + 1) % every == 0 or i + 1 == total:
            gc.collect()
            samples.append({"frames": i + 1, "rss_mb": rss_now_mb(), "peak_rss_mb": rss_peak_mb(),
                            "gpu_allocated_mb": torch.cuda.memory_allocated() / 2**20 if torch else None,
                            "anchors": len(getattr(session, "anchors", {}))})
    return {"samples": samples, "latency_ms": latency}


# ---- the parent ---------------------------------------------------------------------------
def run_child(spec: dict, work: Path, tag: str) -> dict:
    spec = {**spec, "out": str(work / f"{tag}.result.json"), "tracks_out": str(work / f"{tag}.tracks.npz")}
    spec_path = work / f"{tag}.spec.json"
    spec_path.write_text(json.dumps(spec))
    rc = subprocess.call([sys.executable, os.path.abspath(__file__), "--one", str(spec_path)])
    out = Path(spec["out"])
    if not out.is_file():
        return {"error": f"the child process exited with status {rc} and wrote no result"}
    result = json.loads(out.read_text())
    if "error" not in result and Path(spec["tracks_out"]).is_file():
        result["tracks_file"] = spec["tracks_out"]
    return result


def prepare_clip(args, work: Path) -> tuple[Path, dict]:
    """Render the clip once (or take it from --cache-dir) -> (frames .npy, ground truth)."""
    from s3tracker.data.synthetic import render_clip

    w, h = args.size
    folder = Path(args.cache_dir) if args.cache_dir else work
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"clip_{args.seed}_{w}x{h}_{args.frames}f_{args.points}p"
    frames_path, gt_path = folder / f"{stem}.frames.npy", folder / f"{stem}.gt.npz"
    if not (frames_path.is_file() and gt_path.is_file()):
        t0 = time.perf_counter()
        clip = render_clip(args.seed, args.frames, w, h, points=args.points)
        np.save(frames_path, clip.frames)
        np.savez(gt_path, queries=clip.queries, tracks=clip.tracks, visible=clip.visible)
        print(f"rendered the clip (seed {args.seed}, {w}x{h}, {args.frames} frames) in "
              f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)
        del clip
    with np.load(gt_path) as z:
        gt = {k: z[k] for k in z.files}
    return frames_path, gt


def write_mp4(frames_path: Path, fps: float, path: Path) -> Path:
    from s3tracker.data.video import VideoWriter

    frames = FrameFile(frames_path)
    _, h, w, _ = frames.shape
    with VideoWriter(path, fps, w, h) as writer:
        for i in range(len(frames)):
            writer.write(frames.read(i))
    return path


def machine_info(args, need_torch: bool) -> dict:
    import cv2

    info = {"cpu": cpu_model(), "logical_cpus": os.cpu_count(), "python": platform.python_version(),
            "opencv": cv2.__version__, "cv2_threads": cv2.getNumThreads(), "device": args.device, "gpu": None}
    if need_torch:
        import torch

        info.update(torch=torch.__version__, torch_threads=torch.get_num_threads())
        if args.device == "cuda":
            info["gpu"] = torch.cuda.get_device_name()
    else:
        from importlib import metadata

        try:
            info["torch"] = metadata.version("torch")
        except metadata.PackageNotFoundError:
            info["torch"] = None
        info["torch_threads"] = None                          # torch not loaded: no torch tracker
    return info


def mean_error(tracks_file: str, gt: dict) -> float | None:
    """Mean distance (px) to the exact positions over frames >= 1 where the point is visible."""
    with np.load(tracks_file) as z:
        pred = z["tracks"]
    ref, vis = gt["tracks"][: len(pred)], gt["visible"][: len(pred)].copy()
    if pred.shape != ref.shape:
        return None
    vis[0] = False
    if not vis.any():
        return None
    return float(np.linalg.norm(pred - ref, axis=-1)[vis].mean())


def fmt(v, spec="{:.1f}", empty="–") -> str:
    return empty if v is None else spec.format(v)


def latency_table(rows: list[dict]) -> str:
    gpu = any(r.get("gpu_peak_mb") is not None for r in rows)
    head = ["tracker", "device", "resolution", "points", "ms/frame median", "ms/frame P95", "P99",
            "(P99+P95+mean)/3", "FPS", "peak RSS (MB)"] + (["GPU peak (MB)"] if gpu else []) + \
        ["× lk", "STIR score × lk median", "mean err (px)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        label = r["tracker"] + (f" ({r['precision']})" if r["precision"] != "fp32" else "")
        if r.get("error"):
            cells = [label, r["device"], r["resolution"], str(r["points"]), f"failed: {r['error']}"]
            cells += [""] * (len(head) - len(cells))
        else:
            cells = [label, r["device"], r["resolution"], str(r["points"]), fmt(r["median_ms"], "{:.2f}"),
                     fmt(r["p95_ms"], "{:.2f}"), fmt(r["p99_ms"], "{:.2f}"), fmt(r["stir_ms"], "{:.2f}"),
                     fmt(r["fps"]), fmt(r["peak_rss_mb"], "{:.0f}")]
            if gpu:
                cells.append(fmt(r.get("gpu_peak_mb"), "{:.0f}"))
            cells += [fmt(r["ratio_to_lk"], "{:.2f}"), fmt(r["stir_ratio_to_lk"], "{:.2f}"),
                      fmt(r["mean_err_px"], "{:.2f}")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def profile_table(row: dict) -> str:
    p = row["profile"]
    step = p["step_ms"]
    known = [k for k in SECTIONS if k in p["sections_ms"]] + sorted(set(p["sections_ms"]) - set(SECTIONS))
    share = lambda v: f"{100 * v / step:.0f}%" if step > 0 else "–"
    lines = [f"Profile of {row['tracker']} ({row['precision']}, {row['device']}), {row['points']} points, "
             f"{row['resolution']}: ms/frame over {p['frames']} frames after the warm-up, "
             "frames decoded from an H.264 .mp4 of the clip",
             "", "| section | ms/frame | share of the step |", "|---|---|---|",
             f"| decode (reading the frame; not in the step) | {p['decode_ms']:.2f} | – |"]
    for k in known:
        lines.append(f"| {k} | {p['sections_ms'][k]:.2f} | {share(p['sections_ms'][k])} |")
    other = step - sum(p["sections_ms"].values())
    lines.append(f"| other (grey conversion, bookkeeping, Python) | {other:.2f} | {share(other)} |")
    lines.append(f"| **step total** (this pass, timer on) | {step:.2f} | 100% |")
    return "\n".join(lines)


def header(info: dict, args) -> str:
    gpu = f", GPU {info['gpu']}" if info["gpu"] else ""
    torch_threads = info["torch_threads"] if info["torch_threads"] is not None else "n/a (not loaded)"
    return (f"machine: CPU {info['cpu']} ({info['logical_cpus']} logical CPUs){gpu}; Python {info['python']}, "
            f"torch {info['torch']}, OpenCV {info['opencv']}; threads: torch {torch_threads}, "
            f"OpenCV {info['cv2_threads']}; device {args.device}, s3 precision {info['precision']}"
            + (f"; s3 options {' '.join(args.s3_options)}" if args.s3_options else ""))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=parse_size, default=(1280, 1024), metavar="WxH", help="frame size (1280x1024)")
    p.add_argument("--frames", type=int, default=60, help="clip length (60)")
    p.add_argument("--seed", type=int, default=SEED, help=f"clip seed ({SEED}; an evaluation seed, >= 1000)")
    p.add_argument("--warmup", type=int, default=5, help="first frames left out of the statistics (5)")
    p.add_argument("--points", type=int, default=32, help="query points of the clip (32)")
    p.add_argument("--grid", type=int, default=30, help="also a GRID x GRID grid for s3* and lk (30; 0: none)")
    p.add_argument("--trackers", nargs="+", default=["s3", "lk", "dis"], choices=S3_FAMILY + CLASSICAL,
                   help="trackers to run (s3 lk dis)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="device of the s3 model (cpu)")
    p.add_argument("--half", nargs="?", const="fp16", choices=("fp16", "bf16"), default=None,
                   help="run the s3 model under torch.autocast on CUDA, fp16 (default) or bf16")
    p.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads (their defaults)")
    p.add_argument("--s3-options", nargs="+", default=[], metavar="KEY=VALUE",
                   help="S3Options fields for the s3 trackers, values in JSON (e.g. own_track=false)")
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    p.add_argument("--profile", action="store_true", help="also print where the s3 time goes")
    p.add_argument("--memory", action="store_true", help="memory over a long stream instead of the table")
    p.add_argument("--memory-frames", type=int, default=1000, help="frames of the --memory stream (1000)")
    p.add_argument("--memory-sample", type=int, default=100, help="RSS sampled every N frames (100)")
    p.add_argument("--cache-dir", help="keep the rendered clip here and reuse it on the next run")
    p.add_argument("--stereo", action="store_true", help="what --stereo adds per frame (s3 + each disparity stage)")
    p.add_argument("--one", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        return child(args.one)
    if args.frames < 2 or args.warmup < 0 or args.points < 1 or args.grid < 0 or args.memory_frames < 1 \
            or args.memory_sample < 1:
        p.error("need --frames >= 2, --warmup >= 0, --points >= 1, --grid >= 0, --memory-* >= 1")
    if args.profile and (args.size[0] % 2 or args.size[1] % 2):
        p.error("--profile writes H.264, which needs an even --size")
    try:
        s3_options = parse_options(args.s3_options)
        if s3_options:
            from s3tracker.tracking.s3 import S3Options

            S3Options(**s3_options)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.stereo:
        return stereo_report(args, s3_options)
    if args.memory:
        args.trackers = [next((t for t in args.trackers if t in S3_FAMILY), "s3")]
    need_torch = any(t in S3_FAMILY for t in args.trackers)
    if args.threads:
        import cv2

        cv2.setNumThreads(args.threads)
        if need_torch:
            import torch

            torch.set_num_threads(args.threads)
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            print("error: --device cuda, but torch sees no CUDA device", file=sys.stderr)
            return 2
    precision = args.half if (args.half and args.device == "cuda") else "fp32"
    if args.half and args.device != "cuda":
        print(f"note: --half {args.half} is skipped on the CPU (autocast is used on CUDA only); s3 runs in fp32")

    info = machine_info(args, need_torch or args.device == "cuda")
    info["precision"] = precision
    w, h = args.size
    report: dict = {"machine": info, "clip": {"seed": args.seed, "width": w, "height": h, "frames": args.frames,
                                              "points": args.points, "grid": args.grid}, "warmup": args.warmup,
                    "s3_options": s3_options}
    failed = False
    with tempfile.TemporaryDirectory(prefix="s3bench_") as tmp:
        work = Path(tmp)
        frames_path, gt = prepare_clip(args, work)
        base = {"frames": str(frames_path), "device": args.device, "precision": precision,
                "threads": args.threads, "warmup": args.warmup, "n_frames": args.frames, "video": None,
                "s3_options": s3_options}
        print(header(info, args), flush=True)
        if args.memory:
            name = args.trackers[0]
            spec = {**base, "tracker": name, "queries": gt["queries"].tolist(), "mode": "memory",
                    "memory_frames": args.memory_frames, "memory_sample": args.memory_sample}
            res = run_child(spec, work, "memory")
            report["memory"] = {"tracker": name, "points": args.points, **res}
            print(f"clip: seed {args.seed}, {w}x{h}, {args.frames} frames streamed forwards and backwards for "
                  f"{args.memory_frames} frames; {args.points} query points\n")
            if res.get("error"):
                print(f"memory run failed: {res['error']}")
                failed = True
            else:
                print(memory_report(res, args, report["memory"]))
        else:
            video = None
            if args.profile and any(t in S3_FAMILY for t in args.trackers):
                from s3tracker.data.synthetic import FPS

                video = str(write_mp4(frames_path, FPS, work / "clip.mp4"))
            grid_q = None
            if args.grid:
                from s3tracker.data.queries import grid_queries

                grid_q = grid_queries(args.grid, w, h)
            rows = []
            for name in args.trackers:
                sets = [("points", gt["queries"])] + ([("grid", grid_q)] if grid_q is not None and name in GRID_TRACKERS else [])
                for kind, queries in sets:
                    is_s3 = name in S3_FAMILY
                    spec = {**base, "tracker": name, "queries": np.asarray(queries).tolist(), "mode": "latency",
                            "video": video if is_s3 else None}
                    res = run_child(spec, work, f"{name}_{kind}")
                    rows.append(make_row(name, kind, len(queries), res, args, precision if is_s3 else "fp32",
                                         args.device if is_s3 else "cpu", gt))
            add_ratios(rows)
            failed = any(r.get("error") for r in rows)
            report["rows"] = rows
            hidden = 1 - float(gt["visible"][args.warmup:].mean())
            print(f"clip: seed {args.seed}, {w}x{h}, {args.frames} frames; {args.points} query points, "
                  f"{hidden:.0%} of them hidden per frame on average (after warm-up)"
                  + (f" and a {args.grid}x{args.grid} grid" if args.grid else "")
                  + f"; statistics after {args.warmup} warm-up frames\n")
            print(latency_table(rows))
            for r in rows:
                if r.get("profile"):
                    print()
                    print(profile_table(r))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2, default=float) + "\n")
    return 1 if failed else 0


def stereo_report(args, s3_options: dict) -> int:
    """`--stereo`: per-frame cost of the disparity stages on top of s3's 2-D step (s3 with
    `s3_options`, `--s3-options` parsed)."""
    from s3tracker.data.stereo import stir_calibration
    from s3tracker.data.synthetic import render_clip
    from s3tracker.eval.metrics import latency_summary
    from s3tracker.tracking.stereo import StereoTracker

    w, h = args.size
    clip = render_clip(args.seed, args.frames, w, h, points=args.points, stereo=True, crf=23 if w % 2 == 0 else None)
    rect = stir_calibration(clip.calib).rectification(w, h)
    tracker = make_tracker("s3", device=args.device, **s3_options)
    info = dict(machine_info(args, True), precision="fp32")
    print(header(info, args), flush=True)
    print(f"clip: seed {args.seed}, {w}x{h}, {args.frames} frames, {args.points} query points, stereo; statistics "
          f"after {args.warmup} warm-up frames\n")
    print("| 2-D tracker + disparity | stereo step ms median | P95 | of which disparity ms median | P95 | share |")
    print("|---|---|---|---|---|---|")
    for stage in ("s3", "sgbm"):
        res = StereoTracker(tracker, rect, stage, args.device).track(zip(clip.frames, clip.right_frames),
                                                                     clip.queries)
        step, extra = (latency_summary(ms, args.warmup) for ms in (res.latency_ms, res.stereo_ms))
        print(f"| s3 + {stage} | {step['median']:.1f} | {step['p95']:.1f} | {extra['median']:.1f} "
              f"| {extra['p95']:.1f} | {extra['median'] / step['median']:.0%} |")
    return 0


def make_row(name: str, kind: str, n: int, res: dict, args, precision: str, device: str, gt: dict) -> dict:
    from s3tracker.eval.metrics import latency_summary

    w, h = args.size
    row = {"tracker": name, "queries": kind, "points": n, "device": device, "precision": precision,
           "width": w, "height": h, "resolution": f"{w}x{h}", "frames": args.frames,
           "error": res.get("error")}
    if row["error"]:
        return row
    s = latency_summary(np.asarray(res["latency_ms"]), args.warmup)
    row.update(median_ms=s["median"], p95_ms=s["p95"], p99_ms=s["p99"], mean_ms=s["mean"], stir_ms=s["stir_score"],
               fps=s["fps"], timed_frames=s["n_frames"],
               warmup=s["warmup"], peak_rss_mb=res["peak_rss_mb"], ru_maxrss_mb=res.get("ru_maxrss_mb"), gpu_peak_mb=res.get("gpu_peak_mb"),
               torch_threads=res.get("torch_threads"), cv2_threads=res.get("cv2_threads"),
               mean_err_px=mean_error(res["tracks_file"], gt) if kind == "points" and "tracks_file" in res else None,
               latency_ms=res["latency_ms"])
    if res.get("profile"):
        row["profile"] = res["profile"]
    return row


def add_ratios(rows: list[dict]) -> None:
    """ratio_to_lk and stir_ratio_to_lk: the median and the STIR score ((P99 + P95 + mean) / 3)
    over lk's median at the same point count, in the same run (None without lk): the figures
    to compare across hours of a shared machine."""
    lk = {r["points"]: r["median_ms"] for r in rows if r["tracker"] == "lk" and not r.get("error")}
    for r in rows:
        ref = lk.get(r["points"])
        ok = not r.get("error") and ref
        r["ratio_to_lk"] = r["median_ms"] / ref if ok else None
        r["stir_ratio_to_lk"] = r["stir_ms"] / ref if ok else None


def memory_report(res: dict, args, out: dict) -> str:
    samples = res["samples"]
    gpu = any(s["gpu_allocated_mb"] is not None for s in samples)
    lines = ["| after frame | RSS now (MB) | peak RSS (MB) |" + (" GPU allocated (MB) |" if gpu else "") + " anchors |",
             "|---|---|---|" + ("---|" if gpu else "") + "---|"]
    for s in samples:
        lines.append(f"| {s['frames']} | {s['rss_mb']:.1f} | {s['peak_rss_mb']:.1f} |"
                     + (f" {s['gpu_allocated_mb']:.1f} |" if gpu else "") + f" {s['anchors']} |")
    first = next((s for s in samples if s["frames"] >= args.memory_sample), samples[0])
    last = samples[-1]
    ratio, peak_ratio = last["rss_mb"] / first["rss_mb"], last["peak_rss_mb"] / first["peak_rss_mb"]
    out.update(rss_ratio=ratio, peak_rss_ratio=peak_ratio, within_10_percent=ratio <= 1.10)
    from s3tracker.eval.metrics import latency_summary

    med = latency_summary(np.asarray(res["latency_ms"]), args.warmup)["median"]
    lines += ["", f"RSS after {last['frames']} frames / after {first['frames']}: {ratio:.3f} "
                  f"({'PASS' if ratio <= 1.10 else 'FAIL'}: target <= 1.10); peak RSS ratio {peak_ratio:.3f}; "
                  f"s3 median {med:.2f} ms/frame over the stream"]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
