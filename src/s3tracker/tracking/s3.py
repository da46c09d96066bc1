"""Tracker `s3`: the S3-Tracker network behind the tracker interface.

Streaming: every frame is resized to the model's working size and encoded once; each new
frame forms a pair with the previous one, and every point moves by the soft-argmax of its
transition row (its feature, bilinearly sampled at its position in the previous frame,
against every location of the new frame), restricted to a window around the row's argmax.
Positions are read back at the video's full resolution. Points outside the frame are
reported as hidden; otherwise every point is visible.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import torch

from s3tracker.errors import InputError
from s3tracker.model.checkpoint import load_model
from s3tracker.model.matching import affinity_logits, windowed_soft_argmax
from s3tracker.model.network import S3Net
from s3tracker.tracking.base import OnlineSession, Tracker, inside

DEFAULT_CHECKPOINT = "s3_small.safetensors"


def default_checkpoint() -> Path:
    """The checkpoint shipped in the package (trained by the README's recipe)."""
    path = Path(str(resources.files("s3tracker") / "weights" / DEFAULT_CHECKPOINT))
    if not path.is_file():
        raise InputError(f"the default checkpoint is missing from the installation: {path}")
    return path


class S3Tracker(Tracker):
    name = "s3"

    def __init__(self, checkpoint: str | Path | None = None, device: str = "cpu", radius: int = 2,
                 model: S3Net | None = None):
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise InputError("--device cuda asked for, but torch sees no CUDA device")
        self.device = torch.device(device)
        self.model = model.eval() if model is not None else load_model(checkpoint or default_checkpoint(), self.device)
        self.radius = radius

    @classmethod
    def load(cls, checkpoint: str | Path | None = None, device: str = "cpu") -> "S3Tracker":
        return cls(checkpoint, device)

    def flow_at(self, g0: torch.Tensor, g1: torch.Tensor, xy: np.ndarray, width: int, height: int) -> np.ndarray:
        """Displacement (n, 2) float32 pixels of points xy (n, 2) (pixels of a width x height
        frame) from the pair features g0 -> g1 (1, d, h, w): the random-walk flow of the four
        nodes around each point (windowed soft-argmax of their rows), bilinearly interpolated,
        so only 4n rows of the transition matrix are computed."""
        _, d, h, w = g0.shape
        gx = np.clip((xy[:, 0] + 0.5) * w / width - 0.5, 0, w - 1)      # feature-grid coordinates
        gy = np.clip((xy[:, 1] + 0.5) * h / height - 0.5, 0, h - 1)
        x0 = np.minimum(np.floor(gx), w - 2).astype(np.int64)
        y0 = np.minimum(np.floor(gy), h - 2).astype(np.int64)
        fx, fy = gx - x0, gy - y0
        corners = [(0, 0), (1, 0), (0, 1), (1, 1)]
        nodes = np.concatenate([(y0 + dy) * w + (x0 + dx) for dx, dy in corners])          # (4n,)
        weights = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])  # (4, n)
        rows = g0.flatten(2)[0, :, torch.from_numpy(nodes).to(g0.device)].T                 # (4n, d)
        target = windowed_soft_argmax(affinity_logits(rows[None], g1), h, w, self.radius)[0]
        node_xy = torch.from_numpy(np.stack([nodes % w, nodes // w], 1)).to(target)
        flow = (target - node_xy).cpu().numpy().reshape(4, -1, 2)                           # grid units
        disp = (flow * weights[:, :, None]).sum(0)
        return (disp * np.array([width / w, height / h])).astype(np.float32)

    def online(self, queries: np.ndarray) -> "S3Session":
        return S3Session(self, queries)


class S3Session(OnlineSession):
    def __init__(self, tracker: S3Tracker, queries: np.ndarray):
        super().__init__(queries)
        self.tracker = tracker
        self.prev: torch.Tensor | None = None        # (1, d, h, w) encoding of the previous frame

    @torch.inference_mode()
    def _encode(self, frame: np.ndarray) -> torch.Tensor:
        self.height, self.width = frame.shape[:2]
        h, w = self.tracker.model.config.image_size
        small = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(small).to(self.tracker.device).permute(2, 0, 1)[None].float() / 255.0
        return self.tracker.model.encode(x)

    def _observe(self, frame: np.ndarray) -> None:
        self.prev = self._encode(frame)

    @torch.inference_mode()
    def _advance(self, frame: np.ndarray) -> None:
        cur = self._encode(frame)
        g_prev, g_cur = self.tracker.model.pair(self.prev, cur)
        self.prev = cur
        idx = np.flatnonzero(self.started)
        if len(idx) == 0:
            return
        self.xy[idx] += self.tracker.flow_at(g_prev, g_cur, self.xy[idx], self.width, self.height)
        self.visible[idx] = inside(self.xy[idx], self.width, self.height)
