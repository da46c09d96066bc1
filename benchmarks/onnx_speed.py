"""Per-network time of the s3 tracker's networks: torch against ONNX Runtime (CPU provider).

    .venv/bin/python benchmarks/onnx_speed.py                     # 32 points, 50 repeats
    .venv/bin/python benchmarks/onnx_speed.py --points 100 --threads 1 --json onnx.json
    .venv/bin/python benchmarks/onnx_speed.py --export DIR        # an existing export

Each network is called as the tracker calls it on one frame of a video at the packaged
model's working size (frames resized to 320x256; at 1280x1024 the fine stage samples every
2 px): the encoder on one working-size frame, the pair transformer on two encodings, the fine
net on `--points` windows of 35 x 35 samples (the search window) and of 27 x 27 (the
re-centred read and each new reference), the classifier on `--points` patch pairs (called
four times a frame: the recovery's classifier and the reported flag's, one architecture, each
on the query look and the recent look). "frame" adds these up, the classifier four times
(re-detection's extra pair transformer, every other frame, left out).

Torch (the packaged weights, `inference_mode`, the fine net on a channels_last input as
`FineMatcher.features` gives it) and the ONNX Runtime runners (`model.onnx_runtime`, the
tensor conversions included) are timed alternately, call by call, after `--warmup` calls
each, so that a machine busy with other work slows both alike; printed: the median ms of
each and their ratio, and the largest output difference. Without --export the graphs are
exported into a temporary folder first.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable

import torch

from s3tracker.model.checkpoint import load_model
from s3tracker.model.fine import MARGIN, FineMatcher, load_fine
from s3tracker.model.onnx_manifest import packaged_weights
from s3tracker.model.visibility import load_visibility


def _median_ms(fn: Callable[[], object], other: Callable[[], object], repeats: int, warmup: int
               ) -> tuple[float, float]:
    """Median ms of fn and of other, called alternately `repeats` times after `warmup` each."""
    for _ in range(warmup):
        fn(), other()
    a, b = [], []
    for _ in range(repeats):
        for f, out in ((fn, a), (other, b)):
            t0 = time.perf_counter()
            f()
            out.append((time.perf_counter() - t0) * 1000)
    return statistics.median(a), statistics.median(b)


def _diff(x, y) -> float:
    xs, ys = (x,) if isinstance(x, torch.Tensor) else x, (y,) if isinstance(y, torch.Tensor) else y
    return max(float((p - q).abs().max()) for p, q in zip(xs, ys))


def cases(folder: str, points: int) -> dict[str, tuple[Callable, Callable, int]]:
    """Per network: (torch call, ONNX Runtime call, calls per frame) on fixed inputs."""
    from s3tracker.model.onnx_runtime import OnnxFineNet, OnnxS3Net, OnnxVisibilityNet

    net, fine, vis = (load_model(packaged_weights("s3net")), load_fine(packaged_weights("fine")),
                      load_visibility(packaged_weights("visibility")))
    o_net, o_fine, o_vis = OnnxS3Net(folder), OnnxFineNet(folder), OnnxVisibilityNet(folder)
    g = torch.Generator().manual_seed(0)
    h, w = net.config.image_size
    image = torch.rand(1, 3, h, w, generator=g)
    with torch.inference_mode():
        e0, e1 = net.encode(image), net.encode(torch.rand(1, 3, h, w, generator=g))
    m = FineMatcher(fine)
    big, small = (2 * r + 1 + 2 * MARGIN for r in (m.radius, m.back_radius))
    win = {s: torch.rand(points, 3, s, s, generator=g).contiguous(memory_format=torch.channels_last)
           for s in (big, small)}
    p = vis.patch_size
    ref, cur = torch.rand(points, 3, p, p, generator=g), torch.rand(points, 3, p, p, generator=g)
    return {
        f"encoder (1, 3, {h}, {w})": (lambda: net.encode(image), lambda: o_net.encode(image), 1),
        f"pair ({tuple(e0.shape)} x 2)": (lambda: net.pair(e0, e1), lambda: o_net.pair(e0, e1), 1),
        f"fine ({points}, 3, {big}, {big})": (lambda: fine(win[big]), lambda: o_fine(win[big]), 1),
        f"fine ({points}, 3, {small}, {small})": (lambda: fine(win[small]), lambda: o_fine(win[small]), 1),
        f"visibility ({points}, 3, {p}, {p}) x 4": (lambda: vis.probability(ref, cur),
                                                    lambda: o_vis.probability(ref, cur), 4),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--export", metavar="DIR", help="an export folder (default: export into a temporary one)")
    p.add_argument("--points", type=int, default=32, help="points per frame (fine windows, classifier pairs)")
    p.add_argument("--repeats", type=int, default=50, help="timed calls of each network and backend")
    p.add_argument("--warmup", type=int, default=5, help="untimed calls first")
    p.add_argument("--threads", type=int, help="threads of both torch and ONNX Runtime (default: torch's)")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.export
        if folder is None:
            from s3tracker.model.onnx_export import export_onnx

            folder = os.path.join(tmp, "onnx")
            export_onnx(folder)
        rows = []
        with torch.inference_mode():
            for name, (t_fn, o_fn, per_frame) in cases(folder, args.points).items():
                t_ms, o_ms = _median_ms(t_fn, o_fn, args.repeats, args.warmup)
                rows.append({"network": name, "torch_ms": t_ms, "onnxruntime_ms": o_ms, "per_frame": per_frame,
                             "max_abs_diff": _diff(t_fn(), o_fn())})
    import onnxruntime

    total = {k: sum(r[k] * r["per_frame"] for r in rows) for k in ("torch_ms", "onnxruntime_ms")}
    info = {"cpu": platform.processor() or platform.machine(), "logical_cpus": os.cpu_count(),
            "load_average": os.getloadavg()[0], "torch": torch.__version__, "onnxruntime": onnxruntime.__version__,
            "threads": torch.get_num_threads(), "points": args.points, "repeats": args.repeats}
    print(" ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in info.items()))
    print("| network | torch ms | onnxruntime ms | onnxruntime / torch | max abs diff |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['network']} | {r['torch_ms']:.2f} | {r['onnxruntime_ms']:.2f} | "
              f"{r['onnxruntime_ms'] / r['torch_ms']:.2f} | {r['max_abs_diff']:.1e} |")
    print(f"| frame (the above, visibility x 4) | {total['torch_ms']:.2f} | {total['onnxruntime_ms']:.2f} | "
          f"{total['onnxruntime_ms'] / total['torch_ms']:.2f} | |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": info, "rows": rows, "frame": total}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
