"""Classical peer trackers behind the `Tracker` interface: a zero-motion control, pyramidal
Lucas-Kanade and DIS dense optical flow. All three stream: a session keeps only what the
previous frame left (its grayscale image), never the video.

Shared conventions (see `base.py`): positions are (x, y) float32 pixels of the video's own
resolution; a point joins at its query frame t_k and is chained frame to frame from there.

Visibility of LK and DIS is a forward-backward (FB) check: track prev -> cur, then the
result cur -> prev; the point is visible when the return lands within `fb_threshold` px of
its start and the new position is inside the frame. The default threshold scales with the
frame width: `fb_threshold = fb_px_per_640 * width / 640` (1 px at 640, 2 px at 1280).

What an invisible point reports: it keeps being chained from its current position. Its
new position is accepted whenever the step is still roughly consistent (FB error at most
`reject_factor * fb_threshold`, default 3x, and for LK a successful solve); otherwise the
point holds its previous position (zero-motion prior) until a consistent step moves it
again. So during an occlusion a point usually stays where it was last seen, and it resumes
(and becomes visible again) once the tissue reappears around it.

Known limit of DIS: a uniform occluder has zero flow both ways, so the FB check passes on
it; LK's texture test (`min_eig_threshold`) catches that case.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import cv2

from s3tracker.errors import InputError
from s3tracker.tracking.base import OnlineSession, Tracker, inside


def to_gray(frame: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB (or (H, W) gray) -> (H, W) uint8 gray, C-contiguous."""
    frame = np.asarray(frame)
    if frame.ndim == 2:
        gray = frame
    elif frame.ndim == 3 and frame.shape[2] == 3:
        gray = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
    else:
        raise InputError(f"a frame must be (H, W, 3) RGB, got shape {frame.shape}")
    if gray.dtype != np.uint8:
        gray = np.clip(gray, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(gray)


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise InputError(f"tracker option {name} must be a positive number, got {value}")
    return value


class _FlowSession(OnlineSession):
    """Common state of the LK and DIS sessions: the previous frame's size and the FB
    threshold (resolved from the first frame's width when not given)."""

    def __init__(self, queries: np.ndarray, fb_threshold: float | None, fb_px_per_640: float,
                 reject_factor: float):
        super().__init__(queries)
        self._fb_px_per_640 = fb_px_per_640
        self.reject_factor = reject_factor
        self.fb_threshold: float | None = fb_threshold   # px; resolved on the first frame
        self.size: tuple[int, int] | None = None          # (width, height)

    def _gray(self, frame: np.ndarray) -> np.ndarray:
        gray = to_gray(frame)
        h, w = gray.shape
        if self.size is None:
            self.size = (w, h)
            if self.fb_threshold is None:
                self.fb_threshold = self._fb_px_per_640 * w / 640.0
        elif self.size != (w, h):
            raise InputError(f"frame {self.t} is {w}x{h}, earlier frames are {self.size[0]}x{self.size[1]}")
        return gray

    def _update(self, idx: np.ndarray, new_xy: np.ndarray, fb_err: np.ndarray, ok: np.ndarray) -> None:
        """Apply one step to the points `idx` (M,): new_xy (M, 2) px forward estimates,
        fb_err (M,) px forward-backward error, ok (M,) bool solver success."""
        finite = np.isfinite(new_xy).all(axis=1) & np.isfinite(fb_err)
        ok = ok & finite
        accept = ok & (fb_err <= self.reject_factor * self.fb_threshold)
        xy = self.xy[idx]
        xy[accept] = new_xy[accept]
        self.xy[idx] = xy
        w, h = self.size
        self.visible[idx] = ok & (fb_err <= self.fb_threshold) & inside(new_xy, w, h)


@dataclass(frozen=True)
class LKSettings:
    """The settings of one pyramidal Lucas-Kanade solve (`cv2.calcOpticalFlowPyrLK`), shared by
    `LKTracker` and the s3 tracker's optional refinement: win_size (px, square window side),
    max_level (pyramid levels above the frame, 0 = the frame only), the stopping criteria
    max_iter (iterations per level) and eps (px of update), min_eig_threshold (a window whose
    gradient matrix has a smaller minimum eigenvalue fails: no texture)."""

    win_size: int = 21
    max_level: int = 4
    max_iter: int = 30
    eps: float = 0.01
    min_eig_threshold: float = 1e-4

    def __post_init__(self):
        if int(self.win_size) < 3:
            raise InputError(f"tracker option win_size must be at least 3, got {self.win_size}")
        if int(self.max_level) < 0 or int(self.max_iter) < 1:
            raise InputError("tracker options max_level >= 0 and max_iter >= 1 are required")
        _check_positive("eps", self.eps)

    def cv_kwargs(self) -> dict:
        """Keyword arguments for `cv2.calcOpticalFlowPyrLK`."""
        win = int(self.win_size)
        return dict(winSize=(win, win), maxLevel=int(self.max_level),
                    criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(self.max_iter), float(self.eps)),
                    minEigThreshold=float(self.min_eig_threshold))


