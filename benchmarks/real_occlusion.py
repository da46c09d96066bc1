"""Visibility on real tissue, with exact ground truth by construction.

    .venv/bin/python benchmarks/real_occlusion.py                      # every registered tracker
    .venv/bin/python benchmarks/real_occlusion.py --trackers zero lk --frames 40

A real clip's tissue is moved by a known smooth warp, and synthetic instrument shafts are
pasted over it, so both where every query point is and whether it is hidden are known
exactly at every frame. Frames are (T, H, W, 3) uint8 RGB; x/y are pixels with pixel
centres at integer coordinates (as cv2.remap and the trackers use).

Construction (defaults in brackets):

1. Source. `--clip` [endonerf_cutting.mp4] under `--data` [../shared/data/], decoded
   and cropped as benchmarks/roundtrip.py does (EndoNeRF clips: rows 0:496, the da Vinci
   status bar off, 640x496; surgt_sample/video.mp4: its left half). The clip is meant to
   be held out from the training of the model under test (the benchmark cannot check
   that: the recipe in docs/training.md trains the packaged checkpoints on both EndoNeRF
   clips, so for a held-out figure retrain without it, or pick another `--clip`).
   `--static` [on]: every sequence frame shows the clip frame k(s) = `--frame` [0], so the
   tissue's true motion is exactly the warp below. `--no-static`: k(s) = `--frame` + s
   (consecutive clip frames), and the ground truth then ignores the tissue's own motion
   in the clip (qualitative use only; the report says so).
2. Known warp (roundtrip.py's `Warp`, `make_warp(W, H, --seed, clip name)`): frame s of
   T [`--frames` 40] is in_{k(s)} rendered through the backward map B_a with strength
   a_s = s / (T - 1), so the content at source pixel q appears at W_s(q) = B_{a_s}^{-1}(q)
   (Newton's method, ~1e-10 px). At 640 px width the last frame moves points ~20 px on
   average (rotation 2.5 deg, scale 5 %, translation 18 px, a 6 px sinusoidal
   deformation), smoothly growing with s.
3. Instruments (`--instruments` [2], 0-2, drawn from `--seed` and the clip name): each
   is a rigid shaft, a capsule of half-width r = 34-50 px (x W/640) from a trocar point P
   outside the frame (beyond a random side, farther out than r) to its rounded tip at
   P + L(s) d(φ(s)), d(φ) = (cos φ, sin φ). It is drawn only in its window of frames
   [s0, s1] (instrument 1: about 10-52 % of T - 1, instrument 2: about 42-86 %; frame 0 and
   the last ~14 % are always clear). With window progress u = (s - s0 + 1) / (s1 - s0 + 2)
   in (0, 1), it is inserted (L grows from just outside the frame to its full depth over
   u < 0.3, smoothstep), pivots about P through 12-28 deg (φ linear in u), and is
   withdrawn over u > 0.7: it enters, sweeps, and leaves. Coverage alpha (H, W) in [0, 1]
   is the capsule's anti-aliased area at each pixel (a 1 px ramp across its edge).
   Shading: metallic grey (base 0.50-0.72 of white, +-5 % colour tint) x a cylinder term
   0.35 + 0.65 sqrt(1 - (b/r)^2) (b: distance across the axis), a specular stripe along
   the shaft, a dark band before the tip; a soft shadow (darkening by 20-40 %, offset
   beside the shaft) falls on the tissue (`--no-shadow` to leave it out; the tissue
   under a shadow stays visible). Composite: out = tissue * (1 - alpha) + colour * alpha,
   instrument 1 then 2; total coverage = 1 - prod_i (1 - alpha_i). The draw is repeated
   (up to 400 times) until each instrument hides, at its worst frame, 18-28 % of the
   query points and hides at least 10 % of them on >= 5 frames (in short sequences a
   third of its window, at least 2; the closest draw if none qualifies).
4. Photometric nuisance, per frame after compositing (a camera's): brightness flicker,
   gain g_s = 1 + `--flicker` [0.03] x (a sine of period 7 frames + N(0, 1) / 2); then
   sensor noise N(0, `--noise` [2.0] grey levels) per pixel and channel; rounded, clipped.
5. Queries (N, 3) (t=0, x, y): roundtrip's `select_queries` on in_{k(0)}: a 14-column
   grid, points on tissue (not black, not glare) that stay >= 16 px (x W/640) inside
   every warped frame, at most `--points` [64] evenly spread. (Frame 0 of
   endonerf_cutting already shows real instruments, still in the static frame; a few
   queries land on them and, being part of the warped image, move exactly as W_s too.)
6. Ground truth. tracks (T, N, 2) = W_s(q) exactly (float64, px); visible (T, N) = inside
   the frame and total coverage <= 0.5 at the GT position rounded to the nearest pixel.
   Frame 0 has no occluder, so every query is visible at its query frame.

Scores per tracker (frames after the query frame, TAP-Vid 'first' mode, positions
rescaled to 256x256 as `tapvid_metrics` does, thresholds 1, 2, 4, 8, 16 px at 256):
OA = occlusion accuracy; AJ = average Jaccard; δavg = position accuracy over GT-visible
point-frames, mean over thresholds; "vis→hid" = share of GT-visible point-frames called
hidden; "hid→vis" = share of GT-hidden point-frames called visible; "δavg after" = δavg
over the GT-visible point-frames of points after their first occlusion has ended
(re-acquisition); ms/frame = median step time, the first 2 frames left out.

Outputs: the Markdown table on stdout (also `--out`/table.md), `--out`/real_occlusion.json
(config, construction statistics, per-tracker metrics), and `--png`
(docs/real_occlusion_frame.png): the frame with the most hidden points, GT-visible
points green, GT-hidden red, the occluders' outline yellow.
"""

