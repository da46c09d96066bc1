"""Where a command's query points come from: a CSV or an N x N grid, in a field of view."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from s3tracker.errors import InputError


@dataclass(frozen=True)
class QuerySpec:
    """queries: a CSV or JSON of (t, x, y) (`data.queries.read_queries`), or grid: an N x N
    grid on frame 0; mask: a field-of-view PNG (nonzero = tissue), or fov "auto": the field
    of view found in the first frame, grid points `fov_margin` px inside it (default 3 % of
    the shorter side). Grid points start inside the field of view; points outside it count
    as hidden."""

    queries: str | None = None
    grid: int | None = None
    mask: str | None = None
    fov: str | None = None
    fov_margin: int | None = None


def prepare_queries(spec: QuerySpec, width: int, height: int, num_frames: int | None,
                    first_frame: Callable[[], np.ndarray]):
    """(queries (N, 3) float64 (t, x, y) px, fov or None) for a video `width` x `height`
    px of `num_frames` frames (None: unknown, a live source); `first_frame()` -> (H, W, 3)
    uint8 is called only when fov "auto" needs it. `InputError` for bad queries or grid."""
    from s3tracker.data.fov import auto_fov, grid_in_mask, mask_fov
    from s3tracker.data.queries import MAX_QUERIES, grid_queries, read_queries

    fov = None
    if spec.mask:
        fov = mask_fov(spec.mask, width, height)
    elif spec.fov == "auto":
        fov = auto_fov(first_frame(), margin=spec.fov_margin)
    if spec.queries:
        return read_queries(spec.queries, width, height, num_frames), fov
    largest = math.isqrt(MAX_QUERIES)
    if spec.grid is None or not 1 <= spec.grid <= largest:
        raise InputError(f"--grid {spec.grid}: the grid side must be in [1, {largest}] "
                         f"(at most {MAX_QUERIES} points)")
    if fov is None:
        return grid_queries(spec.grid, width, height), None
    return grid_in_mask(spec.grid, fov.placement), fov