# --------------------------------------------------------------------------- zero


class ZeroSession(OnlineSession):
    """Every point stays at its query position, visible from its query frame on."""

    def _advance(self, frame: np.ndarray) -> None:
        pass


class ZeroTracker(Tracker):
    """The zero-motion control: predicts no motion at all."""

    name = "zero"

    def online(self, queries: np.ndarray) -> OnlineSession:
        return ZeroSession(queries)


# --------------------------------------------------------------------------- Lucas-Kanade


class LKSession(_FlowSession):
    """Pyramidal LK chained frame to frame, all started points in one call per direction.
    Keeps the previous grayscale frame only. (OpenCV's Python binding does not accept
    prebuilt pyramids, so each call builds its own.)"""

    def __init__(self, queries: np.ndarray, tracker: "LKTracker"):
        super().__init__(queries, tracker.fb_threshold, tracker.fb_px_per_640, tracker.reject_factor)
        self.cfg = tracker
        self._prev: np.ndarray | None = None

    def _observe(self, frame: np.ndarray) -> None:
        self._prev = self._gray(frame)

    def _advance(self, frame: np.ndarray) -> None:
        cur = self._gray(frame)
        idx = np.flatnonzero(self.started)
        p0 = np.clip(self.xy[idx], -1e6, 1e6).reshape(-1, 1, 2).astype(np.float32)
        kw = self.cfg.lk.cv_kwargs()
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._prev, cur, p0, None, **kw)
        p0r, st0, _ = cv2.calcOpticalFlowPyrLK(cur, self._prev, p1, None, **kw)
        p1 = p1.reshape(-1, 2)
        fb = np.linalg.norm(p0r.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        ok = (st1.reshape(-1) == 1) & (st0.reshape(-1) == 1)
        self._update(idx, p1, fb, ok)
        self._prev = cur


class LKTracker(Tracker):
    """OpenCV pyramidal Lucas-Kanade with a forward-backward visibility check.

    Defaults, tuned for 1280x1024 endoscopic video:
      win_size 21 px: large enough for the weak texture of tissue, small enough to stay
        local under deformation;
      max_level 4: the coarsest level is 1/16 scale (80x64 at 1280x1024), so per-frame
        motions up to ~100 px are reached;
      criteria: at most 30 iterations or an update below 0.01 px per level;
      min_eig_threshold 1e-4 (OpenCV's default): a window with no texture (a uniform
        occluder, a blown-out highlight) fails the solve and is marked invisible;
      fb_threshold None -> fb_px_per_640 * width / 640 px (1 px at 640 width, 2 px at
        1280): sub-pixel LK returns within ~0.1 px on good texture, so a few px of FB
        error means the window saw something that is not the same tissue;
      reject_factor 3: steps with FB error above 3x the threshold are not applied.
    """

    name = "lk"

    def __init__(self, win_size: int = 21, max_level: int = 4, max_iter: int = 30, eps: float = 0.01,
                 min_eig_threshold: float = 1e-4, fb_threshold: float | None = None,
                 fb_px_per_640: float = 1.0, reject_factor: float = 3.0):
        self.lk = LKSettings(win_size, max_level, max_iter, eps, min_eig_threshold)
        self.fb_threshold = None if fb_threshold is None else _check_positive("fb_threshold", fb_threshold)
        self.fb_px_per_640 = _check_positive("fb_px_per_640", fb_px_per_640)
        self.reject_factor = _check_positive("reject_factor", reject_factor)

    def online(self, queries: np.ndarray) -> OnlineSession:
        return LKSession(queries, self)


# --------------------------------------------------------------------------- DIS


DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def sample_flow(flow: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear sample of a flow field (H, W, 2) float32 at points (M, 2) px -> (M, 2);
    points outside the frame take the flow of the nearest border pixel."""
    if len(xy) == 0:
        return np.zeros((0, 2), np.float32)
    map_x = np.ascontiguousarray(xy[:, 0].reshape(-1, 1), dtype=np.float32)
    map_y = np.ascontiguousarray(xy[:, 1].reshape(-1, 1), dtype=np.float32)
    out = cv2.remap(flow, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 2)


class DISSession(_FlowSession):
    """DIS flow chained frame to frame: forward flow prev -> cur moves the points, backward
    flow cur -> prev checks them. Keeps the previous grayscale frame only."""

    def __init__(self, queries: np.ndarray, tracker: "DISTracker"):
        super().__init__(queries, tracker.fb_threshold, tracker.fb_px_per_640, tracker.reject_factor)
        self.cfg = tracker
        self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[tracker.preset])
        self._prev: np.ndarray | None = None

    def _observe(self, frame: np.ndarray) -> None:
        self._prev = self._gray(frame)

    def _advance(self, frame: np.ndarray) -> None:
        cur = self._gray(frame)
        fwd = self._dis.calc(self._prev, cur, None)
        bwd = self._dis.calc(cur, self._prev, None)
        idx = np.flatnonzero(self.started)
        p0 = self.xy[idx].astype(np.float32)
        p1 = p0 + sample_flow(fwd, np.clip(p0, -1e6, 1e6))
        p0r = p1 + sample_flow(bwd, np.clip(p1, -1e6, 1e6))
        fb = np.linalg.norm(p0r - p0, axis=1)
        self._update(idx, p1, fb, np.ones(len(idx), bool))
        self._prev = cur


class DISTracker(Tracker):
    """OpenCV DIS dense optical flow (Kroeger et al. 2016), points advected frame to frame.

    Defaults: preset "medium" (patch 8 px, stride 3 px, variational refinement at every
    scale): clearly more accurate than "fast" on weakly textured tissue, and at 1280x1024
    still fast enough for a streaming baseline (two flows per frame; its timings are the
    `dis` rows of `benchmarks/latency.py`); "fast" and "ultrafast" are available.
    fb_threshold None -> fb_px_per_640 * width / 640 px, 1 px per 640 as for LK (2 px at
    1280): on the real clips in ../shared/data DIS's FB errors on tissue have the same
    median (~0.05-0.2 px) as LK's, and its smoothed flow already makes the check more
    lenient at occluder edges, so no looser threshold is warranted. reject_factor 3 as
    for LK. A point outside the frame moves with the flow of the nearest border pixel
    (so it can come back in) and is reported invisible.
    """

    name = "dis"

    def __init__(self, preset: str = "medium", fb_threshold: float | None = None,
                 fb_px_per_640: float = 1.0, reject_factor: float = 3.0):
        if preset not in DIS_PRESETS:
            raise InputError(f"unknown DIS preset '{preset}' (choose from: {', '.join(DIS_PRESETS)})")
        self.preset = preset
        self.fb_threshold = None if fb_threshold is None else _check_positive("fb_threshold", fb_threshold)
        self.fb_px_per_640 = _check_positive("fb_px_per_640", fb_px_per_640)
        self.reject_factor = _check_positive("reject_factor", reject_factor)

    def online(self, queries: np.ndarray) -> OnlineSession:
        return DISSession(queries, self)
