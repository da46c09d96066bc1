"""Query points: reading and validating user files, building grids, writing CSV.

A query is one row (t, x, y): `t` an integer frame index (0-based), `x`, `y` pixel
coordinates in the video's own resolution (x to the right, y down, the centre of the
top-left pixel at (0, 0)). Arrays of queries are (N, 3) float64 in that order
(CoTracker's convention).

Accepted files, chosen by suffix:

* ``.csv``: a header line that is exactly ``t,x,y`` (whitespace around the names and
  blank lines anywhere are allowed), then one ``t,x,y`` row per query.
* ``.json``: ``[[t, x, y], ...]`` or ``{"queries": [[t, x, y], ...]}``.

Every problem raises `InputError` with a one-line message naming the file and the line
(CSV) or query index (JSON).
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from s3tracker.errors import InputError, atomic_output

MAX_QUERIES = 100_000
"""The most queries one file may hold (a documented limit: it bounds memory and time)."""

_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_NONFINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)


def _short(text: str, limit: int = 40) -> str:
    """A field quoted for an error message, cut to `limit` characters, on one line."""
    r = repr(text)
    return r if len(r) <= limit else r[: limit - 4] + "...'"


def _read_text(path: Path) -> str:
    if not path.exists():
        raise InputError(f"no such queries file: {path}")
    if not path.is_file():
        raise InputError(f"queries path is not a file: {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read queries file {path}: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise InputError(f"{path}: line {line}: bytes that are not UTF-8 text "
                         f"(at byte {exc.start}); the queries file must be a text file") from None


def _parse_csv(path: Path, text: str) -> tuple[list[tuple[float, float, float]], list[str]]:
    """-> (rows, where): `where[i]` is the message prefix naming row i's line."""
    rows: list[tuple[float, float, float]] = []
    where: list[str] = []
    header_seen = False
    for lineno, line in enumerate(text.split("\n"), start=1):
        if not line.strip():
            continue
        fields = [f.strip() for f in line.split(",")]
        if not header_seen:
            if fields != ["t", "x", "y"]:
                raise InputError(f"{path}: line {lineno}: the header must be exactly 't,x,y', "
                                 f"found {_short(line.strip())}")
            header_seen = True
            continue
        if len(fields) != 3:
            raise InputError(f"{path}: line {lineno}: expected 3 columns (t,x,y), found {len(fields)}")
        values = []
        for name, field in zip("txy", fields):
            if _NONFINITE.fullmatch(field):
                raise InputError(f"{path}: line {lineno}: {name} is {field}; values must be finite numbers")
            if not _NUMBER.fullmatch(field):
                raise InputError(f"{path}: line {lineno}: {name} is not a number: {_short(field)}")
            value = float(field)
            if not math.isfinite(value):  # e.g. 1e999
                raise InputError(f"{path}: line {lineno}: {name} = {field} is out of range; "
                                 "values must be finite numbers")
            values.append(value)
        if len(rows) >= MAX_QUERIES:
            raise InputError(f"{path}: more than {MAX_QUERIES} queries (the limit per file)")
        rows.append((values[0], values[1], values[2]))
        where.append(f"line {lineno}: ")
    if not header_seen:
        raise InputError(f"{path}: the file is empty; expected a header 't,x,y' and one row per query")
    return rows, where


def _parse_json(path: Path, text: str) -> tuple[list[tuple[float, float, float]], list[str]]:
    if not text.strip():
        raise InputError(f"{path}: the file is empty; expected [[t, x, y], ...]")
    try:
        obj: Any = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: line {exc.lineno}: invalid JSON ({exc.msg})") from None
    except (ValueError, RecursionError) as exc:  # e.g. integers too long, nesting too deep
        raise InputError(f"{path}: invalid JSON ({exc.__class__.__name__})") from None
    if isinstance(obj, dict):
        if "queries" not in obj:
            raise InputError(f"{path}: a JSON object must hold a 'queries' list")
        obj = obj["queries"]
    if not isinstance(obj, list):
        raise InputError(f"{path}: expected a list of [t, x, y] queries, found a JSON {type(obj).__name__}")
    if len(obj) > MAX_QUERIES:
        raise InputError(f"{path}: {len(obj)} queries, more than {MAX_QUERIES} (the limit per file)")
    rows: list[tuple[float, float, float]] = []
    where: list[str] = []
    for i, item in enumerate(obj):
        if not isinstance(item, list) or len(item) != 3:
            got = f"{len(item)} values" if isinstance(item, list) else f"a JSON {type(item).__name__}"
            raise InputError(f"{path}: query {i}: expected [t, x, y], found {got}")
        values = []
        for name, v in zip("txy", item):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(f"{path}: query {i}: {name} is not a number: {_short(json.dumps(v))}")
            try:
                value = float(v)
            except OverflowError:
                value = math.inf
            if not math.isfinite(value):
                raise InputError(f"{path}: query {i}: {name} is {value}; values must be finite numbers")
            values.append(value)
        rows.append((values[0], values[1], values[2]))
        where.append("")
    return rows, where


