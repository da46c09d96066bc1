"""Stereo calibration: readers (STIR `calib.json`, SurgT `calibration.yaml`), rectification
and triangulation.

Conventions (OpenCV's). A 3-D point X_l (mm) in the left camera frame is X_r = R X_l + T
in the right camera frame; for a horizontal pair with the right camera on the right,
T is about (-baseline, 0, 0). Pixel centres sit at integer coordinates. A rectified pair
has both views on the same rows: a left pixel (x, y) sees the point whose right pixel is
(x - d, y), with disparity d = (x - cx_left) - (x_r - cx_right) > 0 px, and depth
Z = f * baseline / d mm.

Files:

* STIR `calib.json` (what STIRLoader reads): `leftcameramat`, `rightcameramat` (3x3),
  `leftdistortioncoeffs`, `rightdistortioncoeffs` (lists), `rotation` (3x3, or a Rodrigues
  3-vector), `translation` (3, in METRES, STIRLoader's baseline_mm = translation[0] * 1000).
  Optional `width`, `height` (checked against the video when present). The videos of STIR
  are already rectified; a file whose rotation, distortion or intrinsics say otherwise is
  rectified here with OpenCV (`stereoRectify`, `remap`).
* The synthetic generator's older `calib.json` (`K_left`, `K_right`, `baseline_mm`,
  `rectified`: true) is read too.
* SurgT `calibration.yaml` (OpenCV FileStorage): M1, M2, D1, D2, R, T (T in mm).

Bad or inconsistent calibration raises `InputError` with one line.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import cv2
import numpy as np

from s3tracker.errors import InputError

__all__ = ["StereoCalibration", "Rectification", "read_stir_calibration", "stir_calibration",
           "surgt_calibration", "triangulate", "project", "STIR_KEYS"]

STIR_KEYS = ("leftcameramat", "rightcameramat", "leftdistortioncoeffs", "rightdistortioncoeffs", "rotation",
             "translation")
_TOL = 1e-6


def _matrix(src: str, name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{src}: '{name}' must be numbers of shape {shape}") from None
    if a.size != int(np.prod(shape)):
        raise InputError(f"{src}: '{name}' must have shape {shape}, found {a.shape}")
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{src}: '{name}' holds NaN or inf")
    return a


def _distortion(src: str, name: str, value) -> np.ndarray:
    try:
        a = np.asarray(value if value is not None else [], dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise InputError(f"{src}: '{name}' must be a list of numbers") from None
    if a.size not in (0, 4, 5, 8, 12, 14):
        raise InputError(f"{src}: '{name}' must hold 4, 5, 8, 12 or 14 coefficients, found {a.size}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{src}: '{name}' holds NaN or inf")
    return np.pad(a, (0, 5 - a.size)) if a.size < 5 else a


def _rotation(src: str, name: str, value) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{src}: '{name}' must be a 3x3 rotation matrix or a Rodrigues 3-vector") from None
    if a.size == 3:
        r, _ = cv2.Rodrigues(_matrix(src, name, a, (3,)))
        return r
    r = _matrix(src, name, value, (3, 3))
    if np.abs(r @ r.T - np.eye(3)).max() > 1e-3 or np.linalg.det(r) < 0:
        raise InputError(f"{src}: '{name}' is not a rotation (not orthonormal with determinant +1)")
    return r


@dataclass(frozen=True)
class StereoCalibration:
    """A calibrated stereo pair. K1, K2 (3, 3) intrinsics px; D1, D2 (5+,) distortion;
    R (3, 3), T (3,) mm: X_r = R X_l + T; width, height: the view size the calibration was
    made for (None when the file does not say); source: the file, for messages."""

    K1: np.ndarray
    K2: np.ndarray
    D1: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    width: int | None = None
    height: int | None = None
    source: str = "calibration"

    def __post_init__(self) -> None:
        src = self.source
        for name, k in (("left intrinsics", self.K1), ("right intrinsics", self.K2)):
            if k[0, 0] <= 0 or k[1, 1] <= 0 or np.abs(k[2] - [0, 0, 1]).max() > _TOL or abs(k[1, 0]) > _TOL:
                raise InputError(f"{src}: {name} are not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                                 "with positive focal lengths")
        if self.width is not None and self.height is not None:
            for name, k in (("left", self.K1), ("right", self.K2)):
                if not (0 <= k[0, 2] <= self.width - 1 and 0 <= k[1, 2] <= self.height - 1):
                    raise InputError(f"{src}: the {name} principal point ({k[0, 2]:g}, {k[1, 2]:g}) lies outside "
                                     f"the {self.width}x{self.height} image")
        b = float(np.linalg.norm(self.T))
        if not 0.1 <= b <= 500.0:
            raise InputError(f"{src}: baseline {b:g} mm is implausible (expected 0.1-500 mm; check the units)")
        if abs(self.T[0]) < max(abs(self.T[1]), abs(self.T[2])):
            raise InputError(f"{src}: the cameras are not side by side (translation {self.T.round(4).tolist()} mm "
                             "is not mostly along x); only horizontal stereo pairs are supported")
        if self.T[0] > 0:
            raise InputError(f"{src}: translation x is positive ({self.T[0]:g} mm): the right camera would be on the "
                             "left (OpenCV convention X_r = R X_l + T; are the views swapped?)")

    @property
    def baseline_mm(self) -> float:
        """Distance between the camera centres, mm."""
        return float(np.linalg.norm(self.T))

    @property
    def is_rectified(self) -> bool:
        """True when the views are already row-aligned: R = I, no distortion, T along x, equal
        focal lengths and principal rows (the principal columns may differ: STIR's pad)."""
        k1, k2 = self.K1, self.K2
        return bool(np.abs(self.R - np.eye(3)).max() < 1e-9 and not self.D1.any() and not self.D2.any()
                    and abs(self.T[1]) < 1e-9 and abs(self.T[2]) < 1e-9
                    and np.allclose([k1[0, 0], k1[1, 1], k1[1, 2], k1[0, 1]], [k2[0, 0], k2[1, 1], k2[1, 2], k2[0, 1]],
                                    rtol=1e-9, atol=1e-9) and abs(k1[0, 1]) < 1e-9)

    def check_size(self, width: int, height: int) -> None:
        """`InputError` if the calibration was made for another view size."""
        if self.width is not None and self.height is not None and (self.width, self.height) != (width, height):
            raise InputError(f"{self.source}: calibration is for {self.width}x{self.height} views, but the video's "
                             f"views are {width}x{height}")

    def rectification(self, width: int, height: int) -> "Rectification":
        """The rectification of views of width x height px (identity when `is_rectified`;
        else OpenCV's stereoRectify with zero disparity at infinity and alpha 0, as SurgT)."""
        self.check_size(width, height)
        if self.is_rectified:
            return Rectification(width, height, float(self.K1[0, 0]), float(self.K1[1, 1]), float(self.K1[0, 2]),
                                 float(self.K2[0, 2]), float(self.K1[1, 2]), self.baseline_mm, np.eye(3), np.eye(3),
                                 None, self)
        try:
            r1, r2, p1, p2, *_ = cv2.stereoRectify(self.K1, self.D1, self.K2, self.D2, (width, height), self.R,
                                                   self.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
            m1 = cv2.initUndistortRectifyMap(self.K1, self.D1, r1, p1, (width, height), cv2.CV_32FC1)
            m2 = cv2.initUndistortRectifyMap(self.K2, self.D2, r2, p2, (width, height), cv2.CV_32FC1)
        except cv2.error:
            raise InputError(f"{self.source}: calibration cannot rectify the views (OpenCV rejected it)") from None
        if not (np.all(np.isfinite(p1)) and np.all(np.isfinite(p2)) and p1[0, 0] > 0 and p2[0, 3] < 0):
            raise InputError(f"{self.source}: rectification from this calibration is degenerate")
        return Rectification(width, height, float(p1[0, 0]), float(p1[1, 1]), float(p1[0, 2]), float(p2[0, 2]),
                             float(p1[1, 2]), -float(p2[0, 3]) / float(p2[0, 0]), r1, r2, (m1, m2), self)

    def to_stir_json(self) -> dict:
        """This calibration as STIR's calib.json object (translation in metres)."""
        out = {"leftcameramat": self.K1.tolist(), "rightcameramat": self.K2.tolist(),
               "leftdistortioncoeffs": self.D1.tolist(), "rightdistortioncoeffs": self.D2.tolist(),
               "rotation": self.R.tolist(), "translation": (self.T / 1000.0).tolist()}
        if self.width is not None and self.height is not None:
            out.update(width=self.width, height=self.height)
        return out


@dataclass(frozen=True, eq=False)
class Rectification:
    """Row-aligned views of a `StereoCalibration`. f, fy px and cx_left, cx_right, cy px: the
    rectified intrinsics; baseline_mm; R1, R2 (3, 3) the rotations from each original camera
    frame to its rectified one; maps: ((map1x, map1y), (map2x, map2y)) float32 (H, W) for
    cv2.remap, None when the input is rectified already (identity)."""

    width: int
    height: int
    f: float
    fy: float
    cx_left: float
    cx_right: float
    cy: float
    baseline_mm: float
    R1: np.ndarray
    R2: np.ndarray
    maps: tuple | None
    calibration: StereoCalibration

    @property
    def identity(self) -> bool:
        return self.maps is None

    @property
    def pad(self) -> float:
        """cx_right - cx_left px (STIRLoader's disparitypad)."""
        return self.cx_right - self.cx_left

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frames (H, W, 3) -> the rectified pair (bilinear remap; the frames themselves when
        already rectified)."""
        if self.maps is None:
            return left, right
        (m1x, m1y), (m2x, m2y) = self.maps
        return (cv2.remap(left, m1x, m1y, cv2.INTER_LINEAR), cv2.remap(right, m2x, m2y, cv2.INTER_LINEAR))

    def _to_rect(self, xy: np.ndarray, k: np.ndarray, d: np.ndarray, r: np.ndarray, cx: float) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if self.maps is None or len(xy) == 0:
            return xy.copy()
        p = np.array([[self.f, 0, cx], [0, self.fy, self.cy], [0, 0, 1.0]])
        return cv2.undistortPoints(xy.reshape(-1, 1, 2), k, d, R=r, P=p).reshape(-1, 2)

    def _from_rect(self, xy: np.ndarray, k: np.ndarray, d: np.ndarray, r: np.ndarray, cx: float) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if self.maps is None or len(xy) == 0:
            return xy.copy()
        ok = np.isfinite(xy).all(1)
        rays = np.stack([(xy[:, 0] - cx) / self.f, (xy[:, 1] - self.cy) / self.fy, np.ones(len(xy))], 1)
        rays = np.where(ok[:, None], rays, 0.0) @ r            # rectified -> original camera frame (r^T ray)
        rays[~ok] = [0, 0, 1]
        out, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, d)
        out = out.reshape(-1, 2)
        out[~ok] = np.nan
        return out

    def _side(self, right: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        c = self.calibration
        return (c.K2, c.D2, self.R2, self.cx_right) if right else (c.K1, c.D1, self.R1, self.cx_left)

    def left_to_rectified(self, xy: np.ndarray) -> np.ndarray:
        """Original left pixels (N, 2) -> rectified left pixels (N, 2) float64."""
        return self._to_rect(xy, *self._side(False))

    def right_to_rectified(self, xy: np.ndarray) -> np.ndarray:
        """Original right pixels (N, 2) -> rectified right pixels (N, 2) float64."""
        return self._to_rect(xy, *self._side(True))

    def rectified_to_left(self, xy: np.ndarray) -> np.ndarray:
        """Rectified left pixels (N, 2) -> original left pixels (N, 2) float64 (NaN stays NaN)."""
        return self._from_rect(xy, *self._side(False))

    def rectified_to_right(self, xy: np.ndarray) -> np.ndarray:
        """Rectified right pixels (N, 2) -> original right pixels (N, 2) float64 (NaN stays NaN)."""
        return self._from_rect(xy, *self._side(True))

    def disparity(self, x_left: np.ndarray, x_right: np.ndarray) -> np.ndarray:
        """Rectified columns -> disparity px, (x_l - cx_l) - (x_r - cx_r)."""
        return np.asarray(x_left, np.float64) - np.asarray(x_right, np.float64) + self.pad

    def triangulate(self, xy_left: np.ndarray, disparity: np.ndarray) -> np.ndarray:
        """Rectified left pixels (N, 2) and disparities (N,) px -> (N, 3) float64 mm in the
        ORIGINAL left camera frame; NaN where the disparity is not positive and finite."""
        xy = np.asarray(xy_left, np.float64).reshape(-1, 2)
        d = np.asarray(disparity, np.float64).reshape(-1)
        good = np.isfinite(d) & (d > 0) & np.isfinite(xy).all(1)
        z = np.where(good, self.f * self.baseline_mm / np.where(good, d, 1.0), np.nan)
        pts = np.stack([(xy[:, 0] - self.cx_left) * z / self.f, (xy[:, 1] - self.cy) * z / self.fy, z], 1)
        return pts @ self.R1 if not self.identity else pts      # R1^T p, as rows

    def depth_to_disparity(self, z_mm: np.ndarray) -> np.ndarray:
        """Depth (mm, rectified frame) -> disparity px."""
        return self.f * self.baseline_mm / np.asarray(z_mm, np.float64)


def triangulate(rect: Rectification, xy_left: np.ndarray, xy_right: np.ndarray) -> np.ndarray:
    """Rectified left and right pixels (N, 2) of the same points -> (N, 3) float64 mm in
    the original left camera frame (NaN where the disparity is not positive)."""
    xl, xr = np.asarray(xy_left, np.float64).reshape(-1, 2), np.asarray(xy_right, np.float64).reshape(-1, 2)
    return rect.triangulate(xl, rect.disparity(xl[:, 0], xr[:, 0]))


def project(rect: Rectification, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (N, 3) mm in the original left camera frame -> rectified (left (N, 2),
    right (N, 2)) pixels (the inverse of `triangulate`)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    p = p @ rect.R1.T if not rect.identity else p
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    left = np.stack([rect.f * x + rect.cx_left, rect.fy * y + rect.cy], 1)
    right = left - np.stack([rect.f * rect.baseline_mm / p[:, 2] - rect.pad, np.zeros(len(p))], 1)
    return left, right


def _size(src: str, obj: Mapping) -> tuple[int | None, int | None]:
    w, h = obj.get("width"), obj.get("height")
    if w is None and h is None:
        return None, None
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h)):
        raise InputError(f"{src}: 'width' and 'height' must both be positive integers")
    return int(w), int(h)


def stir_calibration(obj: Mapping, source: str = "calib.json") -> StereoCalibration:
    """A parsed STIR calib.json object -> `StereoCalibration` (also the generator's older
    format with K_left, K_right, baseline_mm and rectified: true)."""
    if not isinstance(obj, Mapping):
        raise InputError(f"{source}: calibration must be a JSON object")
    width, height = _size(source, obj)
    if "leftcameramat" not in obj and "K_left" in obj:          # the generator's older format
        missing = [k for k in ("K_left", "K_right", "baseline_mm") if k not in obj]
        if missing:
            raise InputError(f"{source}: calibration lacks {', '.join(missing)}")
        if obj.get("rectified") is not True:
            raise InputError(f"{source}: a K_left/K_right calibration must be rectified (\"rectified\": true)")
        b = obj["baseline_mm"]
        if isinstance(b, bool) or not isinstance(b, (int, float)):
            raise InputError(f"{source}: 'baseline_mm' must be a number")
        return StereoCalibration(_matrix(source, "K_left", obj["K_left"], (3, 3)),
                                 _matrix(source, "K_right", obj["K_right"], (3, 3)), np.zeros(5), np.zeros(5),
                                 np.eye(3), np.array([-float(b), 0.0, 0.0]), width, height, source)
    missing = [k for k in STIR_KEYS if k not in obj]
    if missing:
        raise InputError(f"{source}: calibration lacks {', '.join(missing)} (STIR's calib.json keys: "
                         f"{', '.join(STIR_KEYS)})")
    t = _matrix(source, "translation", obj["translation"], (3,)) * 1000.0
    return StereoCalibration(_matrix(source, "leftcameramat", obj["leftcameramat"], (3, 3)),
                             _matrix(source, "rightcameramat", obj["rightcameramat"], (3, 3)),
                             _distortion(source, "leftdistortioncoeffs", obj["leftdistortioncoeffs"]),
                             _distortion(source, "rightdistortioncoeffs", obj["rightdistortioncoeffs"]),
                             _rotation(source, "rotation", obj["rotation"]), t, width, height, source)


def read_stir_calibration(path: str | os.PathLike) -> StereoCalibration:
    """Read a STIR calib.json -> `StereoCalibration`; `InputError` (one line) if missing,
    unreadable, incomplete or inconsistent."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"missing calibration file: {path}")
    try:
        obj = json.loads(path.read_bytes().decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise InputError(f"cannot parse calibration file (invalid JSON): {path}") from None
    return stir_calibration(obj, str(path))


def surgt_calibration(cal: Mapping[str, np.ndarray], source: str = "calibration.yaml",
                      width: int | None = None, height: int | None = None) -> StereoCalibration:
    """SurgT's calibration matrices {M1, M2, D1, D2, R, T (mm)} -> `StereoCalibration`."""
    missing = [k for k in ("M1", "M2", "D1", "D2", "R", "T") if k not in cal]
    if missing:
        raise InputError(f"{source}: calibration lacks {', '.join(missing)}")
    return StereoCalibration(_matrix(source, "M1", cal["M1"], (3, 3)), _matrix(source, "M2", cal["M2"], (3, 3)),
                             _distortion(source, "D1", cal["D1"]), _distortion(source, "D2", cal["D2"]),
                             _rotation(source, "R", cal["R"]), _matrix(source, "T", cal["T"], (3,)),
                             width, height, source)
