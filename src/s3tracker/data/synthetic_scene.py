"""Scene model of the synthetic surgical benchmark: tissue texture, camera, non-rigid
deformation, instruments and the per-frame renderer (the public API is in
`s3tracker.data.synthetic`).

Geometry. Image pixel centres sit at integer coordinates. The image->tissue map of frame t
is `M_t(p) = C_t(p + D_t(p)) + o`: `D_t` is a smooth displacement field in image pixels
(Gaussian bumps whose centres, widths and directions are attached to the tissue), `C_t` a
mild homography (camera translation, rotation, zoom and tilt) and `o` the offset of the
tissue canvas. Frames are rendered by sampling the tissue canvas at `M_t(p)` for every
pixel (cv2.remap), so a tissue point `u` is seen exactly where `M_t(p) = u`.
All lengths scale with the frame width (reference 1280 px), times are in seconds (25 fps).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Collection
from dataclasses import dataclass

import cv2
import numpy as np

FPS = 25.0
NUISANCES = ("lighting", "specular", "smoke", "vignetting", "flicker", "instruments", "shadows", "noise")
_SOURCES = ("retina", "immunohistochemistry", "moon", "gravel", "grass")
_F32 = np.float32


# ----------------------------------------------------------------------------- textures
@functools.lru_cache(maxsize=None)
def _source(name: str) -> np.ndarray:
    """A scikit-image picture bundled with the package (no download) -> (h, w) float32 in [0, 1]."""
    import skimage.data

    img = getattr(skimage.data, name)()
    if name == "retina":  # green channel inside the fundus disc: vessel-rich
        c, r = img.shape[0] // 2, int(img.shape[0] * 0.3)
        img = img[c - r:c + r, c - r:c + r, 1]
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return img.astype(_F32) / 255.0


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur; large sigmas go through a down-sampled copy (cheap, smooth)."""
    if sigma <= 6:
        return cv2.GaussianBlur(img, (0, 0), sigma)
    f = sigma / 3.0
    h, w = img.shape[:2]
    small = cv2.resize(img, (max(2, round(w / f)), max(2, round(h / f))), interpolation=cv2.INTER_AREA)
    return cv2.resize(cv2.GaussianBlur(small, (0, 0), 3.0), (w, h), interpolation=cv2.INTER_LINEAR)


def _noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Smooth random field with feature size `cell` px -> (h, w) float32, zero mean, unit std."""
    step = max(cell / 2, 1.0)  # white noise on a grid of half the feature size, blurred: isotropic
    gh, gw = int(h / step) + 8, int(w / step) + 8
    g = cv2.GaussianBlur(rng.standard_normal((gh, gw)).astype(_F32), (0, 0), 1.0 if step > 1 else cell / 2)
    big = cv2.resize(g, (int(gw * step), int(gh * step)), interpolation=cv2.INTER_CUBIC) if step > 1 else g
    o = int(4 * step)
    out = big[o:o + h, o:o + w]
    return (out - out.mean()) / (out.std() + 1e-6)


def _picture_layer(rng: np.random.Generator, h: int, w: int, scale: float) -> np.ndarray:
    """A random crop of a bundled picture, resized, flipped and high-passed -> (h, w) float32."""
    src = _source(_SOURCES[rng.integers(len(_SOURCES))])
    if rng.random() < 0.5:
        src = src.T
    sh, sw = src.shape
    # a source pixel covers `mag` output pixels (1.5..4 at 1280 wide)
    mag = rng.uniform(1.5, 4.0) * scale
    ch, cw = min(sh, max(8, int(h / mag))), min(sw, max(8, int(w / mag)))
    y0, x0 = rng.integers(0, sh - ch + 1), rng.integers(0, sw - cw + 1)
    crop = np.ascontiguousarray(src[y0:y0 + ch, x0:x0 + cw][:: rng.choice([-1, 1]), :: rng.choice([-1, 1])])
    interp = cv2.INTER_CUBIC if mag >= 1 else cv2.INTER_AREA
    img = cv2.resize(crop, (w, h), interpolation=interp)
    img = img - _blur(img, 60 * scale)
    return img / (img.std() + 1e-6)


def _vessels(rng: np.random.Generator, h: int, w: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Branching vessel masks on the canvas -> (major, capillary) (h, w) float32 in [0, 1]."""
    masks = [np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8)]
    n_trunks = max(2, int(round(rng.uniform(3, 6) * h * w / (1.8e6 * scale * scale))))
    stack = []
    for _ in range(n_trunks):
        stack.append((rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0, 2 * math.pi),
                      rng.uniform(4, 10) * scale, 0))
    n_cap = int(rng.integers(8, 20) * h * w / (1.8e6 * scale * scale)) + 2
    for _ in range(n_cap):
        stack.append((rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0, 2 * math.pi), 1.5 * scale, 2))
    step = 9.0 * scale
    while stack:
        x, y, ang, th, depth = stack.pop()
        pts = [(x, y)]
        curv = rng.normal(0, 0.03)
        for _ in range(int(rng.uniform(30, 110) * 0.65 ** depth)):
            ang += curv + rng.normal(0, 0.13)
            x, y = x + step * math.cos(ang), y + step * math.sin(ang)
            pts.append((x, y))
            if depth < 3 and rng.random() < 0.045:
                stack.append((x, y, ang + rng.choice([-1, 1]) * rng.uniform(0.4, 1.1), th * 0.6, depth + 1))
            if not (-0.1 * w < x < 1.1 * w and -0.1 * h < y < 1.1 * h):
                break
        if len(pts) > 1:
            arr = (np.asarray(pts) * 16).astype(np.int32).reshape(-1, 1, 2)
            m = masks[0] if depth < 2 else masks[1]
            cv2.polylines(m, [arr], False, 255, max(1, int(round(th))), cv2.LINE_AA, shift=4)
    s = max(0.6, 1.2 * scale)
    return tuple(cv2.GaussianBlur(m.astype(_F32) / 255.0, (0, 0), s) for m in masks)


