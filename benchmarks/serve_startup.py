"""Start-up time of `s3tracker serve`: from the command's start to its address printed, and to
the page and its first API answer served (issue 27 asks for under 2 s).

    .venv/bin/python benchmarks/serve_startup.py [--runs 5]

Each run starts `python -m s3tracker serve --port 0` in a fresh process (this interpreter
and its environment), reads the address it prints, fetches `/` and `/api/config` from
127.0.0.1, and stops it. Prints the median and the range of each figure, in seconds.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
import urllib.request


def one_run() -> tuple[float, float]:
    """-> (s to the address printed, s to / and /api/config answered)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "s3tracker", "serve", "--port", "0", "--tracker", "lk"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        printed = time.perf_counter() - t0
        if not line.startswith("s3tracker serve: http://"):
            raise SystemExit(f"unexpected output: {line!r} {proc.stderr.read()}")
        url = line.split()[2]
        for path in ("", "api/config"):
            with urllib.request.urlopen(url + path, timeout=30) as r:
                r.read()
        return printed, time.perf_counter() - t0
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5, help="fresh processes to time (default 5)")
    args = p.parse_args(argv)
    runs = [one_run() for _ in range(args.runs)]
    for k, what in enumerate(("address printed", "page and /api/config served")):
        values = [r[k] for r in runs]
        print(f"serve start-up, {what}: median {statistics.median(values):.2f} s "
              f"(range {min(values):.2f}-{max(values):.2f}, {len(values)} runs)")


if __name__ == "__main__":
    main()
