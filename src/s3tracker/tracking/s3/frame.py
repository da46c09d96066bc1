"""What the s3 tracker's stages read of one frame, and the networks that read it.

A `Frame` holds the working-size image (the coarse network's and the classifier's input),
the low-passed full-resolution frame (the fine stage's), the grey image (the Lucas-Kanade
polish's) and a lazy coarse `Encoding`; `LazyPair` runs the pair transformer on two
encodings only when a stage asks for the coarse match. `Geometry` is the video's scales.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
import torch

from s3tracker.model.network import S3Net
from s3tracker.tracking.base import SectionTimer
from s3tracker.tracking.classical import to_gray


class Networks(NamedTuple):
    """The tracker's networks: the coarse `S3Net`, the fine stage (`FineMatcher`), the
    visibility classifier that steers recovery and the one of the reported flag (`reporter`;
    None: the same classifier) (each None where the options turn it off), on `device`."""

    model: S3Net
    fine: object | None
    classifier: object | None
    device: torch.device
    reporter: object | None = None


@dataclass(frozen=True)
class Geometry:
    """The video's scales: width, height (px); work_scale (working-resolution px per video
    px, at most 1: a video smaller than the working size is measured in its own pixels);
    sample_px (video px between the fine stage's samples, a coarse node's without it);
    stride (working px per coarse node)."""

    width: int
    height: int
    work_scale: float
    sample_px: float
    stride: int

    @classmethod
    def of(cls, nets: Networks, height: int, width: int) -> "Geometry":
        config = nets.model.config
        work_scale = min(1.0, config.image_size[1] / width)
        sample_px = nets.fine.step(width) if nets.fine is not None else config.stride / work_scale
        return cls(width, height, work_scale, sample_px, config.stride)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) px."""
        return self.width, self.height


class Encoding:
    """A frame's coarse encoding (1, d, h, w), computed on first use from its working-size
    image (1, 3, h, w): with the velocity guess, a frame whose points all have neighbours
    needs none."""

    def __init__(self, model: S3Net, image: torch.Tensor, timer: SectionTimer):
        self.model, self.image, self.timer, self._value = model, image, timer, None

    @torch.inference_mode()
    def get(self) -> torch.Tensor:
        if self._value is None:
            with self.timer("encoder"):
                self._value = self.model.encode(self.image)
        return self._value


class LazyPair:
    """The pair transformer's output for two `Encoding`s, computed on first call."""

    def __init__(self, model: S3Net, e0: Encoding, e1: Encoding, timer: SectionTimer, section: str):
        self.model, self.e0, self.e1, self.timer, self.section, self._value = model, e0, e1, timer, section, None

    @torch.inference_mode()
    def __call__(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._value is None:
            g0, g1 = self.e0.get(), self.e1.get()
            with self.timer(self.section):
                self._value = self.model.pair(g0, g1)
        return self._value


class Frame(NamedTuple):
    """One frame as the stages read it: image (1, 3, h, w) working size, [0, 1]; full
    (1, 3, H, W) [0, 1], low-passed (None without a fine stage); gray (H, W) uint8; enc its
    lazy coarse encoding."""

    image: torch.Tensor
    full: torch.Tensor | None
    gray: np.ndarray
    enc: Encoding


@torch.inference_mode()
def read_frame(frame: np.ndarray, nets: Networks, geo: Geometry, antialias: float, timer: SectionTimer) -> Frame:
    """frame (H, W, 3) uint8 RGB -> `Frame`."""
    h, w = nets.model.config.image_size
    with timer("resize"):
        small = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
        image = torch.from_numpy(small).to(nets.device).permute(2, 0, 1)[None].float().div_(255.0)
        full = None
        if nets.fine is not None:
            low = torch.from_numpy(low_pass(frame, geo.sample_px, antialias)).to(nets.device)
            full = low.permute(2, 0, 1)[None].float().div_(255.0)     # in place: one float frame, not two
    return Frame(image, full, to_gray(frame), Encoding(nets.model, image, timer))


def low_pass(frame: np.ndarray, step: float, antialias: float) -> np.ndarray:
    """The frame (H, W, 3) uint8 the fine stage samples every `step` video px: Gaussian-blurred
    with sigma = `antialias` x sqrt(step^2 - 1) px where step > 1, so that detail (and
    compression artefacts) finer than its samples does not alias into them; unchanged at
    step <= 1 (videos at most the fine width wide, as in training) or antialias 0."""
    if antialias <= 0 or step <= 1:
        return frame
    return cv2.GaussianBlur(frame, (0, 0), antialias * float(np.sqrt(step * step - 1)))
