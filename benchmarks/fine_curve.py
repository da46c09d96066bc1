"""Validation accuracy of the learned fine stage against training steps, from saved weights.

    .venv/bin/python benchmarks/fine_curve.py runs/fine/snapshots/step_*.safetensors

Each file is a fine-stage checkpoint (kind "fine", e.g. copies of a run's
`model.safetensors` taken as it trained; the step is read from its metadata). Each is
scored by `FineValidator` (held-out synthetic clips, seeds 900+, at 1280x1024; ground
truth used only here): the fine stage alone matched from the query frame with a random
coarse error (shares within 1 and 2 px), and the learned-only tracker (packaged coarse
model + this fine stage, no refinement) by its STIR delta_avg. Prints a Markdown table and
draws the curves to --plot (default docs/fine_validation_curve.png).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from s3tracker.model.checkpoint import read_checkpoint
from s3tracker.model.fine import KIND, FineConfig, load_fine
from s3tracker.train.validation import FineValidator

KEYS = (("val_fine_within_1px", "fine alone, within 1 px"), ("val_fine_within_2px", "fine alone, within 2 px"),
        ("val_stir_delta_avg", "learned-only tracker, STIR δavg"))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--clips", type=int, default=2, help="validation clips (seeds 900..)")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--plot", default="docs/fine_validation_curve.png")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    validator = FineValidator(args.clips, frames=args.frames)
    rows = []
    for path in args.checkpoints:
        step = int(read_checkpoint(path, kind=KIND, config_type=FineConfig)[3].get("step", 0))
        rows.append((step, validator(load_fine(path))))
        print(f"step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in rows[-1][1].items()), flush=True)
    rows.sort(key=lambda r: r[0])
    print("\n| step | " + " | ".join(label for _, label in KEYS) + " | mean error (px) |")
    print("|---|" + "---|" * (len(KEYS) + 1))
    for step, m in rows:
        print(f"| {step} | " + " | ".join(f"{m[k]:.3f}" for k, _ in KEYS) + f" | {m['val_fine_epe']:.2f} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for key, label in KEYS:
        ax.plot([s for s, _ in rows], [m[key] for _, m in rows], marker="o", label=label)
    ax.set_xlabel("training step (fine stage)")
    ax.set_ylabel("validation accuracy")
    ax.set_title("learned fine stage on held-out clips (seeds 900+)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.plot, dpi=110)
    print(f"\nplot: {args.plot}")


if __name__ == "__main__":
    main()
