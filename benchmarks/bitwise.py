"""Did a refactoring commit change any output? The same tracks, bitwise, before and after.

    .venv/bin/python benchmarks/bitwise.py                    # the code-health commits below
    .venv/bin/python benchmarks/bitwise.py 3833818 759f779    # any commits

For each commit C, the package of C's parent and of C (`git archive ... src`, weights
included) each track the demo clip (`make demo`'s: one synthetic clip, seed 1000, 48
frames at 640x512) and every video of `--videos` (for example
`../shared/data/endonerf_pulling.mp4`) with a 10x10 grid and every tracker of
`--trackers`, and the npz files' `tracks` (T, N, 2) and `visible` (T, N) are compared
bitwise (NaN equal to NaN). The clip is made once, by the working tree's package, so every
commit sees the same frames. Prints a Markdown table (a column per video and tracker);
exits 1 when any pair differs.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

REFACTORS = [
    "9086120",  # layering: train-visibility's subcommand into cli.py
    "de9a1b4",  # one training loop (train/run.py)
    "36fa395",  # visibility.pixel_grid_sample public
    "893ac33",  # seeds from one module
    "45f4a84",  # VisibilityConfig.from_dict through the shared checker
    "e07509a",  # the fine stage samples through extract_patches
    "759f779",  # S3Tracker: keyword-only options in S3Options
    "5125a36",  # flow_at moves to model/matching.py
    "ae71d3f",  # transformer: shape comments
    "b04829c",  # FineConfig.from_dict through the shared checker
    "3833818",  # S3Session._advance as named steps
    "7f21fea",  # S3Tracker.fine_net typed
    "6e244a6",  # checkpoints serialised in memory (write_safetensors)
    "7d6a49e",  # the coarse flow computed once when support gives every guess
    "e1a772e",  # s3: two long lines wrapped
    "5a58cec",  # benchmarks take their seed ranges from data/seeds.py
    "aae37da",  # the trainers' options share RunOptions
    "4d95581",  # benchmarks: one script loader, shared clip-size and tracker-check helpers
]


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, check=True, capture_output=True, text=True).stdout.strip()


def package(commit: str, root: Path) -> Path:
    """The commit's src/ unpacked under root/<sha>; returns the folder to put on PYTHONPATH."""
    sha = git("rev-parse", "--short=7", commit)
    tree = root / sha
    if not tree.exists():
        tree.mkdir(parents=True)
        archive = subprocess.run(["git", "archive", sha, "src"], cwd=REPO, check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    return tree / "src"


def track(src: Path, clip: Path, tracker: str, out: Path) -> dict[str, np.ndarray]:
    """Run `python -m s3tracker track` from package `src` (cached per output path)."""
    if not out.exists():
        env = {**os.environ, "PYTHONPATH": str(src)}
        subprocess.run([sys.executable, "-m", "s3tracker", "track", str(clip), "--grid", "10",
                        "--tracker", tracker, "--output", str(out)], env=env, check=True,
                       stdout=subprocess.DEVNULL)
    with np.load(out) as z:
        return {"tracks": z["tracks"], "visible": z["visible"]}


def difference(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> str:
    """'bitwise equal', or how the two outputs differ."""
    if a["tracks"].shape != b["tracks"].shape:
        return f"shapes {a['tracks'].shape} / {b['tracks'].shape}"
    same_tracks = np.array_equal(a["tracks"], b["tracks"], equal_nan=True)
    same_visible = np.array_equal(a["visible"], b["visible"])
    if same_tracks and same_visible:
        return "bitwise equal"
    delta = np.nanmax(np.abs(a["tracks"] - b["tracks"]))
    return f"DIFFERENT: max |dx| {delta:.3g} px, visible flips {int((a['visible'] != b['visible']).sum())}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("commits", nargs="*", default=REFACTORS, help="commits to check against their parents")
    p.add_argument("--trackers", nargs="+", default=["lk", "s3"])
    p.add_argument("--videos", nargs="*", default=[], help="videos to track beside the demo clip")
    p.add_argument("--work", help="folder for the packages, clip and tracks (default: a temporary one)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.work or tmp)
        clip = root / "data" / "synth_01000" / "left" / "seq00"
        if not clip.exists():
            subprocess.run([sys.executable, "-m", "s3tracker", "make-data", str(root / "data"), "--clips", "1",
                            "--frames", "48", "--size", "640x512", "--seed", "1000"], check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        videos = {"demo": clip, **{Path(v).stem: Path(v).resolve() for v in args.videos}}
        columns = [(v, name) for v in videos for name in args.trackers]
        print("| commit | parent | subject | " + " | ".join(f"{v} {name}" for v, name in columns) + " |")
        print("|---|---|---|" + "---|" * len(columns))
        failed = False
        for commit in args.commits:
            after, before = git("rev-parse", "--short=7", commit), git("rev-parse", "--short=7", f"{commit}^")
            cells = []
            for v, name in columns:
                outs = [track(package(c, root), videos[v], name, root / f"{c}_{v}_{name}.npz")
                        for c in (before, after)]
                cells.append(difference(*outs))
                failed |= cells[-1] != "bitwise equal"
            subject = git("log", "-1", "--format=%s", after)[:60]
            print(f"| {after} | {before} | {subject} | " + " | ".join(cells) + " |", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
