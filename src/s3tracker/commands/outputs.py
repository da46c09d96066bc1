"""What every command writes, written one way: outputs checked before any work, the npz
written atomically (`errors.write_npz`), and one line per output announced."""

from __future__ import annotations

import sys
from typing import TextIO

from s3tracker.errors import check_writable


def check_outputs(*paths: str | None) -> None:
    """`InputError` now, before any work, for an output that cannot be written (None and
    '-', standard output, are skipped)."""
    for path in paths:
        if path and path != "-":
            check_writable(path)


def announce(tracks: str, summary: str, overlay: str | None = None, note: str = "", out: TextIO | None = None) -> None:
    """'tracks: PATH  (summary)' and, with an overlay written, 'overlay: PATH note'."""
    out = out or sys.stdout
    print(f"tracks: {tracks if tracks != '-' else 'standard output'}  ({summary})", file=out)
    if overlay:
        print(f"overlay: {overlay}{' ' + note if note else ''}", file=out)
    out.flush()
