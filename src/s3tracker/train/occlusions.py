"""Training pairs for the visibility classifier, labelled by construction (no human labels).

A sample is (ref, cur, label): `ref` is a patch around a random point p of an unlabelled
frame; `cur` shows the same tissue point in a "next frame": usually the same frame seen
through a random affine warp and a smooth elastic warp around p (exact correspondence at
the centre), sometimes a frame 1-2 steps away at the same pixel (real deformation and
lighting change, approximate correspondence), always with a sub-pixel-to-2 px jitter so
the classifier tolerates tracking error, and with photometric change. Then one of:

- clean: label 1 (label-preserving nuisances only);
- instrument: a metallic or dark shaft, with a rounded tip, optional jaws, cylinder shading,
  a highlight stripe and a soft shadow on the tissue beside it; a share `beside` of them
  show the same instrument beside the point in `ref` (it was there at the query frame and
  has slid over the point since);
- smoke: dense opaque white-grey noise (whole patch or a soft-edged cloud);
- glare: a large saturated white blob (over-exposure; radius >= P/5);
- border: the point leaving the frame (black beyond a straight edge or a circular field);
- wrong: a hard negative, `cur` from a far location (or another frame): a lost track; a
  share `near` of them look-alikes instead, 0.5-1.5 patches from the point on the same
  frame (the neighbouring tissue a drifted track sits on).

A share `on` of the clean samples lie on an instrument (a user may click one): the same
instrument over the centre in both patches, a pixel or two apart, and in half of them
over other tissue in `cur` (the instrument carried the point away): label 1.

Occluders are drawn in patch coordinates; the label is 0 exactly when the centre pixel
(P//2, P//2) is covered (coverage > 0.5) or outside the frame, or for a wrong match, and
1 otherwise. Geometry is biased so that about two thirds of the occluders cover the centre:
the rest teach that a nearby occluder is not an occlusion. Label-preserving nuisances on
every class: light smoke, specular highlight patterns (small saturated spots anywhere,
the centre included, drawn independently on ref and cur: the tissue under a highlight is
still visible), instrument shadows, a smooth illumination field, brightness/contrast/
colour/gamma change, sensor noise and blur. These nuisances never enter `alpha`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from s3tracker.model.visibility import pixel_grid_sample, patch_offsets
from s3tracker.train.frames import FrameBank

KINDS = ("clean", "instrument", "smoke", "glare", "border", "wrong")


@dataclass(frozen=True)
class OcclusionMix:
    """Relative frequencies of the sample kinds (normalised) and the geometry of `cur`.

    real: share of samples drawn from real correspondences when `make_visibility_batch` has
    them (`train.real_pairs`); near: share of the wrong samples taken 0.5-1.5 patches from
    the point (look-alike tissue) rather than anywhere; beside: share of the instrument
    samples whose `ref` shows the same occluder beside the point (it slid over it since);
    on: share of the clean samples on an instrument (the same instrument over the centre
    in both patches, label 1); same_frame: share of the others whose `cur` comes from the
    same frame (exact correspondence);
    max_gap: largest frame gap otherwise; jitter: std of the position error, patch px
    (clipped at 2.5 std); rotate: largest rotation, degrees; zoom: largest scale factor;
    elastic: largest amplitude of the smooth non-rigid warp, patch px (zero at the centre)."""

    clean: float = 0.40
    instrument: float = 0.26
    smoke: float = 0.08
    glare: float = 0.03
    border: float = 0.10
    wrong: float = 0.13
    real: float = 0.0
    near: float = 0.0
    beside: float = 0.0
    on: float = 0.0
    same_frame: float = 0.7
    max_gap: int = 2
    jitter: float = 0.8
    rotate: float = 25.0
    zoom: float = 1.25
    elastic: float = 1.5

    def probabilities(self) -> np.ndarray:
        p = np.array([getattr(self, k) for k in KINDS], dtype=np.float64)
        if (p < 0).any() or p.sum() <= 0:
            raise ValueError("occlusion mix needs non-negative frequencies with a positive sum")
        return p / p.sum()


@dataclass
class VisibilityBatch:
    """ref, cur: (B, 3, P, P) float in [0, 1]; label: (B,) float 1 = visible; kind: (B,)
    int64 index into KINDS; alpha: (B, P, P) occluder coverage of `cur` (1 outside the frame
    or everywhere for a wrong match)."""

    ref: torch.Tensor
    cur: torch.Tensor
    label: torch.Tensor
    kind: torch.Tensor
    alpha: torch.Tensor


def _u(g: torch.Generator, n: int, lo: float, hi: float) -> torch.Tensor:
    """(n, 1, 1) uniform in [lo, hi)."""
    return lo + (hi - lo) * torch.rand(n, 1, 1, generator=g)


def _coin(g: torch.Generator, n: int, p: float) -> torch.Tensor:
    """(n, 1, 1) bool, True with probability p."""
    return torch.rand(n, 1, 1, generator=g) < p


def _smooth_noise(g: torch.Generator, n: int, size: int, cells: tuple[int, ...] = (3, 6, 12)) -> torch.Tensor:
    """(n, size, size) smooth noise in about [0, 1]: octaves of upsampled uniform noise."""
    out = torch.zeros(n, 1, size, size)
    total = 0.0
    for i, c in enumerate(cells):
        w = 0.5 ** i
        out += w * F.interpolate(torch.rand(n, 1, c, c, generator=g), size=(size, size), mode="bicubic",
                                 align_corners=False)
        total += w
    return (out / total).clamp(0, 1)[:, 0]


def _grid(size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(1, P, P) x and y patch coordinates relative to the centre pixel P // 2."""
    r = torch.arange(size, dtype=torch.float32) - size // 2
    yy, xx = torch.meshgrid(r, r, indexing="ij")
    return xx[None], yy[None]