def read_queries(path: str | os.PathLike, width: int, height: int,
                 num_frames: int | None) -> np.ndarray:
    """Read and validate a queries file (.csv or .json) -> (N, 3) float64 (t, x, y).

    `width`, `height`: the video's frame size in pixels; every query must satisfy
    0 <= x <= width - 1 and 0 <= y <= height - 1. `num_frames`: the video's length; every
    t must be an integer with 0 <= t < num_frames (None skips the upper bound, for
    streams of unknown length). At most `MAX_QUERIES` queries. `InputError` otherwise.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".json"):
        raise InputError(f"{path}: unsupported queries file type {suffix or '(none)'!r}; use .csv or .json")
    text = _read_text(path)
    rows, where = (_parse_csv if suffix == ".csv" else _parse_json)(path, text)
    if not rows:
        raise InputError(f"{path}: no queries (the file holds no rows)")
    for k, ((t, x, y), loc) in enumerate(zip(rows, where)):
        if t < 0:
            raise InputError(f"{path}: {loc}query {k} has t = {t:g}; t must be >= 0")
        if t != math.floor(t):
            raise InputError(f"{path}: {loc}query {k} has t = {t:g}; t must be an integer frame index")
        if num_frames is not None and t >= num_frames:
            raise InputError(f"{path}: {loc}query {k} has t = {t:g}, past the video's end "
                             f"(it has {num_frames} frames: t must be < {num_frames})")
        if not 0 <= x <= width - 1:
            raise InputError(f"{path}: {loc}query {k} has x = {x:g}, outside the {width}x{height} frame "
                             f"(x must be in [0, {width - 1}])")
        if not 0 <= y <= height - 1:
            raise InputError(f"{path}: {loc}query {k} has y = {y:g}, outside the {width}x{height} frame "
                             f"(y must be in [0, {height - 1}])")
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def grid_queries(n: int, width: int, height: int, t: int = 0,
                 margin: float | None = None) -> np.ndarray:
    """An n x n grid of queries at frame `t` -> (n*n, 3) float64 (t, x, y), row-major
    (y outer, x inner).

    Points are evenly spaced in [margin, width - 1 - margin] x [margin, height - 1 - margin]
    (pixels). The default margin is half the spacing on each axis, so the points are the
    centres of an n x n tiling of the frame (n = 1 gives the frame's centre).
    """
    if n < 1:
        raise ValueError(f"grid size must be >= 1, got {n}")
    if width < 1 or height < 1:
        raise ValueError(f"frame size must be positive, got {width}x{height}")

    def axis(size: int) -> np.ndarray:
        m = (size - 1) / (2 * n) if margin is None else float(margin)
        if m < 0 or 2 * m > size - 1:
            raise ValueError(f"margin {m:g} px does not fit a frame side of {size} px")
        return np.linspace(m, size - 1 - m, n)

    xs, ys = axis(width), axis(height)
    gy, gx = np.meshgrid(ys, xs, indexing="ij")
    return np.stack([np.full(n * n, float(t)), gx.ravel(), gy.ravel()], axis=1)


def write_queries_csv(path: str | os.PathLike, queries: np.ndarray) -> None:
    """Write (N, 3) queries (t, x, y) as CSV with the header ``t,x,y``, atomically.

    t is written as an integer, x and y with full float precision, so `read_queries`
    returns the same values.
    """
    q = np.asarray(queries, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"queries must be (N, 3) (t, x, y), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("queries hold NaN or inf")
    if np.any(q[:, 0] != np.round(q[:, 0])):
        raise ValueError("query frame indices t must be integers")
    lines = ["t,x,y"] + [f"{int(t)},{float(x)!r},{float(y)!r}" for t, x, y in q]
    with atomic_output(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
