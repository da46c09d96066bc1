"""Start-up time of the `s3tracker` command: `--help`, and `track --tracker lk` on a small clip.

    .venv/bin/python benchmarks/startup.py [--clip FOLDER] [--runs 5]

Each command runs `--runs` times in a fresh process (`python -m s3tracker ...`, with this
interpreter and its environment, so PYTHONPATH=OTHER/src times another checkout); the
script prints the median and the range of the wall times, and whether torch was imported
(from `python -X importtime`). Without --clip it makes a small synthetic clip
(12 frames, 160x128, seed 1000) in a temporary folder first.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _python(*args: str) -> list[str]:
    return [sys.executable, *args]


def _time(cmd: list[str], runs: int) -> list[float]:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        times.append(time.perf_counter() - t0)
    return times


def _imports_torch(cmd: list[str]) -> bool:
    proc = subprocess.run([cmd[0], "-X", "importtime", *cmd[1:]], capture_output=True, text=True, check=True)
    return any(line.rsplit("|", 1)[-1].strip() == "torch" for line in proc.stderr.splitlines())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clip", help="video or frame folder to track (default: a small generated clip)")
    p.add_argument("--runs", type=int, default=5)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        clip = args.clip
        if clip is None:
            subprocess.run(_python("-m", "s3tracker", "make-data", f"{tmp}/data", "--clips", "1", "--frames", "12",
                                   "--size", "160x128", "--seed", "1000", "--points", "4"),
                           check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            clip = f"{tmp}/data/synth_01000/left/seq00"
        commands = {
            "s3tracker --help": _python("-m", "s3tracker", "--help"),
            "s3tracker track --grid 4 --tracker lk": _python("-m", "s3tracker", "track", clip, "--grid", "4",
                                                             "--tracker", "lk", "--output", str(Path(tmp) / "x.npz")),
        }
        print(f"python {sys.version.split()[0]}, {args.runs} runs each, clip {clip}")
        print("| command | median (s) | min (s) | max (s) | imports torch |")
        print("|---|---|---|---|---|")
        for name, cmd in commands.items():
            times = _time(cmd, args.runs)
            print(f"| `{name}` | {statistics.median(times):.3f} | {min(times):.3f} | {max(times):.3f} | "
                  f"{'yes' if _imports_torch(cmd) else 'no'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
