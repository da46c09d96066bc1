"""What an s3 setting costs, measured so that a busy machine slows every variant alike.

    .venv/bin/python benchmarks/settings_speed.py                        # torch against onnxruntime
    .venv/bin/python benchmarks/settings_speed.py --variant default --variant velocity:guess=velocity
    .venv/bin/python benchmarks/settings_speed.py --variant default --variant ort:backend=onnxruntime --json out.json

Every `--variant NAME[:KEY=VALUE,...]` is one s3 tracker (`make_tracker("s3", ...)`: any
S3Options field, values in JSON, and `backend`); all of them stream the same clip in one
process, frame by frame in turn (variant 1 steps frame t, then variant 2 steps frame t, ...),
so that a slow minute of a shared machine falls on all of them. The clip is `latency.py`'s
(`render_clip`, `--seed` 1500, 1280x1024, 60 frames, `--points` 32 query points), rendered
once in memory. Each step is timed with time.perf_counter around `session.step(frame)`; the
first `--warmup` frames are left out. Printed, per variant: ms/frame median, P95, P99, the
STIR challenge's (P99 + P95 + mean) / 3, the median as a ratio to the first variant's, and
the mean error against the clip's exact ground truth over its visible query points (px).
Peak memory is not measured here (one process holds every variant): `latency.py` runs each
tracker in a process of its own for that.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from s3tracker.errors import InputError
from s3tracker.tracking import make_tracker, parse_options

sys.path.insert(0, str(Path(__file__).resolve().parent))
from latency import SEED, machine_info, prepare_clip  # noqa: E402

DEFAULT_VARIANTS = ("torch", "onnxruntime:backend=onnxruntime")


def parse_variant(text: str) -> tuple[str, dict]:
    """"NAME[:KEY=VALUE,...]" -> (NAME, make_tracker keywords); `InputError` if malformed."""
    name, _, rest = text.partition(":")
    if not name:
        raise InputError(f"a variant needs a name: {text!r}")
    return name, parse_options([kv for kv in rest.split(",") if kv]) if rest else {}


def stats(ms: np.ndarray) -> dict:
    """Latencies (n,) ms -> median, P95, P99, mean and the STIR score (P99 + P95 + mean) / 3."""
    p95, p99 = np.percentile(ms, 95), np.percentile(ms, 99)
    return {"median": float(np.median(ms)), "p95": float(p95), "p99": float(p99), "mean": float(ms.mean()),
            "stir_score": float((p99 + p95 + ms.mean()) / 3)}


def run(variants: list[tuple[str, dict]], frames: np.ndarray, queries: np.ndarray, warmup: int) -> list[dict]:
    """Stream frames (T, H, W, 3) through one session per variant, in turn -> per variant its
    latencies (T - warmup,) ms and tracks (T, N, 2)."""
    sessions = [make_tracker("s3", **kw).online(queries) for _, kw in variants]
    ms = [[] for _ in variants]
    tracks = [[] for _ in variants]
    for t, frame in enumerate(frames):
        for i, session in enumerate(sessions):
            t0 = time.perf_counter()
            xy, _ = session.step(frame)
            if t >= warmup:
                ms[i].append((time.perf_counter() - t0) * 1000.0)
            tracks[i].append(xy)
    return [{"name": name, "options": kw, "latency_ms": np.asarray(m), "tracks": np.stack(tr)}
            for (name, kw), m, tr in zip(variants, ms, tracks)]


def table(results: list[dict], gt: dict) -> str:
    rows = ["| variant | settings | ms/frame median | P95 | P99 | (P99+P95+mean)/3 | median ÷ first | mean err (px) |",
            "|---|---|---|---|---|---|---|---|"]
    first = stats(results[0]["latency_ms"])["median"]
    vis = gt["visible"].astype(bool)
    for r in results:
        s = stats(r["latency_ms"])
        err = np.linalg.norm(r["tracks"] - gt["tracks"], axis=-1)[vis].mean()
        settings = ", ".join(f"{k}={v}" for k, v in r["options"].items()) or "defaults"
        rows.append(f"| {r['name']} | {settings} | {s['median']:.1f} | {s['p95']:.1f} | {s['p99']:.1f} | "
                    f"{s['stir_score']:.1f} | {s['median'] / first:.2f} | {err:.2f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variant", action="append", metavar="NAME[:KEY=VALUE,...]",
                   help=f"an s3 configuration (repeatable; default: {' '.join(DEFAULT_VARIANTS)})")
    p.add_argument("--size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(1280, 1024),
                   metavar="WxH", help="frame size (1280x1024)")
    p.add_argument("--frames", type=int, default=60, help="clip length (60)")
    p.add_argument("--seed", type=int, default=SEED, help=f"clip seed ({SEED})")
    p.add_argument("--points", type=int, default=32, help="query points (32)")
    p.add_argument("--warmup", type=int, default=5, help="first frames left out (5)")
    p.add_argument("--json", metavar="OUT", help="also write the figures as JSON")
    args = p.parse_args(argv)
    if args.frames <= args.warmup or args.points < 1:
        p.error("need --frames > --warmup and --points >= 1")
    try:
        variants = [parse_variant(v) for v in (args.variant or DEFAULT_VARIANTS)]
        for _, kw in variants:                  # every configuration is checked before the clip is made
            make_tracker("s3", **kw)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.cache_dir = None
    with tempfile.TemporaryDirectory(prefix="s3speed_") as tmp:
        frames_path, gt = prepare_clip(args, Path(tmp))
        frames = np.load(frames_path)
    results = run(variants, frames, gt["queries"], args.warmup)
    gt = {"tracks": gt["tracks"][args.warmup:], "visible": gt["visible"][args.warmup:]}
    for r in results:
        r["tracks"] = r["tracks"][args.warmup:]
    info = machine_info(argparse.Namespace(threads=None, device="cpu"), True)
    w, h = args.size
    print(f"clip: seed {args.seed}, {w}x{h}, {args.frames} frames, {args.points} query points; variants stepped in "
          f"turn on every frame, statistics after {args.warmup} warm-up frames; {info['cpu']}, torch "
          f"{info['torch']}, {info['torch_threads']} threads\n")
    print(table(results, gt))
    if args.json:
        out = {"machine": info, "clip": {"seed": args.seed, "width": w, "height": h, "frames": args.frames,
                                         "points": args.points}, "warmup": args.warmup,
               "variants": [{"name": r["name"], "options": r["options"], **stats(r["latency_ms"])} for r in results]}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
