"""Stereo 3-D tracking: any 2-D tracker on the left view, a disparity stage per point, and
triangulation into the left camera frame (mm).

    session = StereoTracker(tracker, rect).online(queries)
    for left, right in frames:                          # (H, W, 3) uint8 RGB each
        out = session.step(left, right)                 # StereoStep: xy, visible, xy_right,
                                                        # visible_right, points_3d (N, 3) mm

The 2-D tracker runs on the original left frames (its tracks are the same as without
stereo). For the disparity each pair is rectified (`s3tracker.data.stereo.Rectification`,
identity for STIR's and the generator's row-aligned views) and each point is looked for in
the right view along its row, by one of two stages:

* `LearnedDisparity` (`s3`, the default): the learned matcher's fine stage (its features of
  the full-resolution views, 2 px per sample at 1280 wide), constrained to the epipolar row.
  Coarse: at a point's first frame, and whenever the previous frame's disparity (otherwise
  the guess: one window around it) fails, a 3 x 3 block of the point's left features is
  matched along its row in windows of right features laid over [0, `max_disparity`]; the
  best-scoring window whose match passes the left-right check wins. Fine: the soft-argmax
  of the block's mean cosine similarity along the row, within a sample of its peak: sub-
  pixel. Left-right consistency: the right match's descriptor is read back along the left
  row and must land within `lr_threshold` samples of the point, else the disparity is
  invalid (NaN) and `visible_right` False. Smooth-surface check: a plane d = a + b x + c y
  is fitted robustly to the frame's consistent disparities; a point more than
  `surface_tol` samples from it is re-read in one window at the plane's prediction and
  dropped if it still disagrees (this removes most false matches 40-70 px away). A
  temporal filter then moves a point's disparity a quarter of the way to a new one within
  3 samples of it (one further off restarts it). (S3Net's own affinity, read along the
  row, was tried as the coarse stage: its nodes are 32 px apart at 1280 wide and its
  median error was 22 px on the stereo set.)
* `SGBMDisparity` (`sgbm`, the classical peer): OpenCV's semi-global block matching over the
  whole rectified pair (with its own left-right check), read bilinearly at each point.

A point's 3-D position is NaN where its disparity is invalid or it is not visible in the
left view. Units: pixels of the original views; mm.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Iterable

import cv2
import numpy as np

from s3tracker.data.stereo import Rectification
from s3tracker.errors import InputError
from s3tracker.tracking.base import OnlineSession, Tracker, iter_frames

DISPARITY_STAGES = ("s3", "sgbm")


def default_max_disparity(width: int) -> float:
    """Largest disparity searched, px: 128 at 1280 wide (STIR's matches lie in 8-105)."""
    return 128.0 * width / 1280.0


def min_disparity(width: int) -> float:
    """Smallest disparity accepted, px: 4 at 1280 wide (a depth of about 1.1 m at STIR's
    focal length and baseline; smaller ones are noise that triangulates far away)."""
    return 4.0 * width / 1280.0


@dataclass
class StereoStep:
    """One frame: xy (N, 2) float32 left px, visible (N,) bool, xy_right (N, 2) float32 right
    px (NaN where unknown), visible_right (N,) bool, disparity (N,) float32 rectified px (NaN
    where invalid), points_3d (N, 3) float32 mm in the left camera frame (NaN where unknown)."""

    xy: np.ndarray
    visible: np.ndarray
    xy_right: np.ndarray
    visible_right: np.ndarray
    disparity: np.ndarray
    points_3d: np.ndarray


@dataclass
class StereoResult:
    """tracks (T, N, 2), visible (T, N), tracks_right (T, N, 2), visible_right (T, N),
    disparity (T, N) px, points_3d (T, N, 3) float32 mm; latency_ms (T,) the whole step and
    stereo_ms (T,) its disparity stage and triangulation."""

    tracks: np.ndarray
    visible: np.ndarray
    tracks_right: np.ndarray
    visible_right: np.ndarray
    disparity: np.ndarray
    points_3d: np.ndarray
    latency_ms: np.ndarray
    stereo_ms: np.ndarray


class DisparityStage:
    """Finds rectified points of the left view in the right view along their rows."""

    def reset(self, n: int) -> None:
        """Forget the state of a previous stream; n points follow."""

    def __call__(self, left: np.ndarray, right: np.ndarray, xy: np.ndarray, active: np.ndarray
                 ) -> np.ndarray:
        """Rectified frames (H, W, 3) uint8, rectified left points (N, 2), active (N,) bool ->
        column offsets x_left - x_right (N,) float32 px (NaN where invalid or inactive)."""
        raise NotImplementedError


class SGBMDisparity(DisparityStage):
    """OpenCV StereoSGBM over the whole pair (block 5, P1 = 8 * 3 * 25, P2 = 32 * 3 * 25,
    uniqueness 10, speckle filter 100 px / 2, left-right check 1 px), read bilinearly at the
    points (at the rounded pixel where a neighbour is invalid)."""

    def __init__(self, max_disparity: float | None = None, block: int = 5):
        self.max_disparity, self.block = max_disparity, block
        self._sgbm, self._width = None, None

    def _matcher(self, width: int):
        if self._sgbm is None or self._width != width:
            nd = int(math.ceil((self.max_disparity or default_max_disparity(width)) / 16.0)) * 16
            b = self.block
            self._sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=max(16, nd), blockSize=b,
                                               P1=8 * 3 * b * b, P2=32 * 3 * b * b, disp12MaxDiff=1,
                                               uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                               mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
            self._width = width
        return self._sgbm

    def disparity_map(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Rectified frames -> (H, W) float32 column offsets px, NaN where SGBM has none."""
        gl, gr = (cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in (left, right))
        d = self._matcher(left.shape[1]).compute(gl, gr).astype(np.float32) / 16.0
        d[d < min_disparity(left.shape[1])] = np.nan
        return d

    def __call__(self, left, right, xy, active):
        d = self.disparity_map(left, right)
        return read_map(d, xy, active)


def read_map(d: np.ndarray, xy: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Bilinear read of a map (H, W) with NaN holes at points (N, 2) -> (N,) float32; the
    rounded pixel's value where a neighbour is NaN; NaN outside the map or where inactive."""
    h, w = d.shape
    out = np.full(len(xy), np.nan, np.float32)
    for i in np.flatnonzero(active & np.isfinite(xy).all(1)):
        x, y = float(xy[i, 0]), float(xy[i, 1])
        if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
            continue
        x0, y0 = min(int(x), w - 2), min(int(y), h - 2)
        fx, fy = x - x0, y - y0
        q = d[y0:y0 + 2, x0:x0 + 2]
        if np.isfinite(q).all():
            out[i] = (q[0, 0] * (1 - fx) * (1 - fy) + q[0, 1] * fx * (1 - fy) + q[1, 0] * (1 - fx) * fy
                      + q[1, 1] * fx * fy)
        else:
            out[i] = d[int(round(y)), int(round(x))]
    return out


def _block_readout(block, window, scale, around: int = 1):
    """Block matching with learned features along the centre row: block (n, C, k, k) left
    features around the point, window (n, C, S, S) right features -> (offset (n,) samples
    of the best match from the window's centre, soft-argmax within `around` samples of the
    peak of the mean cosine similarity over the block, and that peak's logit (n,))."""
    import torch

    k, s = block.shape[-1], window.shape[-1]
    a, c = k // 2, s // 2
    rows = window[:, :, c - a:c + a + 1, :].unfold(3, k, 1)                      # (n, C, k, S-k+1, k)
    logits = torch.einsum("ncyx,ncyjx->nj", block, rows) / (k * k) * scale
    grid = torch.arange(logits.shape[1], dtype=logits.dtype, device=logits.device) + a - c
    peak = logits.max(-1).values
    best = grid[logits.argmax(-1)]
    logits = logits.masked_fill((grid[None] - best[:, None]).abs() > around, float("-inf"))
    return logits.softmax(-1) @ grid, peak


def _row_readout(desc, rows, scale, around: int = 1):
    """desc (n, C); rows (n, C, S) features along a row -> (offset (n,) samples from the
    centre: soft-argmax within `around` samples of the peak, the peak's logit (n,), which is
    comparable across windows)."""
    import torch

    logits = torch.einsum("nc,ncs->ns", desc, rows) * scale
    s = rows.shape[-1]
    grid = torch.arange(s, dtype=logits.dtype, device=logits.device) - s // 2
    peak = logits.max(-1).values
    best = grid[logits.argmax(-1)]
    logits = logits.masked_fill((grid[None] - best[:, None]).abs() > around, float("-inf"))
    return logits.softmax(-1) @ grid, peak


def surface_outliers(xy: np.ndarray, d: np.ndarray, tol: float, min_points: int = 6, iterations: int = 4
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Disparities d (n,) of points xy (n, 2) against a plane d = a + b x + c y fitted to
    the consistent ones (tissue is a smooth surface: disparity varies slowly across the
    frame) -> (outlier (n,) bool, the plane's prediction (n,)). Fitted by least squares
    on the points within `tol` px of the current fit, starting from the median; with fewer
    than `min_points` finite values nothing is an outlier and the prediction is NaN."""
    ok = np.isfinite(d)
    pred = np.full(len(d), np.nan)
    if ok.sum() < min_points:
        return np.zeros(len(d), bool), pred
    A = np.concatenate([np.ones((len(d), 1)), np.asarray(xy, np.float64)], 1)
    pred = np.full(len(d), float(np.median(d[ok])))
    for _ in range(iterations):
        inl = ok & (np.abs(d - pred) <= (tol if _ else 3 * tol))
        if inl.sum() < 3:
            break
        coef, *_ = np.linalg.lstsq(A[inl], d[inl], rcond=None)
        pred = A @ coef
    return ok & (np.abs(d - pred) > tol), pred


class LearnedDisparity(DisparityStage):
    """The learned disparity: the fine stage's features scanned along the epipolar row
    (coarse), read to sub-pixel in the best window, with a left-right check (see the
    module's notes). `tracker`: an `S3Tracker` whose fine network is used (the packaged one
    when None). `sample_step`: video px between feature samples (default the fine stage's
    own, 2 px at 1280 wide). `block`: side (samples) of the block of left features matched
    (1: the point's descriptor alone). `surface_tol` (samples): the smooth-surface check's
    tolerance. `smoothing`, `gate` (samples): the temporal filter (smoothing 1: none).
    Defaults chosen on one validation clip (seed 900, 1280x1024, 16 frames, 48 points), at
    ground-truth left positions: block 3 (from 1), the surface check and the filter at 0.25
    within 3 samples took the median error from 0.80 to 0.43 px and the share over 2 px from
    25% to 7%, the valid share from 96% to 90%."""

    def __init__(self, tracker=None, device: str = "cpu", max_disparity: float | None = None,
                 lr_threshold: float = 1.0, sample_step: float | None = None, smoothing: float = 0.25,
                 gate: float = 3.0, block: int = 3, surface_tol: float = 4.0):
        import torch

        if tracker is not None and getattr(tracker, "fine", None) is not None:
            self.fine, self.device = tracker.fine, tracker.device
        else:                                              # the fine network alone, not a whole tracker
            from s3tracker.model.checkpoint import torch_device
            from s3tracker.model.fine import FineMatcher, load_fine
            from s3tracker.tracking.s3 import DEFAULT_FINE, installed_weights

            self.device = torch_device(device)
            self.fine = FineMatcher(load_fine(installed_weights(DEFAULT_FINE, "fine stage", "use --disparity sgbm"),
                                              self.device))
        self.max_disparity, self.lr_threshold, self.sample_step = max_disparity, lr_threshold, sample_step
        self.smoothing, self.gate, self.block, self.surface_tol = smoothing, gate, block, surface_tol
        self.prev: np.ndarray | None = None            # (N,) last valid column offsets, NaN = none
        self.scans = 0                                 # frames on which some point needed the full scan
        self._torch = torch

    def reset(self, n: int) -> None:
        self.prev = np.full(n, np.nan, np.float32)
        self.scans = 0

    def _tensor(self, frame: np.ndarray):
        t = self._torch
        return t.from_numpy(np.ascontiguousarray(frame)).to(self.device).permute(2, 0, 1)[None].float() / 255.0

    def _windows(self, rt, pts: np.ndarray, desc, lf, offs: np.ndarray, step: float
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Match points (n, 2) in windows at column offsets offs (n, m) (NaN: no window) ->
        (right columns (n,), consistent (n,) bool): per point the best-scoring window whose
        match passes the left-right check (NaN and False where none does)."""
        torch = self._torch
        from s3tracker.model.fine import sample_descriptors

        r, b = self.fine.radius, self.fine.back_radius
        rows, cols = np.nonzero(np.isfinite(offs))
        centres = np.stack([pts[rows, 0] - offs[rows, cols], pts[rows, 1]], 1)
        fmap = self.fine.features(rt, torch.from_numpy(centres.astype(np.float32)).to(self.device), r, step)
        rsel = torch.from_numpy(rows).to(self.device)
        if self.block > 1:
            a = self.block // 2
            off, score = _block_readout(lf[rsel][:, :, b - a:b + a + 1, b - a:b + a + 1], fmap, self.fine.net.scale)
        else:
            off, score = _row_readout(desc[rsel], fmap[:, :, r, :], self.fine.net.scale)
        rdesc = sample_descriptors(fmap, torch.stack([off, torch.zeros_like(off)], 1))
        back, _ = _row_readout(rdesc, lf[rsel][:, :, b, :], self.fine.net.scale)   # left-right check
        good = (back.abs() <= self.lr_threshold).cpu().numpy()
        best = np.full(offs.shape, -np.inf, np.float32)
        best[rows[good], cols[good]] = score.cpu().numpy()[good]
        xr_all = np.full(offs.shape, np.nan, np.float32)
        xr_all[rows, cols] = centres[:, 0] + off.cpu().numpy() * step
        pick = best.argmax(1)
        ok = np.isfinite(best[np.arange(len(pts)), pick])
        return np.where(ok, xr_all[np.arange(len(pts)), pick], np.nan), ok

    def __call__(self, left, right, xy, active):
        torch = self._torch
        n = len(xy)
        if self.prev is None or len(self.prev) != n:
            self.reset(n)
        out = np.full(n, np.nan, np.float32)
        idx = np.flatnonzero(active & np.isfinite(xy).all(1))
        if not len(idx):
            self.prev[:] = np.nan
            return out
        W = left.shape[1]
        step = self.sample_step or self.fine.step(W)
        r, b = self.fine.radius, self.fine.back_radius
        dmax = self.max_disparity or default_max_disparity(W)
        span = 2 * r * step                                                # one window, px
        scan = (np.arange(int(math.ceil((dmax + step) / span))) + 0.5) * span
        with torch.inference_mode():
            lt, rt = self._tensor(left), self._tensor(right)
            pts = xy[idx].astype(np.float32)
            lf = self.fine.features(lt, torch.from_numpy(pts).to(self.device), b, step)    # (n, C, 2b+1, 2b+1) left windows
            desc = lf[:, :, b, b].contiguous()
            guess = self.prev[idx]
            xr = np.full(len(idx), np.nan, np.float32)
            ok = np.zeros(len(idx), bool)
            have = np.isfinite(guess)
            if have.any():                                                 # one window around the guess
                xr[have], ok[have] = self._windows(rt, pts[have], desc[torch.from_numpy(have).to(self.device)],
                                                   lf[torch.from_numpy(have).to(self.device)], guess[have, None],
                                                   step)
            need = ~ok                                                     # no guess, or it failed: scan the row
            if need.any():
                self.scans += 1
                sel = torch.from_numpy(need).to(self.device)
                xr[need], ok[need] = self._windows(rt, pts[need], desc[sel], lf[sel],
                                                   np.broadcast_to(scan, (int(need.sum()), len(scan))).copy(), step)
            found = (pts[:, 0] - xr).astype(np.float32)
            ok &= np.isfinite(found) & (found >= min_disparity(W)) & (found <= dmax + step)
            # smooth-surface check: a match far from the plane through the others is re-read
            # in one window at the plane's prediction, and dropped if it still disagrees
            tol = self.surface_tol * step
            bad, plane = surface_outliers(pts, np.where(ok, found, np.nan), tol)
            if bad.any():
                sel = torch.from_numpy(bad).to(self.device)
                x2, ok2 = self._windows(rt, pts[bad], desc[sel], lf[sel], plane[bad, None].astype(np.float32), step)
                f2 = pts[bad, 0] - x2
                ok2 &= np.isfinite(f2) & (np.abs(f2 - plane[bad]) <= tol)
                found[bad], ok[bad] = np.where(ok2, f2, np.nan), ok2
        # temporal filter: a disparity that agrees with the point's filtered one (within
        # `gate` samples) moves it by `smoothing`; one that does not restarts it
        prev = self.prev[idx]
        near = ok & np.isfinite(prev) & (np.abs(found - prev) <= self.gate * step)
        found = np.where(near, prev + self.smoothing * (found - prev), found).astype(np.float32)
        out[idx[ok]] = found[ok]
        self.prev[:] = np.nan
        self.prev[idx] = np.where(ok, found, np.nan)
        return out


def make_disparity(name: str, tracker: Tracker | None = None, device: str = "cpu") -> DisparityStage:
    """A disparity stage by name: "s3" (learned; reuses `tracker`'s networks when it is an
    s3 tracker) or "sgbm"."""
    if name == "sgbm":
        return SGBMDisparity()
    if name == "s3":
        return LearnedDisparity(tracker if getattr(tracker, "fine", None) is not None else None, device=device)
    raise InputError(f"unknown disparity stage '{name}' (choose from: {', '.join(DISPARITY_STAGES)})")


class StereoSession:
    """Streaming 3-D tracking of queries (N, 3) (t, x, y) in original left pixels."""

    def __init__(self, session: OnlineSession, rect: Rectification, stage: DisparityStage):
        self.session, self.rect, self.stage = session, rect, stage
        stage.reset(len(session.queries))

    def step(self, left: np.ndarray, right: np.ndarray) -> StereoStep:
        """One stereo pair (H, W, 3) uint8 RGB each, original views -> `StereoStep`."""
        if left.shape != right.shape:
            raise InputError(f"left and right frames differ in size: {left.shape[1]}x{left.shape[0]} vs "
                             f"{right.shape[1]}x{right.shape[0]}")
        xy, vis = self.session.step(left)
        t0 = time.perf_counter()
        lr, rr = self.rect.rectify(left, right)
        xy_rect = self.rect.left_to_rectified(xy)
        offset = self.stage(lr, rr, xy_rect.astype(np.float32), vis)
        ok = np.isfinite(offset) & vis
        disparity = np.where(ok, self.rect.disparity(xy_rect[:, 0], xy_rect[:, 0] - offset), np.nan)
        ok &= disparity > 0
        disparity = np.where(ok, disparity, np.nan)
        right_rect = np.stack([xy_rect[:, 0] - offset, xy_rect[:, 1]], 1)
        xy_right = np.where(ok[:, None], self.rect.rectified_to_right(np.where(ok[:, None], right_rect, np.nan)),
                            np.nan)
        h, w = right.shape[:2]
        vis_right = ok & (xy_right[:, 0] >= 0) & (xy_right[:, 0] <= w - 1) & (xy_right[:, 1] >= 0) & \
            (xy_right[:, 1] <= h - 1)
        pts = self.rect.triangulate(xy_rect, disparity)
        self.stereo_ms = (time.perf_counter() - t0) * 1000.0
        return StereoStep(xy, vis, xy_right.astype(np.float32), vis_right, disparity.astype(np.float32),
                          pts.astype(np.float32))


class StereoTracker:
    """A 2-D `Tracker` plus a disparity stage and a rectification: 3-D tracks in mm."""

    def __init__(self, tracker: Tracker, rect: Rectification, disparity: str | DisparityStage = "s3",
                 device: str = "cpu"):
        self.tracker, self.rect = tracker, rect
        self.stage = make_disparity(disparity, tracker, device) if isinstance(disparity, str) else disparity

    def online(self, queries: np.ndarray) -> StereoSession:
        return StereoSession(self.tracker.online(queries), self.rect, self.stage)

    def track(self, pairs: Iterable[tuple[np.ndarray, np.ndarray]], queries: np.ndarray,
              total: int | None = None, progress: bool = False) -> StereoResult:
        """Track queries (N, 3) through stereo pairs (left, right) -> `StereoResult`."""
        from tqdm import tqdm

        session = self.online(queries)
        steps, latency, stereo = [], [], []
        for left, right in tqdm(pairs, total=total, disable=not progress, desc="track[stereo]", unit="frame",
                                leave=False):
            t0 = time.perf_counter()
            steps.append(session.step(left, right))
            latency.append((time.perf_counter() - t0) * 1000.0)
            stereo.append(session.stereo_ms)
        if not steps:
            raise InputError("the stereo video has no frames")
        stack = lambda k: np.stack([getattr(s, k) for s in steps])
        return StereoResult(stack("xy").astype(np.float32), stack("visible"), stack("xy_right"),
                            stack("visible_right"), stack("disparity"), stack("points_3d"),
                            np.asarray(latency), np.asarray(stereo))


def stereo_pairs(left_video, right_video) -> tuple[Iterable[tuple[np.ndarray, np.ndarray]], int | None]:
    """Two videos (anything `iter_frames` takes) -> (pairs, length or None); `InputError`
    if their lengths or sizes differ."""
    lf, ln = iter_frames(left_video)
    rf, rn = iter_frames(right_video)
    if ln is not None and rn is not None and ln != rn:
        raise InputError(f"the left and right videos differ in length ({ln} and {rn} frames)")

    def pairs():
        for a, b in zip(lf, rf):
            yield a, b

    return pairs(), ln


@dataclass
class StereoSource:
    """A stereo recording: each `pairs()` call streams (left, right) original frames (H, W, 3) uint8 from the start;
    width, height of one view; length (frames, or None); fps; rect its rectification."""

    path: str
    width: int
    height: int
    length: int | None
    fps: float
    rect: Rectification
    _pairs: object

    def pairs(self) -> Iterable[tuple[np.ndarray, np.ndarray]]:
        return self._pairs()


def open_stereo(path) -> StereoSource:
    """A STIR sequence folder (left/seqNN beside right/seqNN and calib.json) or a SurgT case
    folder (video.mp4 with both views, calibration.yaml) -> `StereoSource`; `InputError`
    in one line for anything else, e.g. a sequence without a right view."""
    from pathlib import Path

    from s3tracker.data.video import open_video

    p = Path(path)
    if p.is_dir() and (p / "calibration.yaml").is_file():
        from s3tracker.data.stereo import surgt_calibration
        from s3tracker.data.surgt import read_surgt

        case = read_surgt(p)
        cal = surgt_calibration(case.calibration, str(p / "calibration.yaml"))
        w, h = case.view_width, case.view_height
        return StereoSource(str(p), w, h, case.num_frames, float(case.fps),
                            cal.rectification(w, h), lambda: case.stereo_frames(rectify=False))
    if p.is_dir() and (p / "frames").is_dir():
        from s3tracker.data.stereo import stir_calibration
        from s3tracker.data.stir import read_stir_clip

        clip = read_stir_clip(p)
        if clip.right_video is None:
            raise InputError(f"--stereo: {p} has no right view (expected {clip.right_seq_dir or 'right/' + p.name}"
                             "/frames/*.mp4 beside the left sequence)")
        if clip.calib is None:
            raise InputError(f"--stereo: no calib.json for {p} (expected {p.parent.parent / 'calib.json'})")
        left, right = open_video(clip.video), open_video(clip.right_video)
        if (left.width, left.height) != (right.width, right.height):
            raise InputError(f"--stereo: the right view is {right.width}x{right.height}, the left "
                             f"{left.width}x{left.height}")
        rect = stir_calibration(clip.calib, str(p.parent.parent / "calib.json")).rectification(left.width, left.height)
        n = stereo_pairs(left, right)[1]
        return StereoSource(str(p), left.width, left.height, n, left.fps, rect,
                            lambda: stereo_pairs(open_video(clip.video), open_video(clip.right_video))[0])
    raise InputError(f"--stereo needs a STIR sequence folder (left/seqNN with right/seqNN and calib.json) or a "
                     f"SurgT case folder (video.mp4 and calibration.yaml): {p}")
