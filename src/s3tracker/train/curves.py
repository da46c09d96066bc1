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


Panel = tuple[str, list[tuple[str, str]], bool]      # (title, [(log key, label)], log-scale y)

CRW_PANELS: list[Panel] = [
    ("loss", [("loss", "total"), ("loss_cycle", "cycle CE"), ("loss_smooth", "smoothness")], True),
    ("cycle accuracy (train)", [("cycle_acc", "cycle accuracy")], False),
    ("validation tracking accuracy (held-out synthetic)",
     [("val_delta_avg", "TAP-Vid $\\delta_{avg}$"), ("val_stir_delta_avg", "STIR $\\delta_{avg}$")], False),
]


def plot_log(log_path: Path, png_path: Path, panels: list[Panel]) -> Path | None:
    """log.jsonl (one JSON object per logged step) -> a PNG with one panel per entry of
    `panels`, each plotting its keys against steps (validation keys, logged rarely, with
    markers). Returns None when there is nothing to plot yet."""
    if not Path(log_path).is_file():
        return None
    recs = [json.loads(line) for line in open(log_path) if line.strip()]
    if not recs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(4.4 * len(panels), 3.6))
    for ax, (title, keys, log_y) in zip(np.atleast_1d(axes), panels):
        for key, label in keys:
            pts = [(r["step"], r[key]) for r in recs if key in r]
            if pts:
                ax.plot(*zip(*pts), label=label, marker="o" if key.startswith("val_") else None)
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if log_y:
            ax.set_yscale("log")
        if len(keys) > 1 and ax.get_legend_handles_labels()[0]:
            ax.legend()
    fig.tight_layout()
    with atomic_output(png_path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return Path(png_path)


FINE_PANELS: list[Panel] = [
    ("loss (fine stage)", [("loss", "total"), ("loss_cycle", "local cycle CE"), ("loss_readout", "read-out")], True),
    ("cycle accuracy (train, < 0.5 samples)", [("cycle_acc", "cycle accuracy")], False),
    ("validation: learned fine stage alone, 1280x1024",
     [("val_fine_within_1px", "share within 1 px"), ("val_fine_within_2px", "share within 2 px"),
      ("val_stir_delta_avg", "learned-only tracker, STIR $\\delta_{avg}$")], False),
]


def plot_curves(log_path: Path, png_path: Path, stage: str = "coarse") -> Path | None:
    """A trainer's curves: loss terms, cycle accuracy, validation accuracy (panels per stage)."""
    return plot_log(log_path, png_path, FINE_PANELS if stage == "fine" else CRW_PANELS)
