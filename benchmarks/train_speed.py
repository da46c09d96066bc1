"""Training step time: one optimiser step of the full objective (three views, two pairs,
cycle loss, smoothness, backward, AdamW), on random-texture frames.

    .venv/bin/python benchmarks/train_speed.py --config small --batch-size 4 --steps 10
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from s3tracker.model.config import get_config
from s3tracker.model.network import S3Net
from s3tracker.train.frames import FrameBank
from s3tracker.train.objective import CycleObjective
from s3tracker.train.trainer import TrainOptions, make_batch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="small")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args()
    cfg = get_config(args.config)
    h, w = cfg.image_size
    rng = np.random.default_rng(0)
    clip = (rng.random((8, int(h * 1.25), int(w * 1.25), 3)) * 255).astype(np.uint8)
    bank = FrameBank([clip])
    opts = TrainOptions(data=[], out="", config=args.config, batch_size=args.batch_size)
    device = torch.device(args.device)
    net = S3Net(cfg)
    obj = CycleObjective(net).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    grid = (h // cfg.stride, w // cfg.stride)
    amp = device.type == "cuda"
    times = []
    for step in range(args.warmup + args.steps):
        batch = [x.to(device) for x in make_batch(bank, opts, (h, w), step, 0, grid)]
        if amp:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            loss, _, _ = obj(*batch, 0.5, False)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if amp:
            torch.cuda.synchronize()
        if step >= args.warmup:
            times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    name = torch.cuda.get_device_name() if device.type == "cuda" else (platform.processor() or platform.machine())
    print(f"config {cfg.name}, batch {args.batch_size}, size {w}x{h}, device {device} ({name}), "
          f"{torch.get_num_threads()} threads: {med:.3f} s/step median, {1 / med:.2f} steps/s "
          f"(over {args.steps} steps after {args.warmup} warm-up)")


if __name__ == "__main__":
    main()