def _capsule(a: torch.Tensor, b: torch.Tensor, r: torch.Tensor, end: torch.Tensor) -> torch.Tensor:
    """Anti-aliased coverage of a band |b| < r along a, ending at a = end in a round cap."""
    body = (r - b.abs() + 0.5).clamp(0, 1) * (end - a + 0.5).clamp(0, 1)
    cap = (r - torch.sqrt((a - end).clamp(min=0) ** 2 + b * b) + 0.5).clamp(0, 1)
    return torch.maximum(body, cap)


def instrument_layer(g: torch.Generator, n: int, size: int, cover: float = 0.65, widest: float = 1.1
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """n instrument occluders in patch coordinates -> alpha (n, P, P) in [0, 1], colour
    (n, 3, P, P) in [0, 1], shadow (n, P, P) in [0, 1] (a multiplicative darkening of the
    tissue beside the shaft, to apply before compositing). About `cover` of them have an
    axis passing near the centre; the true coverage decides the label. Shaft half-widths
    are log-uniform from 1.5 px to `widest` x P."""
    x, y = _grid(size)
    ang = _u(g, n, 0, 2 * math.pi)
    dx, dy = torch.cos(ang), torch.sin(ang)
    r = torch.exp(_u(g, n, math.log(1.5), math.log(widest * size)))      # shaft half-width, px
    near = _coin(g, n, cover)
    off_near = _u(g, n, -0.85, 0.85) * r
    miss = torch.exp(_u(g, n, math.log(0.7), math.log(0.5 * size)))        # near misses are common
    off_far = torch.sign(_u(g, n, -1, 1)) * (r + miss)
    off = torch.where(near, off_near, off_far)
    a = x * dx + y * dy                        # along the shaft (towards its tip)
    b = y * dx - x * dy - off                  # across, from its axis
    has_tip = _coin(g, n, 0.5)
    end = torch.where(has_tip, _u(g, n, -0.4 * size, 0.5 * size), torch.full((n, 1, 1), 1e4))
    alpha = _capsule(a, b, r, end)
    # jaws: two narrow wedges opening beyond the tip
    jaws = has_tip & _coin(g, n, 0.6)
    open_ = _u(g, n, 0.05, 0.5)
    jl = 1.6 * r
    for j in (1.0, -1.0):
        cs, sn = torch.cos(j * open_), torch.sin(j * open_)
        aj = (a - end) * cs + b * sn
        bj = b * cs - (a - end) * sn - j * 0.3 * r
        hw = 0.35 * r * (1 - 0.7 * (aj / jl).clamp(0, 1))
        cov = (hw - bj.abs() + 0.5).clamp(0, 1) * (aj + 0.5).clamp(0, 1) * (jl - aj + 0.5).clamp(0, 1)
        alpha = torch.where(jaws, torch.maximum(alpha, cov), alpha)
    # shading: cylinder diffuse term, highlight stripe, a dark ring before the tip
    nb = (b / r).clamp(-1, 1)
    dark = _coin(g, n, 0.3)
    base = torch.where(dark, _u(g, n, 0.06, 0.22), _u(g, n, 0.45, 0.85))
    tint = 1 + 0.06 * (2 * torch.rand(n, 3, 1, 1, generator=g) - 1)
    lum = base * (0.35 + 0.65 * torch.sqrt((1 - nb * nb).clamp(min=0)))
    ring = torch.exp(-(((a - end + 0.6 * r) / (0.12 * r + 0.5)) ** 2)) * has_tip
    lum = lum * (1 - 0.5 * ring * _coin(g, n, 0.5))
    stripe = torch.exp(-(((nb - _u(g, n, -0.6, 0.6)) / _u(g, n, 0.08, 0.25)) ** 2)) * _u(g, n, 0.2, 0.9)
    grain = 0.04 * (_smooth_noise(g, n, size, (4, 16)) - 0.5)
    colour = (lum[:, None] * tint + (stripe + grain)[:, None]).clamp(0, 1)
    # soft shadow: the same shape shifted and blurred (a wider, softer band)
    sh_off = _u(g, n, 0.2, 1.0) * r + _u(g, n, 0.0, 4.0)
    sh_dir = torch.sign(_u(g, n, -1, 1))
    soft = _u(g, n, 1.0, 4.0)
    bs = b - sh_dir * sh_off
    shadow = torch.sigmoid((r - bs.abs()) / soft) * torch.sigmoid((end + 0.5 * r - a) / soft)
    shadow = shadow * _u(g, n, 0.2, 0.6) * _coin(g, n, 0.7)
    return alpha, colour, shadow


def smoke_layer(g: torch.Generator, n: int, size: int, dense: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Smoke -> alpha (n, P, P), colour (n, 3, P, P). Dense: opacity 0.75-1 over the whole
    patch or a soft-edged cloud; light (label-preserving): opacity at most 0.4."""
    x, y = _grid(size)
    field = _smooth_noise(g, n, size)
    if dense:
        alpha = (_u(g, n, 0.78, 1.05) + 0.35 * (field - 0.5)).clamp(0, 1)
        cloud = _coin(g, n, 0.5)
        cx, cy = _u(g, n, -0.6, 0.6) * size, _u(g, n, -0.6, 0.6) * size
        rad = _u(g, n, 0.2, 0.8) * size
        edge = torch.sigmoid((rad - torch.sqrt((x - cx) ** 2 + (y - cy) ** 2) + 4 * (field - 0.5) * rad * 0.3)
                             / _u(g, n, 0.8, 3.0))
        alpha = torch.where(cloud, alpha * edge, alpha)
    else:
        alpha = (_u(g, n, 0.05, 0.3) + 0.2 * (field - 0.5)).clamp(0, 0.4)
    grey = _u(g, n, 0.68, 0.97) * (1 + 0.12 * (field - 0.5))
    tint = 1 + 0.04 * (2 * torch.rand(n, 3, 1, 1, generator=g) - 1)
    return alpha, (grey[:, None] * tint).clamp(0, 1)


def glare_layer(g: torch.Generator, n: int, size: int, at_centre: float = 0.7
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Large saturated blobs (over-exposure, radius P/5 to P/2) -> alpha (n, P, P), colour
    (n, 3, P, P); about `at_centre` of them over the centre."""
    x, y = _grid(size)
    rx = _u(g, n, 0.2 * size, 0.5 * size)
    ry = rx * _u(g, n, 0.5, 1.0)
    central = _coin(g, n, at_centre)
    cx = torch.where(central, _u(g, n, -0.8, 0.8) * rx, _u(g, n, -0.5, 0.5) * size)
    cy = torch.where(central, _u(g, n, -0.8, 0.8) * ry, _u(g, n, -0.5, 0.5) * size)
    phi = _u(g, n, 0, math.pi)
    u = (x - cx) * torch.cos(phi) + (y - cy) * torch.sin(phi)
    v = (y - cy) * torch.cos(phi) - (x - cx) * torch.sin(phi)
    d = torch.sqrt((u / rx) ** 2 + (v / ry) ** 2)
    alpha = (3.0 * (1 - d) + 0.5).clamp(0, 1)                 # saturated core, thin soft rim
    halo = 0.35 * torch.exp(-((d - 1).clamp(min=0) / 0.5) ** 2) * (d > 1)
    alpha = torch.maximum(alpha, halo)
    tint = torch.stack([torch.ones(n, 1, 1), _u(g, n, 0.93, 1.0), _u(g, n, 0.88, 1.0)], dim=1)
    return alpha, tint.expand(n, 3, size, size)


def specular_pattern(g: torch.Generator, n: int, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Label-preserving highlight patterns on wet tissue: the bright tail of a smooth noise
    field (irregular spots and streaks of a few px, anywhere) -> alpha (n, P, P), colour
    (n, 3, P, P)."""
    k = max(2, round(size / 32 * 5))
    field = _smooth_noise(g, n, size, (k, 2 * k))
    thr = _u(g, n, 0.6, 0.78)
    alpha = (((field - thr) / _u(g, n, 0.04, 0.12)).clamp(0, 1) * _u(g, n, 0.6, 1.0))
    tint = torch.stack([torch.ones(n, 1, 1), _u(g, n, 0.9, 1.0), _u(g, n, 0.85, 1.0)], dim=1)
    return alpha, tint.expand(n, 3, size, size)


def add_highlights(x: torch.Tensor, g: torch.Generator, p: float) -> torch.Tensor:
    """Specular highlights added, each image with probability p, to images (B, 3, S, S) in
    [0, 1]: white light (slightly warm) added where a smooth noise field exceeds a random
    threshold, soft-edged, blobs of about S/8 to S/3, saturating at 1 -> (B, 3, S, S). On
    wet tissue they move with the light, not the tissue: pasted independently into the
    views of a cycle, they teach the fine stage to match through them."""
    b, _, s, _ = x.shape
    cells = int(torch.randint(3, 9, (1,), generator=g))
    field = _smooth_noise(g, b, s, (cells, 2 * cells))                             # (B, S, S)
    light = ((field - _u(g, b, 0.55, 0.75)) / _u(g, b, 0.04, 0.2)).clamp(0, 1)
    light = light * _u(g, b, 0.4, 1.2) * _coin(g, b, p)
    tint = torch.stack([torch.ones(b, 1, 1), _u(g, b, 0.9, 1.0), _u(g, b, 0.85, 1.0)], dim=1)   # (B, 3, 1, 1)
    return (x + light[:, None] * tint).clamp(0, 1)


def illumination_field(g: torch.Generator, n: int, size: int, strength: float = 0.35) -> torch.Tensor:
    """(n, 1, P, P) smooth multiplicative gain around 1 (local shading change)."""
    return (1 + _u(g, n, 0, strength)[:, None] * 2 * (_smooth_noise(g, n, size, (2, 4))[:, None] - 0.5))


def border_mask(g: torch.Generator, n: int, size: int, outside: float = 0.65) -> torch.Tensor:
    """(n, P, P) 1 where the patch lies outside the frame: beyond one or two axis-aligned
    edges, or outside a circular field of view. About `outside` put the centre outside."""
    x, y = _grid(size)
    out_c = _coin(g, n, outside)
    def edge() -> torch.Tensor:
        d = torch.where(out_c, _u(g, n, 0.5, 0.5 * size), -_u(g, n, 0.5, 0.5 * size))   # centre's depth past it
        side = torch.randint(0, 4, (n, 1, 1), generator=g)
        coord = torch.where(side % 2 == 0, x, y) * torch.where(side < 2, 1.0, -1.0)        # coord grows outwards
        return (coord + d >= 0).float()
    mask = edge()
    mask = torch.where(_coin(g, n, 0.25), torch.maximum(mask, edge()), mask)      # a corner
    # circular field: radius R, centre outside by d
    circ = _coin(g, n, 0.3)
    R = _u(g, n, 1.0, 5.0) * size
    d = torch.where(out_c, _u(g, n, 0.5, 0.5 * size), -_u(g, n, 0.5, 0.5 * size))
    phi = _u(g, n, 0, 2 * math.pi)
    ox, oy = -(R + d) * torch.cos(phi), -(R + d) * torch.sin(phi)     # field centre, patch coords
    cmask = (torch.sqrt((x - ox) ** 2 + (y - oy) ** 2) > R).float()
    return torch.where(circ, cmask, mask)


def _gaussian_blur(img: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Per-image Gaussian blur: img (n, 3, P, P), sigma (n,) px (0 = none)."""
    n, c, h, w = img.shape
    r = torch.arange(-2, 3, dtype=torch.float32)
    k = torch.exp(-(r[None] ** 2) / (2 * sigma.clamp(min=1e-3)[:, None] ** 2))
    k = k / k.sum(1, keepdim=True)
    k = torch.where(sigma[:, None] > 0, k, (r == 0).float()[None])
    kx = k.repeat_interleave(c, 0)[:, None, None, :]                 # (n*c, 1, 1, 5)
    x = img.reshape(1, n * c, h, w)
    x = F.conv2d(F.pad(x, (2, 2, 0, 0), mode="replicate"), kx, groups=n * c)
    x = F.conv2d(F.pad(x, (0, 0, 2, 2), mode="replicate"), kx.transpose(2, 3), groups=n * c)
    return x.reshape(n, c, h, w)


def photometric(g: torch.Generator, img: torch.Tensor, strength: float = 1.0) -> torch.Tensor:
    """Label-preserving appearance change of (n, 3, P, P) in [0, 1]: gain, contrast, colour,
    gamma, bias, blur (30%) and sensor noise; `strength` scales the ranges."""
    n = img.shape[0]
    s = strength
    gain = torch.exp(_u(g, n, -0.3 * s, 0.3 * s))[:, None]
    colour = 1 + 0.06 * s * (2 * torch.rand(n, 3, 1, 1, generator=g) - 1)
    gamma = torch.exp(_u(g, n, -0.2 * s, 0.2 * s))[:, None]
    bias = _u(g, n, -0.05 * s, 0.05 * s)[:, None]
    mean = img.mean(dim=(1, 2, 3), keepdim=True)
    contrast = torch.exp(_u(g, n, -0.2 * s, 0.2 * s))[:, None]
    x = ((img - mean) * contrast + mean).clamp(0, 1) ** gamma * gain * colour + bias
    sigma = torch.where(torch.rand(n, generator=g) < 0.3, 0.4 + 0.8 * s * torch.rand(n, generator=g), torch.zeros(n))
    x = _gaussian_blur(x, sigma)
    noise = 0.03 * s * torch.rand(n, 1, 1, 1, generator=g)
    return (x + noise * torch.randn(x.shape, generator=g)).clamp(0, 1)


def _composite(img: torch.Tensor, alpha: torch.Tensor, colour: torch.Tensor) -> torch.Tensor:
    return img * (1 - alpha[:, None]) + colour * alpha[:, None]


def beside(g: torch.Generator, alpha: torch.Tensor, colour: torch.Tensor, tries: int = 8
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Occluders alpha (n, P, P), colour (n, 3, P, P) moved (whole pixels, nothing wraps
    round) to lie beside the centre, not over it: the same occluder where it stood before
    it covered the point -> (alpha, colour, moved (n,) bool: False where no shift of up to
    `tries` found such a place, those left unchanged)."""
    n, size = alpha.shape[0], alpha.shape[-1]
    c = size // 2
    out_a, out_c, moved = alpha.clone(), colour.clone(), torch.zeros(n, dtype=torch.bool)
    for i in range(n):
        for _ in range(tries):
            d = torch.randint(-size // 2, size // 2 + 1, (2,), generator=g).tolist()
            a = torch.roll(alpha[i], d, (0, 1))
            keep = torch.zeros_like(a)
            keep[max(d[0], 0):size + min(d[0], 0), max(d[1], 0):size + min(d[1], 0)] = 1
            a = a * keep
            if a[c, c] < 0.05 and a.mean() > 0.05:
                out_a[i], out_c[i], moved[i] = a, torch.roll(colour[i], d, (1, 2)), True
                break
    return out_a, out_c, moved


def _affine(g: torch.Generator, n: int, rotate_deg: float, zoom: float) -> torch.Tensor:
    """(n, 2, 2) random rotation x anisotropic scale."""
    th = math.radians(rotate_deg) * (2 * torch.rand(n, generator=g) - 1)
    s = torch.exp(math.log(zoom) * (2 * torch.rand(n, generator=g) - 1))
    an = 1 + 0.08 * (2 * torch.rand(n, generator=g) - 1)
    c, si = torch.cos(th), torch.sin(th)
    rot = torch.stack([torch.stack([c, -si], -1), torch.stack([si, c], -1)], -2)
    return rot * torch.stack([s * an, s / an], -1)[:, None, :]


def _windows(frames: list[np.ndarray], centres: torch.Tensor, half: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Crop (2*half, 2*half) windows around centres (B, 2) px from (H, W, 3) uint8 frames,
    zero-padded outside the frame -> (B, 3, 2h, 2h) float in [0, 1] and the windows' top-left
    corners (B, 2) px, so sampling a window equals sampling its frame with zero padding."""
    size = 2 * half
    out = np.zeros((len(frames), size, size, 3), np.uint8)
    corner = torch.floor(centres).long() - half + 1
    for i, (f, (x0, y0)) in enumerate(zip(frames, corner.tolist())):
        h, w = f.shape[:2]
        xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + size, w), min(y0 + size, h)
        if xb > xa and yb > ya:
            out[i, ya - y0:yb - y0, xa - x0:xb - x0] = f[ya:yb, xa:xb]
    return torch.from_numpy(out).permute(0, 3, 1, 2).float() / 255.0, corner.float()


def make_visibility_batch(bank: FrameBank, batch: int, patch: int, rng: np.random.Generator,
                          mix: OcclusionMix = OcclusionMix(), scale: float = 1.0,
                          pairs: Sequence[np.ndarray] | None = None) -> VisibilityBatch:
    """One labelled batch drawn from `bank` (frames at the classifier's working size) and
    `rng` only. `scale`: frame px between patch samples (as in `extract_patches`). `pairs`:
    per clip of the bank, real correspondences (M_i, 6) (t, x, y, t2, x2, y2;
    `train.real_pairs`): a share `mix.real` of the samples takes one, its `cur` centred
    where the point went instead of where it was (without pairs, or at `mix.real` 0, the
    batch is the one drawn before they existed)."""
    g = torch.Generator().manual_seed(int(rng.integers(2**62)))
    kind = torch.from_numpy(rng.choice(len(KINDS), size=batch, p=mix.probabilities()))
    wrong = kind == KINDS.index("wrong")
    lengths = np.array([len(c) for c in bank.clips], dtype=np.float64)
    clip_ids = rng.choice(len(bank.clips), size=batch, p=lengths / lengths.sum())
    h, w = bank.clips[0].shape[1:3]
    ref_frames, cur_frames, pts, went = [], [], [], []
    for i, is_wrong in zip(clip_ids, wrong.tolist()):
        clip = bank.clips[i]
        if pairs is not None and mix.real > 0 and len(pairs[i]) and rng.random() < mix.real:
            t, x, y, t2, x2, y2 = pairs[i][rng.integers(len(pairs[i]))]
            t, t2, p, q = int(t), int(t2), np.array([x, y]), np.array([x2, y2])
        else:
            t = int(rng.integers(len(clip)))
            t2 = t
            if rng.random() > mix.same_frame:
                t2 = int(np.clip(t + rng.choice([-1, 1]) * rng.integers(1, mix.max_gap + 1), 0, len(clip) - 1))
            for _ in range(8):   # avoid points on black (outside a circular field, masks)
                p = rng.uniform([1, 1], [w - 2, h - 2])
                if clip[t, int(p[1]), int(p[0])].max() > 12:
                    break
            q = p
        ref_frames.append(clip[t])
        if is_wrong and rng.random() < 0.3:   # hard negative from another clip's frame
            other = bank.clips[rng.integers(len(bank.clips))]
            cur_frames.append(other[rng.integers(len(other))])
        else:
            cur_frames.append(clip[t2])
        pts.append(p)
        went.append(q)
    p = torch.tensor(np.stack(pts), dtype=torch.float32)             # (B, 2) the point at the ref frame
    q = torch.tensor(np.stack(went), dtype=torch.float32)            # (B, 2) and where it is at the cur frame
    offs = patch_offsets(patch, scale)                                          # (P, P, 2)

    # current patch: same point, small affine warp + tracking jitter (or a far location)
    A = _affine(g, batch, mix.rotate, mix.zoom)
    jitter = (mix.jitter * torch.randn(batch, 2, generator=g)).clamp(-2.5 * mix.jitter, 2.5 * mix.jitter) * scale
    centre = q + jitter
    if wrong.any():
        nw = int(wrong.sum())
        far = torch.tensor(rng.uniform([0, 0], [w - 1, h - 1], size=(nw, 2)), dtype=torch.float32)
        d = far - q[wrong]
        mind = max(0.5 * patch * scale, 6.0 * scale)
        short = d.norm(dim=1) < mind
        d[short] = d[short] / d[short].norm(dim=1, keepdim=True).clamp(min=1e-3) * mind
        if mix.near > 0:   # drawn only then, so that a mix without them gives the batches it gave
            near = torch.rand(nw, generator=g) < mix.near
            angle = 2 * math.pi * torch.rand(nw, generator=g)
            dist = patch * scale * (0.5 + torch.rand(nw, generator=g))
            d = torch.where(near[:, None], torch.stack([angle.cos(), angle.sin()], 1) * dist[:, None], d)
        centre[wrong] = (q[wrong] + d).clamp(torch.tensor([0.0, 0.0]), torch.tensor([w - 1.0, h - 1.0]))
    on = torch.zeros(batch, dtype=torch.bool)
    if mix.on > 0:   # drawn only then (see `near`)
        on = (kind == KINDS.index("clean")) & (torch.rand(batch, generator=g) < mix.on)
        away = on & (torch.rand(batch, generator=g) < 0.5)     # carried over other tissue
        centre[away] = torch.rand(int(away.sum()), 2, generator=g) * torch.tensor([w - 1.0, h - 1.0])
    half = int(math.ceil(0.5 * patch * scale * mix.zoom * 1.1 * math.sqrt(2))) + 3
    win, corner = _windows(ref_frames, p, half)
    ref = pixel_grid_sample(win, p[:, None, None] - corner[:, None, None] + offs)          # (B, 3, P, P)
    warp = torch.einsum("bij,pqj->bpqi", A, offs)
    if mix.elastic > 0:   # smooth displacement, zero at the centre (the point stays put)
        field = torch.stack([_smooth_noise(g, batch, patch, (3,)), _smooth_noise(g, batch, patch, (3,))], -1) - 0.5
        field = field - field[:, patch // 2, patch // 2][:, None, None]
        amp = mix.elastic * scale * torch.rand(batch, 1, 1, 1, generator=g)
        warp = warp + 2 * amp * field
    win, corner = _windows(cur_frames, centre, half + int(math.ceil(2 * mix.elastic * scale)))
    cur = pixel_grid_sample(win, centre[:, None, None] - corner[:, None, None] + warp)

    alpha = torch.zeros(batch, patch, patch)
    # label-preserving nuisances (any kind): shadows, light smoke, small spots, on ref too
    sel = torch.rand(batch, generator=g) < 0.15
    if sel.any():
        n = int(sel.sum())
        _, _, shadow = instrument_layer(g, n, patch, cover=0.0)
        cur[sel] = cur[sel] * (1 - shadow[:, None])
    sel = torch.rand(batch, generator=g) < 0.15
    if sel.any():
        a, col = smoke_layer(g, int(sel.sum()), patch, dense=False)
        cur[sel] = _composite(cur[sel], a, col)
    for img, share in ((ref, 0.3), (cur, 0.4)):   # highlights come and go, centre included
        sel = torch.rand(batch, generator=g) < share
        if sel.any():
            a, col = specular_pattern(g, int(sel.sum()), patch)
            img[sel] = _composite(img[sel], a, col)
    sel = torch.rand(batch, generator=g) < 0.5
    if sel.any():
        cur[sel] = cur[sel] * illumination_field(g, int(sel.sum()), patch)
    sel = torch.rand(batch, generator=g) < 0.08
    if sel.any():   # an instrument near (not over) the reference point
        a, col, _ = instrument_layer(g, int(sel.sum()), patch, cover=0.0)
        a = a * (a[:, patch // 2, patch // 2] < 0.05)[:, None, None]
        ref[sel] = _composite(ref[sel], a, col)

    for name in ("instrument", "smoke", "glare"):
        sel = kind == KINDS.index(name)
        if not sel.any():
            continue
        n = int(sel.sum())
        if name == "instrument":
            a, col, shadow = instrument_layer(g, n, patch)
            cur[sel] = _composite(cur[sel] * (1 - shadow[:, None]), a, col)
            if mix.beside > 0:   # drawn only then (see `near`)
                s = torch.rand(n, generator=g) < mix.beside
                ba, bc, moved = beside(g, a[s], col[s])
                at = torch.nonzero(sel).flatten()[s][moved]
                ref[at] = _composite(ref[at], ba[moved], bc[moved])
        elif name == "smoke":
            a, col = smoke_layer(g, n, patch, dense=True)
            cur[sel] = _composite(cur[sel], a, col)
        else:
            a, col = glare_layer(g, n, patch)
            cur[sel] = _composite(cur[sel], a, col)
        alpha[sel] = a

    if on.any():   # the point is on the instrument: it covers the centre of both (alpha stays 0)
        a, col, shadow = instrument_layer(g, int(on.sum()), patch, cover=1.0)
        a = a * (a[:, patch // 2, patch // 2] > 0.5)[:, None, None]      # a near miss would not be "on"
        ref[on] = _composite(ref[on] * (1 - shadow[:, None]), a, col)
        d = torch.randint(-2, 3, (2,), generator=g).tolist()
        cur[on] = _composite(cur[on] * (1 - shadow[:, None]), torch.roll(a, d, (1, 2)), torch.roll(col, d, (2, 3)))

    ref = photometric(g, ref, strength=0.5)
    cur = photometric(g, cur, strength=1.0)

    sel = kind == KINDS.index("border")
    if sel.any():   # last: outside the frame is exactly black, as extract_patches gives
        m = border_mask(g, int(sel.sum()), patch)
        cur[sel] = cur[sel] * (1 - m[:, None])
        alpha[sel] = m
    alpha[wrong] = 1.0
    c = patch // 2
    label = (alpha[:, c, c] <= 0.5).float()
    return VisibilityBatch(ref.contiguous(), cur.contiguous(), label, kind, alpha)