def make_tissue(rng: np.random.Generator, h: int, w: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Procedural tissue canvas -> albedo (h, w, 3) float32 RGB in [0, 1] and height (h, w)
    float32 in pixels (for the normals of shading and specular highlights)."""
    pic = 0.65 * _picture_layer(rng, h, w, scale) + 0.45 * _picture_layer(rng, h, w, scale)
    mid = _noise(rng, h, w, 45 * scale)
    fine = _noise(rng, h, w, 5 * scale)
    low = _noise(rng, h, w, 320 * scale)
    detail = 0.55 * pic + 0.35 * mid + 0.12 * fine
    fat = 1.0 / (1.0 + np.exp(-3.0 * (low - rng.uniform(0.3, 1.2))))
    pink = np.array(rng.uniform([0.72, 0.30, 0.28], [0.86, 0.42, 0.40]), _F32)
    yellow = np.array(rng.uniform([0.9, 0.62, 0.40], [0.97, 0.72, 0.5]), _F32)
    base = pink + fat[..., None] * (yellow - pink)
    bright = np.clip(0.74 + 0.11 * detail + 0.06 * _noise(rng, h, w, 140 * scale), 0.3, 1.1)
    albedo = base * bright[..., None]
    redness = 0.08 * _noise(rng, h, w, 90 * scale)
    albedo[..., 1] *= 1 - redness
    albedo[..., 2] *= 1 - redness
    major, cap = _vessels(rng, h, w, scale)
    vcol = np.array([0.50, 0.07, 0.10], _F32)
    for a, k in ((cap, 0.45), (major, 0.8)):
        a = (k * a)[..., None]
        albedo = albedo * (1 - a) + a * vcol * bright[..., None]
    height = (16.0 * _noise(rng, h, w, 150 * scale) + 1.2 * _noise(rng, h, w, 20 * scale)
              + 0.3 * _blur(detail, 3 * scale) + 1.0 * major) * scale
    return np.clip(albedo, 0, 1).astype(_F32), height.astype(_F32)


# ----------------------------------------------------------------------------- motion
def _osc(rng: np.random.Generator, n: int, amp: tuple[float, float], freq: tuple[float, float]) -> np.ndarray:
    """(n, 3) rows (amplitude, frequency Hz, phase) of a sum of sinusoids."""
    return np.stack([rng.uniform(*amp, n) * rng.choice([-1, 1], n), rng.uniform(*freq, n),
                     rng.uniform(0, 2 * math.pi, n)], axis=1)


def _osc_value(p: np.ndarray, tau: float) -> float:
    """Sum of sinusoids at time tau (s), minus its value at 0 (so it starts at 0)."""
    return float(np.sum(p[:, 0] * (np.sin(2 * math.pi * p[:, 1] * tau + p[:, 2]) - np.sin(p[:, 2]))))


class Camera:
    """Smooth camera motion: `homography(t)` (3, 3) float64 maps image pixels to world
    (tissue-plane) pixels; `zoom(t)` is the image/world scale, `angle(t)` the rotation."""

    def __init__(self, rng: np.random.Generator, width: int, height: int, still: bool = False):
        self.c = np.array([(width - 1) / 2, (height - 1) / 2])
        k = 0.0 if still else 1.0
        self.z0 = rng.uniform(0.92, 1.12)
        self.tx = _osc(rng, 2, (0.012 * k, 0.05 * k), (0.08, 0.35)) * [width, 1, 1]
        self.ty = _osc(rng, 2, (0.012 * k, 0.05 * k), (0.08, 0.35)) * [width, 1, 1]
        self.rot = _osc(rng, 2, (0.0, 0.1 * k), (0.05, 0.3))
        self.logz = _osc(rng, 2, (0.0, 0.1 * k), (0.05, 0.3))
        self.p0 = rng.uniform(-0.06, 0.06, 2) / width * k
        self.pv = [_osc(rng, 1, (0.0, 0.05 * k / width), (0.05, 0.3)) for _ in range(2)]

    def zoom(self, t: int) -> float:
        return self.z0 * math.exp(_osc_value(self.logz, t / FPS))

    def angle(self, t: int) -> float:
        return _osc_value(self.rot, t / FPS)

    def homography(self, t: int) -> np.ndarray:
        tau = t / FPS
        z, th = self.zoom(t), self.angle(t)
        cs, sn = math.cos(th) / z, math.sin(th) / z
        px, py = self.p0[0] + _osc_value(self.pv[0], tau), self.p0[1] + _osc_value(self.pv[1], tau)
        cx, cy = self.c
        pre = np.array([[1, 0, -cx], [0, 1, -cy], [px, py, 1.0]])
        post = np.array([[cs, -sn, cx + _osc_value(self.tx, tau)], [sn, cs, cy + _osc_value(self.ty, tau)],
                         [0, 0, 1.0]])
        return post @ pre


def _outer_sum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum_k a[k] (outer) b[k]: (K, h), (K, w) -> (h, w) float32, as row-block matmuls (small
    BLAS calls stay single-threaded, which is much faster on a busy 2-core machine)."""
    at = np.ascontiguousarray(a.T)
    out = np.empty((a.shape[1], b.shape[1]), _F32)
    for i in range(0, len(at), 32):
        np.matmul(at[i:i + 32], b, out=out[i:i + 32])
    return out


class Deformation:
    """Breathing / pulsation field D_t(p) in image pixels: a sum of Gaussian bumps, each
    translational (amplitude vector) or radial (swelling), with time-varying amplitude.
    Bumps are attached to the tissue (world centre, width and direction follow the camera).
    The sum of the bumps' maximum gradient norms is kept <= `max_grad` < 1, so p + D_t(p)
    is a bijection and det(I + grad D) > 0 everywhere."""

    def __init__(self, rng: np.random.Generator, width: int, height: int, still: bool = False,
                 max_grad: float = 0.45):
        w, h = width, height
        rows = []  # cx, cy, sigma, ax, ay, radial, freq, phase   (world px / dimensionless)
        for _ in range(1):  # breathing: one broad shift
            sig, a, f = rng.uniform(0.5, 0.9) * w, rng.uniform(0.006, 0.016) * w, rng.uniform(0.18, 0.33)
            rows.append(self._row(rng, w, h, sig, a, 0.0, f))
        for _ in range(rng.integers(2, 5)):  # local slow deformation (pushing, sliding)
            sig, a, f = rng.uniform(0.08, 0.2) * w, rng.uniform(0.003, 0.012) * w, rng.uniform(0.1, 0.6)
            rows.append(self._row(rng, w, h, sig, a, 0.0, f))
        for _ in range(rng.integers(2, 5)):  # pulsation: radial swelling near vessels
            sig = rng.uniform(0.04, 0.1) * w
            rad = rng.uniform(0.0015, 0.004) * w / (sig * math.exp(-0.5))
            rows.append(self._row(rng, w, h, sig, 0.0, rad, rng.uniform(0.9, 1.5)))
        p = np.array(rows)
        if still:
            p[:, 3:6] = 0
        bound = np.sum(np.hypot(p[:, 3], p[:, 4]) * math.exp(-0.5) / p[:, 2] + np.abs(p[:, 5]))
        if bound > max_grad:
            p[:, 3:6] *= max_grad / bound
        self.p = p

    @staticmethod
    def _row(rng: np.random.Generator, w: int, h: int, sig: float, amp: float, rad: float, freq: float) -> list:
        ang = rng.uniform(0, 2 * math.pi)
        return [rng.uniform(-0.1, 1.1) * w, rng.uniform(-0.1, 1.1) * h, sig,
                amp * math.cos(ang), amp * math.sin(ang), rad, freq, rng.uniform(0, 2 * math.pi)]

    def frame_params(self, t: int, cam: Camera) -> np.ndarray:
        """(K, 6) rows (cx, cy, sigma, ax, ay, radial) in image pixels at frame t."""
        p = self.p
        s = np.sin(2 * math.pi * p[:, 6] * t / FPS + p[:, 7])
        hinv = np.linalg.inv(cam.homography(t))
        q = hinv @ np.stack([p[:, 0], p[:, 1], np.ones(len(p))])
        z, th = cam.zoom(t), cam.angle(t)
        c, sn = math.cos(-th), math.sin(-th)
        ax, ay = z * s * p[:, 3], z * s * p[:, 4]
        return np.stack([q[0] / q[2], q[1] / q[2], p[:, 2] * z, c * ax - sn * ay, sn * ax + c * ay,
                         s * p[:, 5]], axis=1)

    @staticmethod
    def grid(fp: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Field on the grid ys x xs -> (Dx, Dy), each (len(ys), len(xs)) float32 (separable, matmul)."""
        fp = fp.astype(_F32)
        cx, cy, sg, ax, ay, r = (fp[:, i:i + 1] for i in range(6))
        X, Y = xs[None, :] - cx, ys[None, :] - cy
        gX, gY = np.exp(-X * X / (2 * sg * sg)), np.exp(-Y * Y / (2 * sg * sg))
        return (_outer_sum(np.concatenate([gY * ax, gY * r]), np.concatenate([gX, X * gX])),
                _outer_sum(np.concatenate([gY * ay, Y * gY * r]), np.concatenate([gX, gX])))

    @staticmethod
    def points(fp: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Field and its Jacobian at points -> D (N, 2), dD/dp (N, 2, 2) float64."""
        cx, cy, sg, ax, ay, r = fp.T
        X, Y = x[:, None] - cx, y[:, None] - cy
        G = np.exp(-(X * X + Y * Y) / (2 * sg * sg))
        Gx, Gy = -X / sg ** 2 * G, -Y / sg ** 2 * G
        fx, fy = ax + r * X, ay + r * Y
        D = np.stack([(fx * G).sum(1), (fy * G).sum(1)], axis=1)
        J = np.empty((len(x), 2, 2))
        J[:, 0, 0] = (r * G + fx * Gx).sum(1)
        J[:, 0, 1] = (fx * Gy).sum(1)
        J[:, 1, 0] = (fy * Gx).sum(1)
        J[:, 1, 1] = (r * G + fy * Gy).sum(1)
        return D, J


# ----------------------------------------------------------------------------- instruments
@dataclass
class InstrumentPose:
    ex: float  # entry point (outside the frame), image px
    ey: float
    dx: float  # unit shaft direction, pointing into the frame
    dy: float
    length: float  # entry -> tip distance, px
    radius: float  # shaft radius, px
    jaw: float  # jaw opening angle, rad


class Instrument:
    """A metallic shaft entering from a frame edge, with two jaws at its tip. The shape is
    analytic (`alpha`) so its rendered mask and the visibility test at points agree exactly."""

    def __init__(self, rng: np.random.Generator, width: int, height: int, frames: int):
        w, h = width, height
        self.r = rng.uniform(0.03, 0.05) * w
        side = rng.integers(4)
        u = rng.uniform(0.15, 0.85)
        pad = 0.08 * w
        self.e = np.array([[u * w, -pad], [w + pad, u * h], [u * w, h + pad], [-pad, u * h]][side], float)
        target = np.array([rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h])
        v = target - self.e
        self.a0 = math.atan2(v[1], v[0])
        self.dist = float(np.hypot(*v))
        self.swing = _osc(rng, 2, (0.03, 0.15), (0.1, 0.5))
        # insertion: starts outside or part-way in, sweeps in (and sometimes back out)
        dur = max(frames - 1, 1) / FPS
        self.l0 = rng.uniform(0.1, 0.6) * self.dist
        self.lv = rng.uniform(0.2, 0.8) * self.dist / max(dur, 1.0)
        self.lo = _osc(rng, 1, (0.03 * self.dist, 0.12 * self.dist), (0.1, 0.4))
        self.jf, self.jp = rng.uniform(0.3, 1.0), rng.uniform(0, 2 * math.pi)
        self.metal = np.array(rng.uniform([0.55, 0.57, 0.6], [0.75, 0.77, 0.8]), _F32)

    def pose(self, t: int) -> InstrumentPose:
        tau = t / FPS
        ang = self.a0 + _osc_value(self.swing, tau)
        length = self.l0 + self.lv * tau + _osc_value(self.lo, tau)
        length = min(max(length, 0.0), 1.25 * self.dist)
        jaw = 0.3 * (1 + math.sin(2 * math.pi * self.jf * tau + self.jp))
        return InstrumentPose(self.e[0], self.e[1], math.cos(ang), math.sin(ang), length, self.r, jaw)

    @staticmethod
    def _jaw_frames(p: InstrumentPose):
        for j in (1.0, -1.0):
            yield j, math.cos(j * p.jaw), math.sin(j * p.jaw)

    @staticmethod
    def alpha(p: InstrumentPose, x: np.ndarray, y: np.ndarray, shade: bool = False):
        """Coverage in [0, 1] at pixel coordinates x, y (float32, broadcastable) -> float32
        array; with `shade`, (coverage, metal luminance, highlight stripe). The coverage uses
        arithmetic only, so a pixel gets the same value on a grid and as a single point."""
        f = _F32
        X, Y = x - f(p.ex), y - f(p.ey)
        a = X * f(p.dx) + Y * f(p.dy)  # along the shaft
        b = Y * f(p.dx) - X * f(p.dy)  # across
        r = f(p.radius)
        shaft = np.clip(r - np.abs(b) + f(0.5), 0, 1) * np.clip(f(p.length) - a + f(0.5), 0, 1)
        al, lj, hw, c0 = a - f(p.length), f(1.5 * p.radius), f(0.32 * p.radius), f(0.3 * p.radius)
        out = shaft
        jaws = []
        for j, cs, sn in Instrument._jaw_frames(p):
            aj = al * f(cs) + b * f(sn)
            bj = b * f(cs) - al * f(sn) - f(j) * c0
            width = hw * (f(1) - f(0.75) * np.clip(aj / lj, 0, 1))
            cov = (np.clip(width - np.abs(bj) + f(0.5), 0, 1) * np.clip(aj + f(0.5), 0, 1)
                   * np.clip(lj - aj + f(0.5), 0, 1))
            jaws.append((cov, bj, width))
            out = np.maximum(out, cov)
        if not shade:
            return out
        nb = np.clip(b / r, -1, 1)
        diff = np.sqrt(np.maximum(1 - nb * nb, 0))
        stripe = np.exp(-((nb - f(0.35)) / f(0.14)) ** 2)
        lum = f(0.2) + f(0.6) * diff
        ring = np.exp(-((al + f(0.5) * r) / (f(0.08) * r)) ** 2)  # dark ring near the tip
        lum = lum * (1 - f(0.6) * ring)
        for cov, bj, width in jaws:
            jl = f(0.25) + f(0.35) * np.clip(1 - np.abs(bj) / np.maximum(width, f(1e-3)), 0, 1)
            lum = np.where(cov > shaft, jl, lum)
            stripe = np.where(cov > shaft, stripe * f(0.3), stripe)
        return out, lum, stripe

    def roi(self, p: InstrumentPose, width: int, height: int, shift: float = 0.0) -> tuple[int, int, int, int] | None:
        """Bounding box (x0, y0, x1, y1) of the instrument clipped to the frame, or None."""
        tip = np.array([p.ex + p.dx * p.length, p.ey + p.dy * p.length]) - [shift, 0]
        e = np.array([p.ex, p.ey]) - [shift, 0]
        m = 2.2 * p.radius + 2
        x0, x1 = int(max(0, min(e[0], tip[0]) - m)), int(min(width, max(e[0], tip[0]) + m + 1))
        y0, y1 = int(max(0, min(e[1], tip[1]) - m)), int(min(height, max(e[1], tip[1]) + m + 1))
        return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


# ----------------------------------------------------------------------------- scene
def _homography_apply(hm: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Homogeneous numerators and denominator (a, b, c) of hm @ (x, y, 1)."""
    a = hm[0, 0] * x + hm[0, 1] * y + hm[0, 2]
    b = hm[1, 0] * x + hm[1, 1] * y + hm[1, 2]
    c = hm[2, 0] * x + hm[2, 1] * y + hm[2, 2]
    return a, b, c


class Scene:
    """One clip's random content (camera, deformation, tissue, instruments, nuisances) and
    its renderer. Geometry and texture depend on `seed` only; `nuisances` only switches
    the listed effects (names in `NUISANCES`) on, without changing anything else."""

    def __init__(self, seed: int, frames: int, width: int, height: int, nuisances: Collection[str] = NUISANCES):
        if frames < 1 or width < 32 or height < 32:
            raise ValueError(f"need frames >= 1 and a size of at least 32x32, got {frames} frames, {width}x{height}")
        self.seed, self.T, self.W, self.H = int(seed), int(frames), int(width), int(height)
        unknown = set(nuisances) - set(NUISANCES)
        if unknown:
            raise ValueError(f"unknown nuisances {sorted(unknown)}; choose from {NUISANCES}")
        self.on = frozenset(nuisances)
        self.scale = sc = width / 1280.0
        seqs = np.random.SeedSequence(self.seed).spawn(5)
        motion, tissue, tools, nui = (np.random.default_rng(s) for s in seqs[:4])
        self.query_seq = seqs[4]
        W, H = self.W, self.H
        self.cam = Camera(motion, W, H)
        self.deform = Deformation(motion, W, H)
        # rectified stereo: right pixel p sees the tissue of left pixel p + (d(p), 0)
        self.focal = 0.85 * W
        self.baseline_mm = float(motion.uniform(4.0, 5.5))
        self.depth_mm = float(motion.uniform(70.0, 120.0))
        self.tilt = motion.uniform(-0.15, 0.15, 2)
        xs, ys = np.arange(W, dtype=_F32), np.arange(H, dtype=_F32)
        self.inv_depth = self.inverse_depth(xs[None, :], ys[:, None]).astype(_F32)
        zooms = [self.cam.zoom(t) for t in range(self.T)]
        self.fbz = [self.focal * self.baseline_mm * zm for zm in zooms]  # disparity = fbz * inv_depth
        pad = self._right_pad()
        self.xs_ext, self.ys, self.xs = np.arange(W + pad, dtype=_F32), ys, xs
        self.ygrid = np.repeat(ys[:, None], W, axis=1)
        # tissue canvas: bounding box of the extended frame's border over all frames
        self.offset = np.zeros(2)
        bx = np.concatenate([np.linspace(-2, W + pad + 2, 200), np.full(200, W + pad + 2),
                             np.linspace(-2, W + pad + 2, 200), np.full(200, -2.0)])
        by = np.concatenate([np.full(200, -2.0), np.linspace(-2, H + 2, 200), np.full(200, H + 2.0),
                             np.linspace(-2, H + 2, 200)])
        border = np.concatenate([self.tissue_map(t, np.stack([bx, by], 1)) for t in range(self.T)])
        margin = 8.0
        lo, hi = border.min(0), border.max(0)
        self.offset = margin - lo
        cw, ch = (int(math.ceil(v)) for v in hi - lo + 2 * margin)
        self.albedo, self.height_map = make_tissue(tissue, ch, cw, sc)
        self.tissue_colour = self.albedo[::8, ::8].reshape(-1, 3).mean(0)
        # instruments
        self.instruments = [Instrument(tools, W, H, self.T) for _ in range(1 + int(tools.random() < 0.4))]
        self.shadow_off = tools.uniform(0.012, 0.03, 2) * W * tools.choice([-1, 1], 2)
        self.inst_depth_ratio = tools.uniform(0.5, 0.7)
        # nuisances (always drawn, so switching one off changes nothing else)
        self.light = [_osc(nui, 2, (0.05 * W, 0.25 * W), (0.05, 0.4)) for _ in range(2)]
        self.light0 = nui.uniform(-0.15, 0.15, 2) * W
        self.shininess = nui.uniform(150, 400)
        self.spec_gain = nui.uniform(0.8, 1.3)
        r2 = ((xs[None, :] - W / 2) ** 2 + (ys[:, None] - H / 2) ** 2) / (0.25 * (W * W + H * H))
        rho = nui.uniform(1.0, 1.6)
        self.vignette = (1.0 / (1.0 + r2 / rho ** 2) ** 2).astype(_F32)
        self.vignette /= float(self.vignette.max())
        self.gain0 = nui.uniform(1.15, 1.35)
        self.flicker = _osc(nui, 2, (0.01, 0.04), (0.5, 3.0))
        self.jitter = nui.normal(0, 0.012, self.T)
        self.noise_sigma = sigma = nui.uniform(0.006, 0.018)
        m = 16
        self.noise_bank = [(nui.standard_normal((H + m, W + m, 3), dtype=_F32) * _F32(sigma)) for _ in range(3)]
        self.noise_offsets = nui.integers(0, m + 1, (2, self.T, 2))
        n_puffs = int(nui.integers(0, 3))
        dur = max(self.T - 1, 1) / FPS
        self.puffs = [(nui.uniform(0, dur), nui.uniform(0.3, 1.2), nui.uniform(0.15, 0.4)) for _ in range(n_puffs)]
        self.sm_h, self.sm_w = max(8, H // 8), max(8, W // 8)
        self.smoke = [_noise(nui, 3 * self.sm_h, 3 * self.sm_w, c * self.sm_w / 160) for c in (24, 9)]
        self.smoke_v = nui.uniform(-0.2, 0.2, (2, 2)) * self.sm_w
        self.smoke_grey = _F32(nui.uniform(0.75, 0.9))

    # -- geometry -----------------------------------------------------------------------
    def _right_pad(self) -> int:
        """Columns the image grid extends to the right so that every right-view pixel's
        tissue is covered: the largest disparity, rounded up, plus 2."""
        return int(math.ceil(max(self.fbz) * float(self.inv_depth.max()))) + 2

    def _tissue_h(self, t: int) -> np.ndarray:
        """(3, 3) homography image-with-deformation -> tissue canvas of frame t."""
        off = np.array([[1, 0, self.offset[0]], [0, 1, self.offset[1]], [0, 0, 1.0]])
        return off @ self.cam.homography(t)

    def tissue_map(self, t: int, xy: np.ndarray) -> np.ndarray:
        """u = M_t(p): image points (N, 2) px -> tissue canvas points (N, 2) float64 px."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        D, _ = Deformation.points(self.deform.frame_params(t, self.cam), xy[:, 0], xy[:, 1])
        w = xy + D
        a, b, c = _homography_apply(self._tissue_h(t), w[:, 0], w[:, 1])
        return np.stack([a / c, b / c], axis=1)

    def tissue_jacobian(self, t: int, xy: np.ndarray) -> np.ndarray:
        """dM_t/dp at image points (N, 2) -> (N, 2, 2) float64 (rows: du, dv)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        D, J = Deformation.points(self.deform.frame_params(t, self.cam), xy[:, 0], xy[:, 1])
        w = xy + D
        hm = self._tissue_h(t)
        a, b, c = _homography_apply(hm, w[:, 0], w[:, 1])
        jh = np.empty((len(xy), 2, 2))
        for i, num in enumerate((a, b)):
            for j in range(2):
                jh[:, i, j] = (hm[i, j] * c - num * hm[2, j]) / (c * c)
        return jh @ (np.eye(2) + J)

    def solve(self, t: int, target: np.ndarray, start: np.ndarray, iters: int = 40) -> tuple[np.ndarray, float]:
        """Invert M_t: image points p (N, 2) with M_t(p) = target (N, 2), by Newton steps on
        p + D_t(p) = C_t^-1(target) from `start`. Returns p and the max residual in image px."""
        hinv = np.linalg.inv(self._tissue_h(t))
        a, b, c = _homography_apply(hinv, target[:, 0], target[:, 1])
        goal = np.stack([a / c, b / c], axis=1)
        fp = self.deform.frame_params(t, self.cam)
        p = np.array(start, np.float64)
        for _ in range(iters):
            D, J = Deformation.points(fp, p[:, 0], p[:, 1])
            F = p + D - goal
            A = np.eye(2) + J
            det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
            step = np.stack([A[:, 1, 1] * F[:, 0] - A[:, 0, 1] * F[:, 1],
                             A[:, 0, 0] * F[:, 1] - A[:, 1, 0] * F[:, 0]], axis=1) / det[:, None]
            p = p - step
            if np.abs(step).max(initial=0) < 1e-11:
                break
        # residual measured forward through the full map, converted to image pixels
        r = self.tissue_map(t, p) - target
        jinv = np.linalg.inv(self.tissue_jacobian(t, p))
        res = float(np.abs(np.einsum("nij,nj->ni", jinv, r)).max(initial=0))
        return p, res

    def track(self, queries_xy: np.ndarray) -> tuple[np.ndarray, float]:
        """Exact trajectories of frame-0 points (N, 2) -> (T, N, 2) float64 px, max residual px."""
        target = self.tissue_map(0, queries_xy)
        out = np.empty((self.T, len(queries_xy), 2))
        p, worst = np.asarray(queries_xy, np.float64), 0.0
        for t in range(self.T):
            p, res = self.solve(t, target, p)
            out[t] = p
            worst = max(worst, res)
        return out, worst

    def grid_maps(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """M_t on the extended pixel grid -> (u, v), each (H, W + pad) float32 tissue px."""
        dx, dy = Deformation.grid(self.deform.frame_params(t, self.cam), self.xs_ext, self.ys)
        dx += self.xs_ext[None, :]
        dy += self.ys[:, None]
        hm = [[float(v) for v in row] for row in self._tissue_h(t)]
        c = dx * hm[2][0]
        c += dy * hm[2][1]
        c += hm[2][2]
        np.reciprocal(c, out=c)
        u = dx * hm[0][0]
        u += dy * hm[0][1]
        u += hm[0][2]
        u *= c
        v = dx * hm[1][0]
        v += dy * hm[1][1]
        v += hm[1][2]
        v *= c
        return u, v

    def inverse_depth(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """1 / depth (1/mm) of the tissue seen at right-view pixel (x, y) (a tilted plane)."""
        return 1.0 / (self.depth_mm * (1 + self.tilt[0] * (x - self.W / 2) / self.W
                                       + self.tilt[1] * (y - self.H / 2) / self.H))

    def left_to_right(self, t: int, xy: np.ndarray) -> np.ndarray:
        """Left-view points (N, 2) -> the right-view pixels (N, 2) seeing the same tissue."""
        xy = np.asarray(xy, np.float64)
        xr = xy[:, 0].copy()
        for _ in range(30):
            xr = xy[:, 0] - self.fbz[t] * self.inverse_depth(xr, xy[:, 1])
        return np.stack([xr, xy[:, 1]], axis=1)

    def instrument_alpha(self, t: int, always: bool = False) -> np.ndarray:
        """Left-view instrument coverage (H, W) float32 at frame t; with `always`, also when
        instruments are switched off (their geometry exists either way)."""
        alpha = np.zeros((self.H, self.W), _F32)
        poses = [i.pose(t) for i in self.instruments] if always else self.instrument_poses(t)
        for p, ins in zip(poses, self.instruments):
            box = ins.roi(p, self.W, self.H)
            if box is not None:
                x0, y0, x1, y1 = box
                a = Instrument.alpha(p, np.arange(x0, x1, dtype=_F32)[None, :], np.arange(y0, y1, dtype=_F32)[:, None])
                np.maximum(alpha[y0:y1, x0:x1], a, out=alpha[y0:y1, x0:x1])
        return alpha

    def disparity(self, t: int) -> np.ndarray:
        """Right-view disparity (H, W) float32 px: right pixel p sees left pixel p + (d, 0)."""
        return self.inv_depth * _F32(self.fbz[t])

    def instrument_poses(self, t: int) -> list[InstrumentPose]:
        return [ins.pose(t) for ins in self.instruments] if "instruments" in self.on else []

    def occluded(self, t: int, xy: np.ndarray) -> np.ndarray:
        """Whether the rounded pixel of each point (N, 2) is covered (alpha > 0.5) at frame t."""
        r = np.floor(np.asarray(xy, np.float64) + 0.5).astype(_F32)
        occ = np.zeros(len(r), bool)
        for pose in self.instrument_poses(t):
            occ |= Instrument.alpha(pose, r[:, 0], r[:, 1]) > 0.5
        return occ

    # -- rendering ----------------------------------------------------------------------
    def _half_vector(self, t: int, shift: float, shape: tuple[int, int]):
        """Blinn half vector of the moving light and the camera on a grid of `shape` spanning
        the frame -> 3 arrays of that shape, float32."""
        W, H = self.W, self.H
        gs = max(4, int(16 * self.scale))
        gx = np.linspace(0, W - 1, W // gs + 2)
        gy = np.linspace(0, H - 1, H // gs + 2)
        X, Y = np.meshgrid(gx, gy)
        tau = t / FPS
        lx = self.light0[0] + _osc_value(self.light[0], tau) - shift
        ly = self.light0[1] + _osc_value(self.light[1], tau)
        cx, cy, f = (W - 1) / 2, (H - 1) / 2, self.focal
        v = np.stack([cx - X, cy - Y, np.full_like(X, f)])
        l = np.stack([cx + lx - X, cy + ly - Y, np.full_like(X, f)])
        h = v / np.linalg.norm(v, axis=0) + l / np.linalg.norm(l, axis=0)
        h /= np.linalg.norm(h, axis=0)
        return [cv2.resize(c.astype(_F32), shape[::-1], interpolation=cv2.INTER_LINEAR) for c in h]

    def _view(self, t: int, u: np.ndarray, v: np.ndarray, shift: float, view: int):
        """Render one view from its tissue maps; `shift` = instrument disparity (px).
        Returns (H, W, 3) uint8 RGB and the instrument alpha (H, W) float32."""
        on, W, H = self.on, self.W, self.H
        rgb = cv2.remap(self.albedo, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        gain = self.gain0 * (1 + _osc_value(self.flicker, t / FPS) + self.jitter[t] if "flicker" in on else 1.0)
        vg = self.vignette * _F32(gain) if "vignetting" in on else np.full((H, W), gain, _F32)
        mult, spec = vg, None
        if on & {"lighting", "specular"}:  # normals are smooth: shade at half resolution
            uh, vh = np.ascontiguousarray(u[::2, ::2]), np.ascontiguousarray(v[::2, ::2])
            hgt = cv2.remap(self.height_map, uh, vh, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            gx = cv2.Sobel(hgt, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 16)
            gy = cv2.Sobel(hgt, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 16)
            hx, hy, hz = self._half_vector(t, shift, gx.shape)
            norm = np.sqrt(gx * gx + gy * gy + 1)
            ndh = np.clip((hz - gx * hx - gy * hy) / norm, 0, 1)
            if "lighting" in on:
                m = np.clip(1.0 - 1.2 * (1.0 - ndh), 0.7, 1.0)
                mult = mult * cv2.resize(m, (W, H), interpolation=cv2.INTER_LINEAR)
            if "specular" in on:
                sp = cv2.pow(ndh, self.shininess)
                spec = cv2.resize(sp, (W, H), interpolation=cv2.INTER_LINEAR)
                spec *= vg
                spec *= _F32(self.spec_gain)
        poses = self.instrument_poses(t)
        if poses and "shadows" in on:
            q = 4
            sx = np.arange(W // q + 1, dtype=_F32) * q + 1.5 - _F32(self.shadow_off[0]) + _F32(shift)
            sy = np.arange(H // q + 1, dtype=_F32) * q + 1.5 - _F32(self.shadow_off[1])
            sh = sum(Instrument.alpha(p, sx[None, :], sy[:, None]) for p in poses)
            sh = cv2.GaussianBlur(np.minimum(sh, 1).astype(_F32), (0, 0), max(0.6, 0.012 * W / q))
            sh = cv2.resize(sh, ((W // q + 1) * q, (H // q + 1) * q), interpolation=cv2.INTER_LINEAR)[:H, :W]
            mult = mult * (1.0 - 0.55 * sh)
        if mult is vg:
            mult = vg.copy()
        # instruments: blend their colour (lit by the vignetted light only) into the albedo
        # and make the tissue multiplier / highlights pass through them
        alpha = np.zeros((H, W), _F32)
        for p, ins in zip(poses, self.instruments):
            box = ins.roi(p, W, H, shift)
            if box is None:
                continue
            x0, y0, x1, y1 = box
            xs = np.arange(x0, x1, dtype=_F32) + _F32(shift)
            ys = np.arange(y0, y1, dtype=_F32)
            a, lum, stripe = Instrument.alpha(p, xs[None, :], ys[:, None], shade=True)
            col = lum[..., None] * ins.metal + 0.12 * self.tissue_colour + stripe[..., None] * _F32(0.85)
            sub = rgb[y0:y1, x0:x1]
            sub += a[..., None] * (col - sub)
            m = mult[y0:y1, x0:x1]
            m += a * (vg[y0:y1, x0:x1] - m)
            if spec is not None:
                spec[y0:y1, x0:x1] *= 1 - a
            np.maximum(alpha[y0:y1, x0:x1], a, out=alpha[y0:y1, x0:x1])
        add = spec
        if "smoke" in on:
            tau = t / FPS
            dens = min(0.5, sum(pk * math.exp(-(((tau - t0) / w) ** 2)) for t0, w, pk in self.puffs))
            if dens > 0.005:
                layers = []
                for k, canvas in enumerate(self.smoke):
                    m = np.array([[1, 0, self.sm_w + self.smoke_v[k, 0] * tau],
                                  [0, 1, self.sm_h + self.smoke_v[k, 1] * tau]])
                    layers.append(cv2.warpAffine(canvas, m, (self.sm_w, self.sm_h),
                                                 flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                                 borderMode=cv2.BORDER_REFLECT))
                s = np.clip(0.5 + 0.35 * (0.7 * layers[0] + 0.5 * layers[1]), 0, 1) * _F32(dens)
                s = cv2.resize(s.astype(_F32), (W, H), interpolation=cv2.INTER_LINEAR)
                keep = 1 - s
                mult *= keep
                smoke = s * vg
                smoke *= self.smoke_grey
                add = smoke if add is None else add * keep + smoke
        rgb *= mult[..., None]
        if add is not None:
            rgb += add[..., None]
        if "noise" in on:
            k = (2 * t + view) % len(self.noise_bank)
            oy, ox = self.noise_offsets[view][t]
            rgb += self.noise_bank[k][oy:oy + H, ox:ox + W]
        # tiny negative values (noise on the darkest vessels) fold to +; not visible
        return cv2.convertScaleAbs(rgb, alpha=255.0), alpha

    def render(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame t -> left (H, W, 3) uint8 RGB, right (H, W, 3) uint8 RGB, left instrument
        alpha (H, W) float32 in [0, 1] (a pixel is occluded where alpha > 0.5)."""
        u, v = self.grid_maps(t)
        W = self.W
        left, alpha = self._view(t, u[:, :W], v[:, :W], 0.0, 0)
        xr = self.xs[None, :] + self.disparity(t)
        ur = cv2.remap(u, xr, self.ygrid, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        vr = cv2.remap(v, xr, self.ygrid, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        right, _ = self._view(t, ur, vr, self.fbz[t] / (self.depth_mm * self.inst_depth_ratio), 1)
        return left, right, alpha
