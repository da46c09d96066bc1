"""Pictures of training: the flow read from the affinity, and the training curves."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from s3tracker.errors import atomic_output


def flow_image(flow: torch.Tensor) -> np.ndarray:
    """flow (2, h, w) -> (h, w, 3) uint8 colour wheel picture (hue = direction, value = length)."""
    import cv2

    f = flow.numpy()
    mag, ang = cv2.cartToPolar(f[0].astype(np.float32), f[1].astype(np.float32))
    hsv = np.zeros(f.shape[1:] + (3,), np.uint8)
    hsv[..., 0] = (ang * 90 / np.pi).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / max(float(mag.max()), 1e-6) * 255, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def plot_curves(log_path: Path, png_path: Path) -> Path | None:
    """log.jsonl -> a PNG of loss, cycle accuracy and validation accuracy against steps."""
    if not Path(log_path).is_file():
        return None
    recs = [json.loads(line) for line in open(log_path) if line.strip()]
    if not recs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def series(key):
        pts = [(r["step"], r[key]) for r in recs if key in r]
        return zip(*pts) if pts else ((), ())

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for key, label in (("loss", "total"), ("loss_cycle", "cycle CE"), ("loss_smooth", "smoothness")):
        axes[0].plot(*series(key), label=label)
    axes[0].set_title("loss")
    axes[0].set_yscale("log")
    axes[0].legend()
    axes[1].plot(*series("cycle_acc"))
    axes[1].set_title("cycle accuracy (train)")
    for key, label in (("val_delta_avg", "TAP-Vid $\\delta_{avg}$"), ("val_stir_delta_avg", "STIR $\\delta_{avg}$")):
        axes[2].plot(*series(key), marker="o", label=label)
    axes[2].set_title("validation tracking accuracy (held-out synthetic)")
    axes[2].legend()
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_output(png_path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return Path(png_path)
