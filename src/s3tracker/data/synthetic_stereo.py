"""Stereo scene of the synthetic benchmark (`make-data --stereo`): tissue with a real depth.

The left view is the 2-D scene of `s3tracker.data.synthetic_scene` unchanged (image->tissue
map M_t, exact tracks p_t). `StereoScene` gives every tissue point u a depth in the left
camera frame,

    Z_t(u) = (z0 + sum_k a_k cos(2 pi k_k . u / W + phi_k) + b(t) g(u)) * zoom(0) / zoom(t)   [mm]

a smooth surface (a few mm of relief at a 70-100 mm working distance) that moves with the
tissue, breathes (b(t) g(u): a broad bump rising and falling a few mm) and comes closer as
the camera zooms in. The cameras are rectified pinholes with focal f = 0.85 W px,
principal point ((W - 1) / 2, (H - 1) / 2) and the right camera `baseline_mm` to the
right: a left pixel p at depth Z is seen in the right view at p - (f B / Z, 0). The right
view is rendered by solving x_l = x_r + f B / Z_t(M_t(x_l, y)) per right pixel (fixed-point
iterations; the disparity's slope is far below 1, so the map is one-to-one and the
surface never hides itself). Instruments sit at their own depth (a fraction of z0), so they
shift by their own, larger disparity and occlude the tissue differently in each view.
Ground truth at the points is analytic: `points_3d`, `right_of`, `visible_right`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from s3tracker.data.synthetic_scene import FPS, NUISANCES, Instrument, Scene, _osc, _osc_value

_F32 = np.float32
_ITERATIONS = 8


class StereoScene(Scene):
    """A `Scene` with depth (mm) and a geometric right view. Extra attributes: baseline_mm,
    z0 (mm), focal, cx, cy (px). Geometry depends on the seed only (its own random stream:
    the 2-D motion, texture and instruments are those of `Scene` with the same seed)."""

    def __init__(self, seed: int, frames: int, width: int, height: int, nuisances=NUISANCES):
        geo = np.random.default_rng([int(seed), 31])
        self._b = float(geo.uniform(3.5, 4.2))
        self._z0 = float(geo.uniform(70.0, 100.0))
        n = 3
        self._amp = geo.uniform(1.5, 3.5, n) * geo.choice([-1, 1], n)
        ang = geo.uniform(0, 2 * math.pi, n)
        cyc = geo.uniform(0.4, 1.6, n)                                  # cycles per frame width
        self._k = np.stack([np.cos(ang) * cyc, np.sin(ang) * cyc], 1)
        self._phi = geo.uniform(0, 2 * math.pi, n)
        self._breath = _osc(geo, 1, (1.0, 2.5), (0.18, 0.33))
        self._bc = geo.uniform(0.2, 0.8, 2)                              # bump centre, canvas widths
        self._bs = float(geo.uniform(0.3, 0.6))                          # bump sigma, canvas widths
        self._inst_ratio = float(geo.uniform(0.5, 0.7))
        super().__init__(seed, frames, width, height, nuisances)
        self.baseline_mm, self.depth_mm = self._b, self._z0
        self.cx, self.cy = (self.W - 1) / 2, (self.H - 1) / 2

    # -- geometry -----------------------------------------------------------------------
    def _zoom_ratio(self, t: int) -> float:
        return self.cam.zoom(t) / self.cam.zoom(0)

    def _z_min(self) -> float:
        """A lower bound of the depth over the clip, mm."""
        return (self._z0 - np.abs(self._amp).sum() - 2 * np.abs(self._breath[:, 0]).sum()) / max(
            self._zoom_ratio(t) for t in range(self.T))

    def _right_pad(self) -> int:
        return int(math.ceil(self.focal * self._b / self._z_min())) + 2

    def _depth(self, t: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Depth (mm) of tissue canvas points u, v (arrays of one shape) at frame t."""
        w = _F32(self.W) if u.dtype == _F32 else float(self.W)
        su, sv = u / w, v / w
        z = np.full(u.shape, self._z0, u.dtype)
        for (kx, ky), a, ph in zip(self._k, self._amp, self._phi):
            z += a * np.cos((2 * math.pi * kx) * su + (2 * math.pi * ky) * sv + ph)
        b = _osc_value(self._breath, t / FPS)
        if b:                                     # the bump is centred over the frame at t = 0
            cu = (self.offset[0] + self._bc[0] * self.W) / self.W
            cv = (self.offset[1] + self._bc[1] * self.H) / self.W
            z += b * np.exp(-((su - cu) ** 2 + (sv - cv) ** 2) / (2 * self._bs ** 2))
        return z / self._zoom_ratio(t)

    def depth(self, t: int, xy: np.ndarray) -> np.ndarray:
        """Depth (N,) float64 mm of the tissue seen at left pixels xy (N, 2) at frame t."""
        uv = self.tissue_map(t, xy)
        return self._depth(t, uv[:, 0], uv[:, 1])

    def points_3d(self, t: int, xy: np.ndarray) -> np.ndarray:
        """Left pixels (N, 2) at frame t -> the tissue points there, (N, 3) float64 mm in the
        left camera frame."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        z = self.depth(t, xy)
        return np.stack([(xy[:, 0] - self.cx) * z / self.focal, (xy[:, 1] - self.cy) * z / self.focal, z], 1)

    def right_of(self, t: int, xy: np.ndarray) -> np.ndarray:
        """Left pixels (N, 2) -> right-view pixels (N, 2) float64 of the same tissue points."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return np.stack([xy[:, 0] - self.focal * self._b / self.depth(t, xy), xy[:, 1]], 1)

    def left_to_right(self, t: int, xy: np.ndarray) -> np.ndarray:
        return self.right_of(t, xy)

    def instrument_disparity(self, t: int) -> float:
        """Disparity (px) of the instruments, which sit at `inst ratio` x z0 (moving with the camera)."""
        return self.focal * self._b * self._zoom_ratio(t) / (self._inst_ratio * self._z0)

    def occluded_right(self, t: int, xy_right: np.ndarray) -> np.ndarray:
        """Whether the rounded right-view pixel of each point (N, 2) is covered by an instrument."""
        r = np.floor(np.asarray(xy_right, np.float64) + 0.5).astype(_F32)
        occ = np.zeros(len(r), bool)
        shift = _F32(self.instrument_disparity(t))
        for pose in self.instrument_poses(t):
            occ |= Instrument.alpha(pose, r[:, 0] + shift, r[:, 1]) > 0.5
        return occ

    def disparity(self, t: int) -> np.ndarray:
        """Right-view disparity (H, W) float32 px: right pixel p sees left pixel p + (d, 0)."""
        u, v = self.grid_maps(t)
        return self._right_source(t, u, v) - self.xs[None, :]

    def _right_source(self, t: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Left column x_l (H, W) float32 seen by each right pixel, from the left maps (H, W + pad)."""
        dl = _F32(self.focal * self._b) / self._depth(t, u, v)          # left-view disparity, extended grid
        xl = self.xs[None, :] + dl[:, :self.W]
        for _ in range(_ITERATIONS):
            xl = self.xs[None, :] + cv2.remap(dl, xl, self.ygrid, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return xl

    def render(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame t -> left, right (H, W, 3) uint8 RGB and the left instrument alpha (H, W)."""
        u, v = self.grid_maps(t)
        W = self.W
        left, alpha = self._view(t, u[:, :W], v[:, :W], 0.0, 0)
        xl = self._right_source(t, u, v)
        ur = cv2.remap(u, xl, self.ygrid, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        vr = cv2.remap(v, xl, self.ygrid, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        right, _ = self._view(t, ur, vr, self.instrument_disparity(t), 1)
        return left, right, alpha
