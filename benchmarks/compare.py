"""Compare trackers on a generated evaluation set: the README's results table.

    .venv/bin/python benchmarks/compare.py      # zero, lk, dis, s3-coarse, s3-novis, s3, s3-lk at 1280x1024
    .venv/bin/python benchmarks/compare.py --ablation   # s3 with one part changed per row

Generates the evaluation set if it is not there yet (`s3tracker make-data data/eval
--clips 8 --frames 48 --size 1280x1024 --seed 1000`: evaluation seeds are >= 1000, never
used for training), runs `s3tracker evaluate` for each tracker, prints a Markdown table
(STIR delta_avg and EPE, TAP-Vid delta_avg, AJ and OA, ms/frame median and P95), and
draws STIR accuracy against threshold to docs/stir_accuracy.png. `--ablation` runs the
rows of `ABLATION` instead (s3 with one part switched: re-detection, the guess, milestone
reference, chained reference's step, the fine stage's low-pass, neighbour support,
references, fine stage, refinement) and prints STIR delta_avg, AJ, OA and ms/frame for
each.
"""

from __future__ import annotations

import argparse
import platform
from pathlib import Path

import torch

from s3tracker.data.seeds import EVALUATION_START
from s3tracker.data.synthetic import make_dataset
from s3tracker.eval.evaluate import evaluate
from s3tracker.eval.metrics import STIR_THRESHOLDS


ABLATION: list[tuple[str, str, dict]] = [
    ("s3 (default: both references, neighbour support, re-detection, fine on, refinement off)", "s3", {}),
    ("no re-detection from the query frame", "s3", {"redetect_every": 0}),
    ("re-detection of hidden points only", "s3", {"redetect_visible": False}),
    ("the neighbours' velocity as the guess", "s3", {"guess": "velocity"}),
    ("a milestone reference every 8 frames", "s3", {"milestone_every": 8}),
    ("the chained reference moved on every frame", "s3", {"chain_step": 0.0}),
    ("the fine stage's frame not low-passed", "s3", {"antialias": 0.0}),
    ("no neighbour support", "s3", {"support": False}),
    ("support without the slip check", "s3", {"slip_threshold": 0.0}),
    ("chained only", "s3", {"references": "chain"}),
    ("direct only", "s3", {"references": "direct"}),
    ("fine stage off", "s3", {"fine": False}),
    ("refinement on (s3-lk)", "s3", {"refine": True}),
    ("fine off, refinement on (the previous s3)", "s3", {"fine": False, "refine": True}),
]


def ablation_table(results: list[dict]) -> str:
    rows = ["| setting | STIR δavg | AJ | OA | ms/frame median |", "|---|---|---|---|---|"]
    for label, r in results:
        t = r["tapvid"] or {}
        rows.append(f"| {label} | {r['stir']['delta_avg']:.3f} | {t.get('average_jaccard', float('nan')):.3f} "
                    f"| {t.get('occlusion_accuracy', float('nan')):.3f} | {r['latency_ms']['median']:.1f} |")
    return "\n".join(rows)


def table(results: list[dict]) -> str:
    rows = ["| tracker | STIR δavg | STIR EPE (px) | TAP-Vid δavg | AJ | OA | ms/frame median | ms/frame P95 |",
            "|---|---|---|---|---|---|---|---|"]
    for r in results:
        s, t, lat = r["stir"], r["tapvid"] or {}, r["latency_ms"]
        fmt = lambda v, f="{:.3f}": "–" if v is None else f.format(v)
        rows.append(f"| {r['tracker']} | {fmt(s['delta_avg'])} | {fmt(s['epe'], '{:.2f}')} | {fmt(t.get('delta_avg'))} "
                    f"| {fmt(t.get('average_jaccard'))} | {fmt(t.get('occlusion_accuracy'))} "
                    f"| {fmt(lat['median'], '{:.1f}')} | {fmt(lat['p95'], '{:.1f}')} |")
    c, e = results[0]["stir_control"], results[0].get("stir_exact_truth")
    rows.append(f"| *control (start points)* | {c['delta_avg']:.3f} | {c['epe']:.2f} | | | | | |")
    if e is not None:
        rows.append(f"| *exact truth (the ceiling)* | {e['delta_avg']:.3f} | {e['epe']:.2f} | | | | | |")
    return "\n".join(rows)


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for r in results:
        acc = [r["stir"]["acc"][str(t)] for t in STIR_THRESHOLDS]
        ax.plot(STIR_THRESHOLDS, acc, marker="o", label=f"{r['tracker']} (δavg {r['stir']['delta_avg']:.3f})")
    ax.set_xscale("log", base=2)
    ax.set_xticks(STIR_THRESHOLDS, [str(t) for t in STIR_THRESHOLDS])
    ax.set_xlabel("threshold τ (px at 1280x1024)")
    ax.set_ylabel("share of end points within τ")
    ax.set_title("STIR protocol, generated evaluation set")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/eval")
    p.add_argument("--trackers", nargs="+", default=["zero", "lk", "dis", "s3-coarse", "s3-novis", "s3", "s3-lk"])
    p.add_argument("--ablation", action="store_true", help="run the ablation rows instead of --trackers")
    p.add_argument("--out", default="outputs/compare", help="per-tracker JSON results")
    p.add_argument("--plot", default="docs/stir_accuracy.png")
    p.add_argument("--clips", type=int, default=8)
    p.add_argument("--frames", type=int, default=48)
    p.add_argument("--size", default="1280x1024")
    args = p.parse_args()
    data = Path(args.data)
    if not data.is_dir():
        w, h = (int(v) for v in args.size.split("x"))
        make_dataset(data, clips=args.clips, frames=args.frames, width=w, height=h, seed=EVALUATION_START)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.ablation:
        done = [(label, evaluate(data, name, out / f"ablation_{i}.json", tracker_options=opts))
                for i, (label, name, opts) in enumerate(ABLATION)]
        print(ablation_table(done))
        (out / "ablation.md").write_text(ablation_table(done) + "\n")
        return
    results = [evaluate(data, name, out / f"{name}.json") for name in args.trackers]
    print(f"\n{len(results[0:1]) and results[0]['n_clips']} clips under {data}; CPU: {platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads\n")
    print(table(results))
    plot(results, Path(args.plot))
    (out / "table.md").write_text(table(results) + "\n")
    print(f"\nplot: {args.plot}; results: {out}/")


if __name__ == "__main__":
    main()
