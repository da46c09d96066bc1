"""Round-trip benchmark on the real clips: exact ground truth by construction.

    .venv/bin/python benchmarks/roundtrip.py                          # every registered tracker
    .venv/bin/python benchmarks/roundtrip.py --trackers zero lk --max-frames 30

Construction, per clip (frames (T, H, W, 3) uint8 RGB, x/y pixels with pixel centres at
integer coordinates, as cv2.remap and the trackers use):

1. Clips from `--data` (../shared/data/): endonerf_pulling.mp4 and endonerf_cutting.mp4
   with their da Vinci status bar cropped (rows 0:496 as ../shared/data/README.md says: the
   bar's bottom 12 rows and a 4-row margin; 640x496),
   laparoscopy_abdomen.mp4 (960x540), and the left half of surgt_sample/video.mp4
   (1280x1024).
2. Round trip. Forward frame indices f = 0, k, 2k, ..., (<= T-1), with the smallest step k
   that makes the sequence at most `--max-frames` long (0: k = 1); the sequence plays
   f forward then backward without repeating the turn: f_0 .. f_m, f_{m-1} .. f_0, so
   S = 2m + 1 frames and its last frame shows the same clip frame as its first.
3. Known warp. Sequence frame s (0 <= s < S) is additionally warped with a strength
   a_s = s / (S - 1) (0 at the first frame, 1 at the last). The warp is defined by its
   backward map B_s, a function of output pixel p (2,) -> source pixel:
       B_s(p) = c + R(-a θ) (p - c - a t) / (1 + a σ) - a A u (sin(2π y/H + φ_x), sin(2π x/W + φ_y))
   with c = ((W-1)/2, (H-1)/2), u = W / 640 (everything in px scales with width),
   t = 18 u px in a random direction, θ = ±2.5 degrees, σ = ±0.05 (scale about the centre),
   A = 6 u px (a one-period sinusoidal deformation with random phases); the signs, direction
   and phases are drawn from `--seed` and the clip's name. The rendered frame is
   out_s(p) = in_{f(s)}(B_s(p)) (cv2.remap, bilinear, black outside the source). So the
   content at source pixel q appears at W_s(q) = B_s^{-1}(q), which is found per point
   by Newton's method on B_s(p) = q with B's analytic Jacobian (B is within a few percent
   of a rigid map, so 8 iterations reach ~1e-10 px). At 640 px width the final warp
   moves the query points by ~20 px on average, at most ~40 px.
4. Queries (N, 3) (t=0, x, y): a grid over frame 0, keeping the points whose
   (2r+1) x (2r+1) grey patch (r = max(3, 8u)) has a mean in (20, 235) and at most 20% of
   its pixels <= 20 (tissue, not a black border, anonymisation box or blown-out glare) and whose warped position W_s(q) stays at
   least max(4, 16u) px inside the frame for every s; at most `--points` (64), evenly
   spread over the survivors.
5. Ground truth: since sequence frame S-1 is clip frame 0 warped by W_{S-1}, every query
   q must end at gt_end = W_{S-1}(q) (N, 2) on the last frame, visible (inside the frame by
   the filter of step 4).

Scores (per tracker, per clip and pooled over clips): d = |pred_end - gt_end| * 640 / W,
the end-point error in px at 640 px width; delta at tau in {2, 4, 8, 16, 32} px (640-scale)
= share of pooled points with d <= tau, delta_avg = their mean; EPE = mean over clips of
each clip's mean d (640-scale px; as `stir_summary` pools); "hidden at end" = share of
points whose gt_end is inside the frame that the tracker calls not visible at the last
frame (they are all visible by construction); ms/frame = median of the per-frame step times
pooled over clips, the first 2 frames of each clip left out. The zero tracker is the
control: its d is the warp's displacement.

Visibility over the whole round trip, from the tracker's visible (S, N) and the ground
truth at every sequence frame, gt (S, N, 2) with gt[s] = W_s(q) = `Warp.forward(q, a_s)`
(`gt_tracks`; gt[0] = q, gt[S-1] = gt_end). "Inside" is `s3tracker.tracking.inside`, the
same test as "hidden at end": 0 <= x <= W-1 and 0 <= y <= H-1, no margin (the queries keep
a max(4, 16u) px margin at every s, step 4, so every point is inside at every frame here).
- "hidden all" (`hidden_all`) = (number of (s, n) with s >= 1, gt[s, n] inside the frame
  and visible[s, n] False) / (number of (s, n) with s >= 1 and gt[s, n] inside): the share
  of point-frames after the query frame that the tracker calls hidden while the point is
  inside the frame. Only the last frame is known to show every point; between the ends a
  frame shows the clip's real frame, whose instruments cover points and whose camera takes
  them out of the endoscope's circle, so this counts right calls too (which points are in
  view there is judged by eye: `visibility_audit.py --split roundtrip`). Per clip, and
  pooled by summing both counts over clips (so a clip weighs by its point-frames, (S-1) N).
- "palindrome" (`palindrome_disagreement`) = share of the (n, s) pairs, 1 <= s < (S-1)/2
  (each mirrored pair once; the query frame s = 0 and the turn frame s = (S-1)/2 left out),
  with visible[s, n] != visible[S-1-s, n]. Frames s and S-1-s show the same clip frame
  (f(s) = f(S-1-s)) under different warp strengths (a_s != a_{S-1-s}, so the positions
  differ), so a visibility decision driven by the content should agree: (S-3)/2 * N pairs
  per clip, pooled by summing the counts; "–" (NaN) where there are none (S = 3).
JSON keys per tracker and per clip: "hidden_at_end", "hidden_all" and
"hidden_all_counts" [hidden, inside], "palindrome_disagreement" and "palindrome_counts"
[disagreeing, pairs].

Outputs: Markdown tables on stdout (pooled; per clip δavg / EPE; per clip hidden at end /
hidden all / palindrome; also `--out`/table.md), `--out`/roundtrip.json
(config, per-clip ground-truth statistics, per tracker per clip and pooled metrics), and
accuracy against threshold drawn to `--plot` (docs/roundtrip_accuracy.png).
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import platform
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from s3tracker.errors import InputError
from s3tracker.eval.metrics import latency_summary, stir_summary
from s3tracker.tracking import TRACKERS, LazyFactory, inside, make_tracker, parse_options, tracker_names

THRESHOLDS: tuple[int, ...] = (2, 4, 8, 16, 32)
REFERENCE_WIDTH = 640
LATENCY_WARMUP = 2                       # frames of each clip left out of the ms/frame median
DARK, BRIGHT = 20.0, 235.0               # patch mean grey must lie strictly between these
DARK_SHARE = 0.2                         # and at most this share of its pixels be <= DARK

Crop = Callable[[np.ndarray], np.ndarray]


def _status_bar(frame: np.ndarray) -> np.ndarray:
    return frame[:496]              # the data README's crop: the bar's 12 rows and a 4-row margin


def _left_half(frame: np.ndarray) -> np.ndarray:
    return frame[:, : frame.shape[1] // 2]


# name -> (path under --data, crop applied to each decoded frame)
CLIPS: dict[str, tuple[str, Crop]] = {
    "endonerf_pulling": ("endonerf_pulling.mp4", _status_bar),
    "endonerf_cutting": ("endonerf_cutting.mp4", _status_bar),
    "laparoscopy_abdomen": ("laparoscopy_abdomen.mp4", lambda f: f),
    "surgt_left": ("surgt_sample/video.mp4", _left_half),
}


# ---- the round trip ---------------------------------------------------------------------
def forward_indices(num_frames: int, max_frames: int) -> np.ndarray:
    """Clip frames of the forward half: 0, k, 2k, ... <= T-1, with the smallest k such that
    the round trip (2m+1 frames for m+1 forward frames) has at most `max_frames` frames
    (`max_frames` <= 0: every frame)."""
    if num_frames < 2:
        raise InputError(f"a round trip needs at least 2 frames, the clip has {num_frames}")
    k = 1
    if max_frames > 0:
        if max_frames < 3:
            raise InputError(f"--max-frames {max_frames}: a round trip needs at least 3 frames")
        m = (max_frames + 1) // 2 - 1               # forward steps allowed
        k = (num_frames - 1) // (m + 1) + 1         # the smallest k with (T-1) // k <= m
    return np.arange(0, num_frames, k)


def round_trip_indices(forward: np.ndarray) -> np.ndarray:
    """f_0 .. f_m then f_{m-1} .. f_0: (2m+1,) clip frame indices."""
    return np.concatenate([forward, forward[-2::-1]])


@dataclass(frozen=True)
class Warp:
    """The full-strength (a = 1) warp of one clip, frame size width x height.
    t (2,) px, theta rad, sigma (scale - 1), amp px, phase (2,) rad; see the module docstring."""

    width: int
    height: int
    t: tuple[float, float]
    theta: float
    sigma: float
    amp: float
    phase: tuple[float, float]

    @property
    def centre(self) -> np.ndarray:
        return np.array([(self.width - 1) / 2.0, (self.height - 1) / 2.0])

    def _rotation(self, a: float) -> np.ndarray:
        """R(-a θ) / (1 + a σ), (2, 2)."""
        ang, s = -a * self.theta, 1.0 + a * self.sigma
        return np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]]) / s

    def _waves(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arguments of the sinusoids: (2π y / H + φ_x, 2π x / W + φ_y)."""
        return 2 * math.pi * y / self.height + self.phase[0], 2 * math.pi * x / self.width + self.phase[1]

    def backward(self, p: np.ndarray, a: float, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """B_a at points p (..., 2) -> (source points (..., 2), Jacobians (..., 2, 2) or None)."""
        p = np.asarray(p, dtype=np.float64)
        rot = self._rotation(a)
        src = self.centre + (p - self.centre - a * np.asarray(self.t)) @ rot.T
        arg_x, arg_y = self._waves(p[..., 0], p[..., 1])
        src[..., 0] -= a * self.amp * np.sin(arg_x)
        src[..., 1] -= a * self.amp * np.sin(arg_y)
        if not jacobian:
            return src, None
        jac = np.broadcast_to(rot, p.shape[:-1] + (2, 2)).copy()
        jac[..., 0, 1] -= a * self.amp * 2 * math.pi / self.height * np.cos(arg_x)
        jac[..., 1, 0] -= a * self.amp * 2 * math.pi / self.width * np.cos(arg_y)
        return src, jac

    def forward(self, q: np.ndarray, a: float, iterations: int = 8) -> np.ndarray:
        """W_a(q) = B_a^{-1}(q) for points q (N, 2): where the content at source pixel q
        appears in the warped frame (Newton's method on B_a(p) = q)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
        p = q.copy()
        for _ in range(iterations):
            src, jac = self.backward(p, a)
            p = p - np.linalg.solve(jac, (src - q)[..., None])[..., 0]
        return p

    def maps(self, a: float) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap maps (H, W) float32 x and y: B_a at every output pixel (the same
        formula as `backward`, evaluated by broadcasting a row (1, W) against a column (H, 1))."""
        x = np.arange(self.width, dtype=np.float64)[None, :]
        y = np.arange(self.height, dtype=np.float64)[:, None]
        (r00, r01), (r10, r11) = self._rotation(a)
        dx, dy = x - self.centre[0] - a * self.t[0], y - self.centre[1] - a * self.t[1]
        arg_x, arg_y = self._waves(x, y)
        mx = self.centre[0] + r00 * dx + r01 * dy - a * self.amp * np.sin(arg_x)
        my = self.centre[1] + r10 * dx + r11 * dy - a * self.amp * np.sin(arg_y)
        return mx.astype(np.float32), my.astype(np.float32)

    def render(self, frame: np.ndarray, a: float) -> np.ndarray:
        """out(p) = frame(B_a(p)), bilinear, black outside the source frame."""
        mx, my = self.maps(a)
        return cv2.remap(frame, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def make_warp(width: int, height: int, seed: int, name: str) -> Warp:
    """The clip's warp: magnitudes fixed (scaled by width / 640), signs, direction and
    phases drawn from (seed, crc32(name))."""
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    u = width / REFERENCE_WIDTH
    direction = rng.uniform(0, 2 * math.pi)
    sign = rng.choice([-1.0, 1.0], size=2)
    return Warp(width=width, height=height,
                t=(18.0 * u * math.cos(direction), 18.0 * u * math.sin(direction)),
                theta=float(sign[0]) * math.radians(2.5), sigma=float(sign[1]) * 0.05, amp=6.0 * u,
                phase=tuple(float(v) for v in rng.uniform(0, 2 * math.pi, size=2)))


def strengths(num_steps: int) -> np.ndarray:
    """a_s = s / (S - 1), (S,)."""
    return np.linspace(0.0, 1.0, num_steps)


# ---- queries ---------------------------------------------------------------------------
def patch_means(gray: np.ndarray, xy: np.ndarray, r: int) -> np.ndarray:
    """Mean of the (2r+1)^2 patch of an (H, W) float image around each integer-rounded point
    (N, 2) -> (N,); outside the frame counts as 0."""
    box = cv2.blur(gray.astype(np.float32), (2 * r + 1, 2 * r + 1), borderType=cv2.BORDER_CONSTANT)
    ix = np.clip(np.round(xy[:, 0]).astype(int), 0, gray.shape[1] - 1)
    iy = np.clip(np.round(xy[:, 1]).astype(int), 0, gray.shape[0] - 1)
    return box[iy, ix]


def on_tissue(gray: np.ndarray, xy: np.ndarray, r: int) -> np.ndarray:
    """(N,) bool: the patch's mean grey lies in (DARK, BRIGHT) and at most DARK_SHARE of its
    pixels are dark (<= DARK), so a point on the rim of a black field does not pass."""
    mean = patch_means(gray, xy, r)
    dark = patch_means((gray <= DARK).astype(np.float32), xy, r)
    return (mean > DARK) & (mean < BRIGHT) & (dark <= DARK_SHARE)


def grid_points(width: int, height: int, cols: int = 12) -> np.ndarray:
    """A cols x rows grid (rows by the aspect ratio) over the frame's interior, (K, 2)."""
    rows = max(2, round(cols * height / width))
    xs = (np.arange(cols) + 0.5) * width / cols
    ys = (np.arange(rows) + 0.5) * height / rows
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def select_queries(frame0: np.ndarray, warp: Warp, a: np.ndarray, points: int) -> np.ndarray:
    """Query positions (N, 2) on tissue of frame 0 that stay inside every warped frame."""
    h, w = frame0.shape[:2]
    u = w / REFERENCE_WIDTH
    r, margin = max(3, round(8 * u)), max(4.0, 16 * u)
    cand = grid_points(w, h, cols=14)
    gray = cv2.cvtColor(np.ascontiguousarray(frame0), cv2.COLOR_RGB2GRAY)
    keep = on_tissue(gray, cand, r)
    for a_s in a:
        pos = warp.forward(cand, float(a_s))
        keep &= (pos[:, 0] >= margin) & (pos[:, 0] <= w - 1 - margin)
        keep &= (pos[:, 1] >= margin) & (pos[:, 1] <= h - 1 - margin)
    cand = cand[keep]
    if len(cand) > points:
        cand = cand[np.unique(np.round(np.linspace(0, len(cand) - 1, points)).astype(int))]
    return cand


# ---- a clip ----------------------------------------------------------------------------
class FrameSize:
    """`width` and `height` of `self.frames` (S, H, W, 3), for the benchmarks' clip records."""

    frames: np.ndarray

    @property
    def width(self) -> int:
        return self.frames.shape[2]

    @property
    def height(self) -> int:
        return self.frames.shape[1]


@dataclass
class Clip(FrameSize):
    """One round-trip sequence: frames (S, H, W, 3) uint8, queries (N, 3) (t=0, x, y),
    gt_end (N, 2) px at the last frame, the clip frame index of each step (S,)."""

    name: str
    frames: np.ndarray
    queries: np.ndarray
    gt_end: np.ndarray
    source_index: np.ndarray
    warp: Warp
    info: dict = field(default_factory=dict)


def build_clip(name: str, forward_frames: np.ndarray, forward: np.ndarray | None = None,
               seed: int = 0, points: int = 64) -> Clip:
    """The round trip of the forward frames (m+1, H, W, 3) (clip frames `forward`, default
    0..m), each step warped by its W_s; queries and exact end points."""
    m1, h, w = forward_frames.shape[:3]
    forward = np.arange(m1) if forward is None else np.asarray(forward)
    order = round_trip_indices(np.arange(m1))
    a = strengths(len(order))
    warp = make_warp(w, h, seed, name)
    frames = np.stack([warp.render(forward_frames[i], float(a_s)) for i, a_s in zip(order, a)])
    q = select_queries(forward_frames[0], warp, a, points)
    gt_end = warp.forward(q, 1.0)
    disp = np.linalg.norm(gt_end - q, axis=1) * REFERENCE_WIDTH / w if len(q) else np.zeros(0)
    info = {"size": f"{w}x{h}", "steps": len(order), "forward_frames": [int(v) for v in forward],
            "points": len(q), "gt_displacement_px640": {
                "mean": float(disp.mean()) if disp.size else float("nan"),
                "max": float(disp.max()) if disp.size else float("nan")}}
    queries = np.concatenate([np.zeros((len(q), 1)), q], axis=1)
    return Clip(name, frames, queries, gt_end, forward[order], warp, info)


def read_forward_frames(path: Path, crop: Crop, max_frames: int, span: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Decode only the forward half's frames -> ((m+1, H, W, 3) uint8 cropped, indices).
    `span` < 1: only the clip's frames before round(span (T - 1)) are used (with 0.5, none
    of the frames `visibility_audit.py` judges, so that a setting can be validated on the
    clips without touching the audit's frames)."""
    from s3tracker.data.video import open_video

    video = open_video(path)
    usable = len(video) if span >= 1 else int(round(span * (len(video) - 1)))
    forward = forward_indices(usable, max_frames)
    wanted, kept = set(forward.tolist()), []
    for i, frame in enumerate(video):
        if i in wanted:
            kept.append(np.ascontiguousarray(crop(frame)))
        if i >= forward[-1]:
            break
    if len(kept) != len(forward):              # a file shorter than its packet count
        forward = forward[: len(kept)]
    return np.stack(kept), forward


def load_clips(data: Path, names: Sequence[str], max_frames: int, seed: int, points: int,
               span: float = 1.0) -> list[Clip]:
    clips = []
    for name in tqdm(names, desc="build round trips", unit="clip"):
        rel, crop = CLIPS[name]
        frames, forward = read_forward_frames(data / rel, crop, max_frames, span)
        clips.append(build_clip(name, frames, forward, seed=seed, points=points))
    return clips


# ---- scoring ---------------------------------------------------------------------------
def end_distances(clip: Clip, tracks: np.ndarray) -> np.ndarray:
    """(N,) end-point errors in px at 640 px width."""
    return np.linalg.norm(tracks[-1].astype(np.float64) - clip.gt_end, axis=1) * REFERENCE_WIDTH / clip.width


def hidden_counts(clip: Clip, visible: np.ndarray) -> tuple[int, int]:
    """(points called hidden at the last frame, points whose gt_end is inside the frame)."""
    ins = inside(clip.gt_end, clip.width, clip.height)
    return int(np.sum(~visible[-1].astype(bool) & ins)), int(np.sum(ins))


def gt_tracks(clip: Clip) -> np.ndarray:
    """The ground truth at every sequence frame, (S, N, 2): gt[s] = W_s(q) at a_s = s / (S-1)."""
    q = clip.queries[:, 1:]
    return np.stack([clip.warp.forward(q, float(a_s)).reshape(-1, 2) for a_s in strengths(len(clip.frames))])


def hidden_all_counts(visible: np.ndarray, gt: np.ndarray, width: int, height: int) -> tuple[int, int]:
    """Point-frames after the query frame: (called hidden while inside the frame, inside the
    frame), from visible (S, N) and the ground truth gt (S, N, 2); frame s = 0 is left out
    and "inside" is `inside` (no margin)."""
    visible, gt = np.asarray(visible).astype(bool), np.asarray(gt, dtype=np.float64)
    if visible.shape != gt.shape[:2]:
        raise ValueError(f"visible {visible.shape} and gt {gt.shape} disagree")
    ins = inside(gt[1:].reshape(-1, 2), width, height).reshape(visible[1:].shape)
    return int(np.sum(~visible[1:] & ins)), int(np.sum(ins))


def palindrome_counts(visible: np.ndarray) -> tuple[int, int]:
    """(pairs whose visibility disagrees, pairs) over the mirrored pairs (s, S-1-s) of every
    point, 1 <= s < (S-1)/2, from visible (S, N)."""
    visible = np.asarray(visible).astype(bool)
    s = np.arange(1, (len(visible) + 1) // 2)
    s = s[s < (len(visible) - 1) / 2]
    pairs = visible[s] != visible[len(visible) - 1 - s]
    return int(pairs.sum()), int(pairs.size)


def _share(counts: Sequence[tuple[int, int]]) -> float:
    part, whole = (sum(v) for v in zip(*counts)) if counts else (0, 0)
    return part / whole if whole else float("nan")


def score(distances: list[np.ndarray], hidden: list[tuple[int, int]], latencies: list[np.ndarray],
          hidden_all: Sequence[tuple[int, int]] = (), palindrome: Sequence[tuple[int, int]] = ()) -> dict:
    """Pool one tracker's clips: acc, delta_avg, epe (stir_summary), hidden shares (at the
    end, over every frame), the palindrome disagreement (counts summed over clips), ms/frame."""
    out = stir_summary(distances, thresholds=THRESHOLDS)
    out["hidden_at_end"] = _share(hidden)
    out["hidden_all"] = _share(hidden_all)
    out["hidden_all_counts"] = [sum(v) for v in zip(*hidden_all)] if hidden_all else [0, 0]
    out["palindrome_disagreement"] = _share(palindrome)
    out["palindrome_counts"] = [sum(v) for v in zip(*palindrome)] if palindrome else [0, 0]
    pooled = [lat[LATENCY_WARMUP:] if len(lat) > LATENCY_WARMUP else lat for lat in latencies]
    out["latency_ms"] = latency_summary(np.concatenate(pooled) if pooled else np.zeros(0), warmup=0)
    return out


def build_tracker(name: str, s3_options: dict | None = None, **options):
    """make_tracker(name) with those of `options` (e.g. device, fine_checkpoint; None: the
    tracker's default) that its constructor takes, and for the s3 trackers the `S3Options`
    fields `s3_options` (`s3tracker.tracking.parse_options`) that do something for that
    variant (`idle_options`: e.g. `appearance_lag` is left out for `s3-novis`, said on stderr)."""
    given = {k: v for k, v in options.items() if v is not None}
    factory = TRACKERS.get(name)
    target = factory.resolve() if isinstance(factory, LazyFactory) else factory
    takes = inspect.signature(target).parameters if target is not None else {}
    extra = dict(s3_options) if s3_options and name.startswith("s3") else {}
    if extra:
        from s3tracker.tracking.s3 import idle_options

        idle = idle_options({**getattr(factory, "defaults", {}), **extra})
        for key, why in idle.items():
            if key in extra:
                print(f"{name}: {key} left out ({why})", file=sys.stderr)
                del extra[key]
    return make_tracker(name, **{k: v for k, v in given.items() if k in takes}, **extra)


def evaluate_clips(clips: Sequence[Clip], trackers: Sequence[str], device: str = "cpu",
                   progress: bool = True, fine_checkpoint: str | None = None,
                   s3_options: dict | None = None) -> list[dict]:
    """Run every tracker on every clip -> one result dict per tracker (pooled + per clip);
    `device`, `fine_checkpoint` and `s3_options` go to the trackers that take them
    (`build_tracker`)."""
    results, gts = [], [gt_tracks(clip) for clip in clips]
    bar = tqdm(total=len(clips) * len(trackers), desc="roundtrip", unit="run", disable=not progress)
    for name in trackers:
        tracker = build_tracker(name, s3_options, device=device, fine_checkpoint=fine_checkpoint)
        dists, hidden, lats, hidden_all, palindrome, per_clip = [], [], [], [], [], {}
        for clip, gt in zip(clips, gts):
            bar.set_postfix_str(f"{name} on {clip.name}")
            res = tracker.track(clip.frames, clip.queries, progress=progress)
            d, h = end_distances(clip, res.tracks), hidden_counts(clip, res.visible)
            ha, pal = hidden_all_counts(res.visible, gt, clip.width, clip.height), palindrome_counts(res.visible)
            dists.append(d)
            hidden.append(h)
            lats.append(res.latency_ms)
            hidden_all.append(ha)
            palindrome.append(pal)
            per_clip[clip.name] = {**score([d], [h], [res.latency_ms], [ha], [pal]),
                                   "distances_px640": d.round(3).tolist()}
            bar.update()
        results.append({"tracker": name, **score(dists, hidden, lats, hidden_all, palindrome), "clips": per_clip})
    bar.close()
    return results


# ---- reporting -------------------------------------------------------------------------
def _fmt(v: float, spec: str = "{:.3f}") -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else spec.format(v)


def table(results: list[dict]) -> str:
    head = " | ".join(f"δ{t}" for t in THRESHOLDS)
    rows = [f"| tracker | {head} | δavg | EPE (px) | hidden at end | hidden all | palindrome | ms/frame median |",
            "|---|" + "---|" * (len(THRESHOLDS) + 6)]
    for r in results:
        acc = " | ".join(_fmt(r["acc"][str(t)]) for t in THRESHOLDS)
        rows.append(f"| {r['tracker']} | {acc} | {_fmt(r['delta_avg'])} | {_fmt(r['epe'], '{:.2f}')} "
                    f"| {_fmt(r['hidden_at_end'])} | {_fmt(r['hidden_all'])} | {_fmt(r['palindrome_disagreement'])} "
                    f"| {_fmt(r['latency_ms']['median'], '{:.1f}')} |")
    return "\n".join(rows)


def clip_table(results: list[dict], clips: Sequence[Clip]) -> str:
    rows = ["| tracker | " + " | ".join(f"{c.name} δavg / EPE" for c in clips) + " |",
            "|---|" + "---|" * len(clips)]
    for r in results:
        cells = [f"{_fmt(r['clips'][c.name]['delta_avg'])} / {_fmt(r['clips'][c.name]['epe'], '{:.2f}')}"
                 for c in clips]
        rows.append(f"| {r['tracker']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def clip_visibility_table(results: list[dict], clips: Sequence[Clip]) -> str:
    """Per clip: hidden at end / hidden all / palindrome disagreement (the module docstring)."""
    rows = ["| tracker | " + " | ".join(f"{c.name} end / all / palindrome" for c in clips) + " |",
            "|---|" + "---|" * len(clips)]
    for r in results:
        keys = ("hidden_at_end", "hidden_all", "palindrome_disagreement")
        cells = [" / ".join(_fmt(r["clips"][c.name][k]) for k in keys) for c in clips]
        rows.append(f"| {r['tracker']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def report_text(results: list[dict], clips: Sequence[Clip]) -> str:
    """The Markdown tables: pooled, per clip accuracy, per clip visibility."""
    return (table(results) + "\n\nPer clip (δavg / EPE px at 640 width):\n\n" + clip_table(results, clips)
            + "\n\nPer clip, share called hidden (at the last frame / over every frame after the query"
              " frame, while inside) / palindrome disagreement:\n\n" + clip_visibility_table(results, clips))


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for r in results:
        ax.plot(THRESHOLDS, [r["acc"][str(t)] for t in THRESHOLDS], marker="o",
                label=f"{r['tracker']} (δavg {r['delta_avg']:.3f})")
    ax.set_xscale("log", base=2)
    ax.set_xticks(THRESHOLDS, [str(t) for t in THRESHOLDS])
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("threshold τ (px at 640 px width)")
    ax.set_ylabel("share of end points within τ")
    ax.set_title("Round trip on real clips under a known warp")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def set_threads(threads: int, torch_too: bool = True) -> dict:
    """Limit OpenCV's and (when `torch_too`) torch's CPU threads (0: leave them); returns
    what is in force. torch is imported only for `torch_too` (the classical trackers do
    not need it)."""
    if threads > 0:
        cv2.setNumThreads(threads)
    info = {"cv2_threads": cv2.getNumThreads(), "torch_threads": None}
    if not torch_too:
        return info
    try:
        import torch
    except ImportError:
        return info
    if threads > 0:
        torch.set_num_threads(threads)
    info.update(torch=torch.__version__, torch_threads=torch.get_num_threads())
    return info


def prepare(names: Sequence[str] | None, threads: int, device: str) -> tuple[list[str], dict]:
    """The trackers to run (all registered when `names` is empty), checked, with the CPU
    threads set: (names, the machine's description for the report). `InputError` for an
    unknown name."""
    trackers = list(names or tracker_names())
    unknown = [t for t in trackers if t not in TRACKERS]
    if unknown:
        raise InputError(f"unknown tracker(s) {unknown} (choose from: {', '.join(tracker_names())})")
    lazy = any(isinstance(TRACKERS[t], LazyFactory) for t in trackers)    # the torch trackers
    machine = set_threads(threads, torch_too=lazy or "torch" in sys.modules)
    machine.update(cpu=platform.processor() or platform.machine(), device=device)
    return trackers, machine


def save_report(out: Path, name: str, report: dict, text: str) -> Path:
    """Write report as out/name (JSON) and the Markdown tables text as out/table.md -> out."""
    out.mkdir(parents=True, exist_ok=True)
    (out / name).write_text(json.dumps(report, indent=1, default=float))
    (out / "table.md").write_text(text + "\n")
    return out


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    p.add_argument("--trackers", nargs="+", default=None, help=f"default: all registered ({', '.join(tracker_names())})")
    p.add_argument("--clips", nargs="+", default=list(CLIPS), choices=list(CLIPS))
    p.add_argument("--max-frames", type=int, default=60, help="round trip at most this long (0: every frame)")
    p.add_argument("--points", type=int, default=64, help="at most this many queries per clip")
    p.add_argument("--span", type=float, default=1.0,
                   help="use each clip's frames before round(SPAN (T-1)) only (0.5: none the visibility audit judges)")
    p.add_argument("--seed", type=int, default=0, help="draws the warps' signs, direction and phases")
    p.add_argument("--device", default="cpu", help="passed to trackers that take a device")
    p.add_argument("--fine-checkpoint", help="fine-stage weights for the s3 trackers (default: the packaged ones)")
    p.add_argument("--s3-options", nargs="+", default=[], metavar="KEY=VALUE",
                   help="S3Options fields for the s3 trackers, JSON values (redetect_visible=false chain_step=4)")
    p.add_argument("--threads", type=int, default=1, help="CPU threads for torch and OpenCV (0: their defaults)")
    p.add_argument("--out", default="outputs/roundtrip")
    p.add_argument("--plot", default="docs/roundtrip_accuracy.png")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        missing = [str(Path(args.data) / CLIPS[c][0]) for c in args.clips if not (Path(args.data) / CLIPS[c][0]).is_file()]
        if missing:
            raise InputError(f"clip(s) not found: {', '.join(missing)}")
        trackers, machine = prepare(args.trackers, args.threads, args.device)
        clips = load_clips(Path(args.data), args.clips, args.max_frames, args.seed, args.points, args.span)
        results = evaluate_clips(clips, trackers, device=args.device, fine_checkpoint=args.fine_checkpoint,
                                 s3_options=parse_options(args.s3_options))
    except InputError as exc:
        print(f"roundtrip: error: {exc}", file=sys.stderr)
        return 2
    report = {"config": vars(args), "trackers": trackers, "machine": machine,
              "thresholds_px640": list(THRESHOLDS), "clips": {c.name: c.info for c in clips}, "results": results}
    text = report_text(results, clips)
    out = save_report(Path(args.out), "roundtrip.json", report, text)
    steps = ", ".join(f"{c.name} {c.info['size']} {c.info['steps']} frames {c.info['points']} pts "
                      f"(GT moves {c.info['gt_displacement_px640']['mean']:.1f} px mean)" for c in clips)
    print(f"\nRound trips: {steps}\nThresholds and EPE in px at 640 px width; {machine}\n")
    print(text)
    plot(results, Path(args.plot))
    print(f"\nplot: {args.plot}; results: {out}/roundtrip.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