from __future__ import annotations

import argparse
import math
import sys
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from s3tracker.errors import InputError
from s3tracker.eval.metrics import TAPVID_SIZE, TAPVID_THRESHOLDS, evaluation_mask, latency_summary, tapvid_metrics
from s3tracker.tracking import inside, parse_options, tracker_names

import roundtrip as rt     # the sibling script (its folder is on sys.path, as for any script)



REFERENCE_WIDTH = rt.REFERENCE_WIDTH
LATENCY_WARMUP = rt.LATENCY_WARMUP
HIDDEN = 0.5                      # a point is hidden where the total coverage exceeds this
COVER_RANGE = (0.18, 0.28)        # each instrument's worst-frame share of hidden queries
WINDOWS = ((0.10, 0.52), (0.42, 0.86))      # instrument active windows, fractions of T - 1


# ---- instruments -----------------------------------------------------------------------
@dataclass(frozen=True)
class Instrument:
    """One rigid shaft. pivot (2,) px outside the frame; phi0, phi1 rad: the axis direction
    at the start and end of the window (linear in between); depth_out, depth_in px: the
    tip's distance from the pivot when withdrawn (just outside the frame) and inserted;
    radius px; window (s0, s1) frames; shading parameters."""

    pivot: tuple[float, float]
    phi0: float
    phi1: float
    depth_out: float
    depth_in: float
    radius: float
    window: tuple[int, int]
    base: float
    tint: tuple[float, float, float]
    stripe_at: float
    stripe_width: float
    stripe_gain: float
    shadow_offset: float
    shadow_strength: float

    def pose(self, s: int) -> tuple[float, float] | None:
        """(axis angle, tip depth) at frame s, None outside its window."""
        s0, s1 = self.window
        if s < s0 or s > s1:
            return None
        u = (s - s0 + 1) / (s1 - s0 + 2)          # in (0, 1): fully withdrawn just outside the window
        ramp = 0.3

        def smooth(v: float) -> float:
            v = min(max(v, 0.0), 1.0)
            return v * v * (3 - 2 * v)

        e = min(smooth(u / ramp), smooth((1 - u) / ramp))
        return self.phi0 + (self.phi1 - self.phi0) * u, self.depth_out + e * (self.depth_in - self.depth_out)

    def _frame_coords(self, x: np.ndarray, y: np.ndarray, s: int):
        pose = self.pose(s)
        if pose is None:
            return None
        phi, depth = pose
        dx, dy = math.cos(phi), math.sin(phi)
        rx, ry = x - self.pivot[0], y - self.pivot[1]
        return rx * dx + ry * dy, ry * dx - rx * dy, depth       # along (towards the tip), across, tip

    def alpha(self, x: np.ndarray, y: np.ndarray, s: int) -> np.ndarray:
        """Coverage in [0, 1] at pixel positions x, y (broadcast arrays) at frame s: a band of
        half-width r along the axis from the pivot (a = 0) to the tip (a = L), with a round cap
        at the tip, each edge ramped over 1 px."""
        c = self._frame_coords(x, y, s)
        if c is None:
            return np.zeros(np.broadcast(x, y).shape)
        a, b, end = c
        r = self.radius
        body = np.clip(r - np.abs(b) + 0.5, 0, 1) * np.clip(end - a + 0.5, 0, 1) * np.clip(a + 0.5, 0, 1)
        cap = np.clip(r - np.sqrt(np.maximum(a - end, 0) ** 2 + b * b) + 0.5, 0, 1)
        return np.maximum(body, cap)

    def box(self, width: int, height: int, s: int, margin: float) -> tuple[int, int, int, int] | None:
        """(x0, x1, y0, y1): the frame pixels within `margin` px of the pivot-to-tip segment's
        bounding box at frame s (None when inactive or off the frame)."""
        pose = self.pose(s)
        if pose is None:
            return None
        phi, depth = pose
        px, py = self.pivot
        tx, ty = px + depth * math.cos(phi), py + depth * math.sin(phi)
        x0, x1 = max(int(math.floor(min(px, tx) - margin)), 0), min(int(math.ceil(max(px, tx) + margin)) + 1, width)
        y0, y1 = max(int(math.floor(min(py, ty) - margin)), 0), min(int(math.ceil(max(py, ty) + margin)) + 1, height)
        return (x0, x1, y0, y1) if x1 > x0 and y1 > y0 else None

    def layer(self, width: int, height: int, s: int, shadow: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """alpha (H, W), colour (H, W, 3) in [0, 1], shadow (H, W) in [0, 1] at frame s.
        Computed in a box around the shaft (alpha is exactly 0 outside it; the shadow's soft
        tails are cut where below 1e-5 of its strength)."""
        r = self.radius
        alpha, colour, shade = np.zeros((height, width)), np.zeros((height, width, 3)), np.zeros((height, width))
        soft = 0.25 * r
        box = self.box(width, height, s, r + 2.0 + (abs(self.shadow_offset) + 12 * soft if shadow else 0.0))
        if box is None:
            return alpha, colour, shade
        x0, x1, y0, y1 = box
        x = np.arange(x0, x1, dtype=np.float64)[None, :]
        y = np.arange(y0, y1, dtype=np.float64)[:, None]
        a, b, end = self._frame_coords(x, y, s)
        alpha[y0:y1, x0:x1] = self.alpha(x, y, s)
        nb = np.clip(b / r, -1, 1)
        lum = self.base * (0.35 + 0.65 * np.sqrt(np.maximum(1 - nb * nb, 0)))
        band = np.exp(-(((a - end + 1.1 * r) / (0.18 * r + 0.5)) ** 2))       # dark band before the tip
        lum = lum * (1 - 0.6 * band)
        stripe = self.stripe_gain * np.exp(-(((nb - self.stripe_at) / self.stripe_width) ** 2))
        colour[y0:y1, x0:x1] = np.clip(lum[..., None] * np.asarray(self.tint) + stripe[..., None], 0, 1)
        if shadow:
            bs = b - self.shadow_offset
            sig = lambda v: 1.0 / (1.0 + np.exp(-np.clip(v, -50, 50)))
            shade[y0:y1, x0:x1] = (self.shadow_strength * sig((r - np.abs(bs)) / soft)
                                   * sig((end + 0.3 * r - a) / soft) * sig((a + r) / soft))
        return alpha, colour, shade


def _dist_to_rect(p: np.ndarray, width: int, height: int) -> float:
    dx = max(-p[0], 0.0, p[0] - (width - 1))
    dy = max(-p[1], 0.0, p[1] - (height - 1))
    return math.hypot(dx, dy)


def draw_instrument(rng: np.random.Generator, width: int, height: int, num_frames: int, window: tuple[float, float],
                    side: int) -> Instrument:
    """A random shaft entering from `side` (0 left, 1 right, 2 top, 3 bottom)."""
    u = width / REFERENCE_WIDTH
    radius = rng.uniform(34, 50) * u
    out = max(rng.uniform(0.12, 0.35) * min(width, height), radius + 4.0)    # the pivot's distance past the side
    along = rng.uniform(0.15, 0.85)
    pivot = {0: (-out, along * height), 1: (width - 1 + out, along * height),
             2: (along * width, -out), 3: (along * width, height - 1 + out)}[side]
    pivot = np.asarray(pivot, dtype=np.float64)
    target = np.array([rng.uniform(0.3, 0.7) * (width - 1), rng.uniform(0.3, 0.7) * (height - 1)])
    sweep = math.radians(rng.uniform(12, 28)) * rng.choice([-1.0, 1.0])
    phi_mid = math.atan2(*(target - pivot)[::-1])
    depth_in = float(np.linalg.norm(target - pivot)) * rng.uniform(0.8, 1.25)
    depth_out = max(_dist_to_rect(pivot, width, height) - radius - 2.0, 0.0)
    s0 = max(1, int(round(window[0] * (num_frames - 1))))
    s1 = max(s0 + 1, int(round(window[1] * (num_frames - 1))))
    return Instrument(pivot=(float(pivot[0]), float(pivot[1])), phi0=float(phi_mid - sweep / 2),
                      phi1=float(phi_mid + sweep / 2),
                      depth_out=depth_out, depth_in=depth_in, radius=radius, window=(s0, s1),
                      base=rng.uniform(0.50, 0.72), tint=tuple(float(v) for v in 1 + 0.05 * rng.uniform(-1, 1, 3)),
                      stripe_at=rng.uniform(-0.5, 0.5), stripe_width=rng.uniform(0.1, 0.25),
                      stripe_gain=rng.uniform(0.2, 0.45),
                      shadow_offset=float(rng.choice([-1.0, 1.0]) * rng.uniform(0.4, 0.9) * radius),
                      shadow_strength=rng.uniform(0.2, 0.4))


def coverage_at(instruments: Sequence[Instrument], xy: np.ndarray, s: int) -> np.ndarray:
    """Total coverage 1 - prod(1 - alpha_i) at the rounded positions xy (N, 2) at frame s."""
    ix, iy = np.round(xy[:, 0]), np.round(xy[:, 1])
    keep = np.ones(len(xy))
    for inst in instruments:
        keep *= 1 - inst.alpha(ix, iy, s)
    return 1 - keep


def choose_instruments(rng: np.random.Generator, width: int, height: int, tracks: np.ndarray, count: int,
                       tries: int = 400) -> tuple[list[Instrument], list[dict]]:
    """`count` instruments, each redrawn until it hides COVER_RANGE of the query points at
    its worst frame and >= 10 % on >= 5 frames (fewer in short sequences: a third of its
    window, at least 2), or the best draw if none does."""
    num_frames = len(tracks)
    sides = list(rng.permutation(4))
    chosen, stats = [], []
    for i in range(count):
        best, best_gap = None, math.inf
        for attempt in range(tries):
            inst = draw_instrument(rng, width, height, num_frames, WINDOWS[i % len(WINDOWS)], int(sides[i % 4]))
            share = np.array([np.mean(coverage_at([inst], tracks[s], s) > HIDDEN) for s in range(num_frames)])
            peak, frames10 = float(share.max()), int(np.sum(share >= 0.10))
            stretch = min(5, max(2, (inst.window[1] - inst.window[0]) // 3))
            gap = max(COVER_RANGE[0] - peak, peak - COVER_RANGE[1], 0.0) + (0.05 if frames10 < stretch else 0.0)
            if gap < best_gap:
                best, best_gap, best_stat = inst, gap, {"peak_hidden_share": peak, "frames_hiding_10pct": frames10,
                                                        "window": list(inst.window), "draws": attempt + 1,
                                                        "radius_px": inst.radius}
            if gap == 0.0:
                break
        chosen.append(best)
        stats.append(best_stat)
    return chosen, stats


# ---- the sequence ----------------------------------------------------------------------
@dataclass
class OcclusionSequence(rt.FrameSize):
    """frames (T, H, W, 3) uint8; queries (N, 3) (t=0, x, y); gt_tracks (T, N, 2) float64 px;
    gt_visible (T, N) bool; coverage (T, N) total occluder coverage at the rounded GT;
    source_index (T,) clip frames shown; gains (T,) flicker gains."""

    name: str
    frames: np.ndarray
    queries: np.ndarray
    gt_tracks: np.ndarray
    gt_visible: np.ndarray
    coverage: np.ndarray
    source_index: np.ndarray
    warp: object
    instruments: list
    gains: np.ndarray
    static: bool
    info: dict = field(default_factory=dict)


def render_frame(source: np.ndarray, warp, a: float, instruments: Sequence[Instrument], s: int,
                 gain: float, noise: float, rng: np.random.Generator | None, shadow: bool = True) -> np.ndarray:
    """One sequence frame: source (H, W, 3) uint8 warped with strength a, instruments
    composited at frame s, then gain and sensor noise (std `noise` grey levels)."""
    h, w = source.shape[:2]
    img = warp.render(source, a).astype(np.float64)
    for inst in instruments:
        if inst.pose(s) is None:
            continue
        alpha, colour, shade = inst.layer(w, h, s, shadow)
        if shadow:
            img *= (1 - shade)[..., None]
        img = img * (1 - alpha[..., None]) + 255.0 * colour * alpha[..., None]
    img *= gain
    if noise > 0 and rng is not None:
        img += rng.normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def build_sequence(source: np.ndarray, name: str, num_frames: int = 40, seed: int = 0, points: int = 64,
                   instruments: int = 2, flicker: float = 0.03, noise: float = 2.0, shadow: bool = True,
                   source_index: Sequence[int] | None = None) -> OcclusionSequence:
    """The benchmark sequence. `source`: (H, W, 3) one frame (static: every frame shows it)
    or (T, H, W, 3) the clip frames k(s) (then the GT ignores their own motion);
    `source_index`: the clip frame numbers shown (for the report)."""
    source = np.asarray(source)
    static = source.ndim == 3
    if num_frames < 3:
        raise InputError(f"--frames {num_frames}: need at least 3 frames")
    if not static and len(source) < num_frames:
        raise InputError(f"{len(source)} source frames for a {num_frames}-frame sequence")
    if not 0 <= instruments <= len(WINDOWS):
        raise InputError(f"--instruments {instruments}: choose 0 to {len(WINDOWS)}")
    first = source if static else source[0]
    h, w = first.shape[:2]
    warp = rt.make_warp(w, h, seed, name)
    a = rt.strengths(num_frames)
    q = rt.select_queries(first, warp, a, points)
    if len(q) == 0:
        raise InputError(f"{name}: no query point on tissue survives the warp")
    tracks = np.stack([warp.forward(q, float(a_s)) for a_s in a])                  # (T, N, 2)
    rng = np.random.default_rng([seed, zlib.crc32(name.encode()), 1])
    insts, inst_stats = choose_instruments(rng, w, h, tracks, instruments)
    coverage = np.stack([coverage_at(insts, tracks[s], s) for s in range(num_frames)])
    visible = np.stack([inside(tracks[s], w, h) for s in range(num_frames)]) & (coverage <= HIDDEN)
    phase = rng.uniform(0, 2 * math.pi)
    gains = 1 + flicker * (np.sin(2 * math.pi * np.arange(num_frames) / 7 + phase)
                           + 0.5 * rng.standard_normal(num_frames))
    noise_rng = np.random.default_rng([seed, zlib.crc32(name.encode()), 2])
    frames = np.stack([render_frame(first if static else source[s], warp, float(a[s]), insts, s, float(gains[s]),
                                    noise, noise_rng, shadow) for s in range(num_frames)])
    idx = np.asarray(source_index if source_index is not None else
                     (np.zeros(num_frames, int) if static else np.arange(num_frames)))
    if static and len(idx) == 1:
        idx = np.repeat(idx, num_frames)
    disp = np.linalg.norm(tracks[-1] - q, axis=1) * REFERENCE_WIDTH / w
    hidden_share = 1 - visible.mean(axis=1)
    info = {"size": f"{w}x{h}", "frames": num_frames, "points": len(q), "static": static,
            "source_frames": sorted(set(int(v) for v in idx)),
            "gt_displacement_px640": {"mean": float(disp.mean()), "max": float(disp.max())},
            "hidden_point_frames": float(1 - visible[1:].mean()),
            "hidden_share_per_frame": [round(float(v), 4) for v in hidden_share],
            "points_ever_hidden": float(np.mean(~visible.all(axis=0))),
            "instruments": inst_stats, "flicker_gain_range": [float(gains.min()), float(gains.max())],
            "noise_std": noise, "shadow": shadow,
            "exact_gt": static}
    queries = np.concatenate([np.zeros((len(q), 1)), q], axis=1)
    return OcclusionSequence(name, frames, queries, tracks, visible, coverage, idx, warp, insts, gains, static, info)


# ---- loading ---------------------------------------------------------------------------
def _crop_for(rel: str):
    for path, crop in rt.CLIPS.values():
        if Path(path) == Path(rel):
            return crop
    return lambda f: f


def clip_name(rel: str) -> str:
    for name, (path, _) in rt.CLIPS.items():
        if Path(path) == Path(rel):
            return name
    return Path(rel).stem


def read_source(path: Path, crop, first: int, count: int) -> np.ndarray:
    """Decode clip frames first .. first + count - 1, cropped -> (count, H, W, 3) uint8."""
    from s3tracker.data.video import open_video

    kept = []
    for i, frame in enumerate(open_video(path)):
        if i >= first:
            kept.append(np.ascontiguousarray(crop(frame)))
        if len(kept) == count:
            break
    if len(kept) < count:
        raise InputError(f"{path}: needs frames {first}..{first + count - 1}, has {first + len(kept)}")
    return np.stack(kept)


def load_sequence(data: Path, rel: str, num_frames: int, static: bool, frame: int, **options) -> OcclusionSequence:
    path = data / rel
    if not path.is_file():
        raise InputError(f"clip not found: {path}")
    src = read_source(path, _crop_for(rel), frame, 1 if static else num_frames)
    index = np.full(num_frames, frame) if static else frame + np.arange(num_frames)
    return build_sequence(src[0] if static else src, clip_name(rel), num_frames, source_index=index, **options)


# ---- scoring ---------------------------------------------------------------------------
def after_occlusion_mask(gt_visible: np.ndarray) -> np.ndarray:
    """(T, N) True at GT-visible frames after the point's first occluded stretch ended."""
    hidden = ~gt_visible
    seen_hidden = np.cumsum(hidden, axis=0) > 0
    return seen_hidden & gt_visible


def score(seq: OcclusionSequence, tracks: np.ndarray, visible: np.ndarray, latency_ms: np.ndarray) -> dict:
    """Metrics of one tracker's output (tracks (T, N, 2), visible (T, N), latency (T,))."""
    m = tapvid_metrics(seq.queries, seq.gt_tracks, seq.gt_visible, tracks, visible, seq.width, seq.height, "first")
    mask = evaluation_mask(seq.queries, len(seq.frames), "first")
    gt, pv = seq.gt_visible, np.asarray(visible, bool)
    vis_n, hid_n = np.sum(gt & mask), np.sum(~gt & mask)
    scale = np.array([TAPVID_SIZE / seq.width, TAPVID_SIZE / seq.height])
    dist = np.linalg.norm((np.asarray(tracks, np.float64) - seq.gt_tracks) * scale, axis=-1)
    after = after_occlusion_mask(gt) & mask
    delta_after = (float(np.mean([np.mean(dist[after] < t) for t in TAPVID_THRESHOLDS])) if after.any()
                   else float("nan"))
    lat = np.asarray(latency_ms, np.float64)
    return {"occlusion_accuracy": m["occlusion_accuracy"], "average_jaccard": m["average_jaccard"],
            "delta_avg": m["delta_avg"],
            "visible_called_hidden": float(np.sum(gt & ~pv & mask) / vis_n) if vis_n else float("nan"),
            "hidden_called_visible": float(np.sum(~gt & pv & mask) / hid_n) if hid_n else float("nan"),
            "delta_avg_after_occlusion": delta_after, "n_after_occlusion": int(after.sum()),
            "tapvid": m, "latency_ms": latency_summary(lat, warmup=LATENCY_WARMUP if len(lat) > LATENCY_WARMUP else 0)}


def evaluate(seq: OcclusionSequence, trackers: Sequence[str], device: str = "cpu", progress: bool = True,
             fine_checkpoint: str | None = None, s3_options: dict | None = None) -> list[dict]:
    results = []
    for name in trackers:
        tracker = rt.build_tracker(name, s3_options, device=device, fine_checkpoint=fine_checkpoint)
        res = tracker.track(seq.frames, seq.queries, progress=progress)
        results.append({"tracker": name, **score(seq, res.tracks, res.visible, res.latency_ms)})
    return results


# ---- reporting -------------------------------------------------------------------------
def _fmt(v, spec: str = "{:.3f}") -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else spec.format(v)


def table(results: list[dict]) -> str:
    rows = ["| tracker | OA | AJ | δavg | vis→hid | hid→vis | δavg after occl. | ms/frame median |",
            "|---|---|---|---|---|---|---|---|"]
    for r in results:
        rows.append(f"| {r['tracker']} | {_fmt(r['occlusion_accuracy'])} | {_fmt(r['average_jaccard'])} "
                    f"| {_fmt(r['delta_avg'])} | {_fmt(r['visible_called_hidden'])} "
                    f"| {_fmt(r['hidden_called_visible'])} | {_fmt(r['delta_avg_after_occlusion'])} "
                    f"| {_fmt(r['latency_ms']['median'], '{:.1f}')} |")
    return "\n".join(rows)


def overlay(seq: OcclusionSequence, s: int | None = None) -> tuple[np.ndarray, int]:
    """(H, W, 3) uint8 RGB of frame s (default: the one with most hidden points): GT-visible
    points green, hidden red, the occluders' outline yellow; and s."""
    if s is None:
        s = int(np.argmax((~seq.gt_visible).sum(axis=1)))
    img = seq.frames[s].copy()
    alpha = np.zeros((seq.height, seq.width))
    for inst in seq.instruments:
        a, _, _ = inst.layer(seq.width, seq.height, s, shadow=False)
        alpha = 1 - (1 - alpha) * (1 - a)
    contours, _ = cv2.findContours((alpha > HIDDEN).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, (255, 230, 0), 1, cv2.LINE_AA)
    for (x, y), vis in zip(seq.gt_tracks[s], seq.gt_visible[s]):
        c = (0, 220, 0) if vis else (255, 30, 30)
        cv2.circle(img, (int(round(x)), int(round(y))), 4, c, -1, cv2.LINE_AA)
        cv2.circle(img, (int(round(x)), int(round(y))), 5, (0, 0, 0), 1, cv2.LINE_AA)
    n_hid = int((~seq.gt_visible[s]).sum())
    text = f"frame {s}/{len(seq.frames) - 1}: {n_hid}/{seq.gt_visible.shape[1]} GT hidden (red), visible green"
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    cv2.rectangle(img, (0, img.shape[0] - th - 12), (tw + 12, img.shape[0]), (0, 0, 0), -1)
    cv2.putText(img, text, (6, img.shape[0] - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img, s


def save_png(img: np.ndarray, path: Path) -> None:
    """Write an RGB image; with Pillow at hand as a 256-colour palette PNG (a third of the
    bytes of a true-colour one, no visible loss for a figure)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        from PIL import Image
    except ImportError:
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
        return
    Image.fromarray(img).quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(
        path, optimize=True)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    p.add_argument("--clip", default="endonerf_cutting.mp4", help="a video under --data (held out from training)")
    p.add_argument("--trackers", nargs="+", default=None,
                   help=f"default: all registered ({', '.join(tracker_names())})")
    p.add_argument("--frames", type=int, default=40, help="sequence length T")
    p.add_argument("--static", action=argparse.BooleanOptionalAction, default=True,
                   help="show one clip frame throughout, so the warp is the exact motion (default); "
                        "--no-static: consecutive clip frames, GT approximate")
    p.add_argument("--frame", type=int, default=0, help="the clip frame shown (static) or the first one")
    p.add_argument("--points", type=int, default=64, help="at most this many queries")
    p.add_argument("--instruments", type=int, default=2, help="occluding shafts, 0-2")
    p.add_argument("--flicker", type=float, default=0.03, help="brightness flicker amplitude (gain)")
    p.add_argument("--noise", type=float, default=2.0, help="sensor noise std, grey levels")
    p.add_argument("--shadow", action=argparse.BooleanOptionalAction, default=True, help="instrument shadows on tissue")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="passed to trackers that take a device")
    p.add_argument("--fine-checkpoint", help="fine-stage weights for the s3 trackers (default: the packaged ones)")
    p.add_argument("--s3-options", nargs="+", default=[], metavar="KEY=VALUE",
                   help="S3Options fields for the s3 trackers, JSON values (redetect_visible=false)")
    p.add_argument("--threads", type=int, default=1, help="CPU threads for torch and OpenCV (0: their defaults)")
    p.add_argument("--out", default="outputs/real_occlusion")
    p.add_argument("--png", default="docs/real_occlusion_frame.png", help="overlay of one frame ('' to skip)")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        trackers, machine = rt.prepare(args.trackers, args.threads, args.device)
        seq = load_sequence(Path(args.data), args.clip, args.frames, args.static, args.frame, seed=args.seed,
                            points=args.points, instruments=args.instruments, flicker=args.flicker,
                            noise=args.noise, shadow=args.shadow)
        results = evaluate(seq, trackers, device=args.device, fine_checkpoint=args.fine_checkpoint,
                           s3_options=parse_options(args.s3_options))
    except InputError as exc:
        print(f"real_occlusion: error: {exc}", file=sys.stderr)
        return 2
    report = {"config": vars(args), "trackers": trackers, "machine": machine, "sequence": seq.info,
              "instruments": [asdict(inst) for inst in seq.instruments],
              "thresholds_px256": list(TAPVID_THRESHOLDS), "results": results}
    text = table(results)
    out = rt.save_report(Path(args.out), "real_occlusion.json", report, text)
    i = seq.info
    peaks = ", ".join(f"{100 * st['peak_hidden_share']:.0f} %" for st in i["instruments"])
    mode = "static: exact GT" if seq.static else "NOT static: the GT ignores the clip's own motion"
    print(f"\n{seq.name} {i['size']}, {i['frames']} frames ({mode}), {i['points']} points, GT moves "
          f"{i['gt_displacement_px640']['mean']:.1f} px mean at 640 width; {100 * i['hidden_point_frames']:.1f} % "
          f"of point-frames hidden, {100 * i['points_ever_hidden']:.0f} % of points hidden at some frame; "
          f"instruments hide {peaks} at worst; {machine}\n")
    print(text)
    if args.png:
        img, s = overlay(seq)
        save_png(img, Path(args.png))
        print(f"\noverlay (frame {s}): {args.png}")
    print(f"results: {out}/real_occlusion.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
