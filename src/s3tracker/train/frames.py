"""Unlabelled training video: every source the data layer reads, held as small frames.

Sources: video files, frame folders, STIR roots (every `*/left*/seq*` clip, including the
synthetic generator's output) and SurgT case folders (left view). Frames are resized to
`size` (H, W) once at load time and kept as uint8 in memory: about 0.4 MB a frame at
320x400, so tens of thousands of frames fit in a few GB.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import cv2
import numpy as np
import torch
from tqdm import tqdm

from s3tracker.data.video import IMAGE_SUFFIXES, VIDEO_SUFFIXES, open_video
from s3tracker.errors import InputError


def _stir_videos(root: Path) -> list[Path]:
    return sorted(p for p in root.glob("**/left*/seq*/frames/*.mp4"))


def video_sources(paths: Iterable[str | Path]) -> list[tuple[Path, Callable[[np.ndarray], np.ndarray] | None]]:
    """Resolve training paths -> list of (video path, optional per-frame view function)."""
    sources = []
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise InputError(f"no such training data: {path}")
        if path.is_file():
            if path.suffix.lower() not in VIDEO_SUFFIXES:
                raise InputError(f"not a video file: {path}")
            sources.append((path, None))
        elif (path / "video.mp4").is_file() and (path / "calibration.yaml").is_file():
            sources.append((path / "video.mp4", lambda f: f[:, : f.shape[1] // 2]))   # SurgT: left view
        elif stir := _stir_videos(path):
            sources.extend((p, None) for p in stir)
        elif any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir()):
            sources.append((path, None))
        else:
            found = sorted(p for p in path.rglob("*") if p.suffix.lower() in VIDEO_SUFFIXES)
            if not found:
                raise InputError(f"no video found under: {path}")
            sources.extend((p, None) for p in found)
    return sources


@dataclass
class FrameBank:
    """clips: list of (T_i, H, W, 3) uint8 arrays, all of one size."""

    clips: list[np.ndarray]

    @classmethod
    def load(cls, paths: Iterable[str | Path], size: tuple[int, int], crop_bottom: int = 0,
             progress: bool = True) -> "FrameBank":
        """Read every source, crop `crop_bottom` rows (e.g. a status bar) and resize to size (H, W)."""
        clips = []
        sources = video_sources(paths)
        for path, view in tqdm(sources, desc="loading video", disable=not progress, leave=False):
            frames = []
            for frame in open_video(path):
                if view is not None:
                    frame = view(frame)
                if crop_bottom:
                    if crop_bottom >= frame.shape[0]:
                        raise InputError(f"--crop-bottom {crop_bottom} removes every row of {path} "
                                         f"({frame.shape[0]} rows high)")
                    frame = frame[: frame.shape[0] - crop_bottom]
                frames.append(cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA))
            if len(frames) >= 2:
                clips.append(np.stack(frames))
        if not clips:
            raise InputError("no training video with at least two frames")
        return cls(clips)

    @property
    def num_frames(self) -> int:
        return sum(len(c) for c in self.clips)

    def sample(self, batch: int, max_gap: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Random frame pairs (t, t + k), k uniform in 1..max_gap (time order flipped half the
        time), clips chosen in proportion to their length -> two (B, 3, H, W) floats in [0, 1]."""
        lengths = np.array([len(c) for c in self.clips], dtype=np.float64)
        which = rng.choice(len(self.clips), size=batch, p=lengths / lengths.sum())
        a, b = [], []
        for i in which:
            clip = self.clips[i]
            k = int(rng.integers(1, min(max_gap, len(clip) - 1) + 1))
            t = int(rng.integers(0, len(clip) - k))
            pair = (clip[t], clip[t + k]) if rng.random() < 0.5 else (clip[t + k], clip[t])
            a.append(pair[0])
            b.append(pair[1])
        to = lambda x: torch.from_numpy(np.stack(x)).permute(0, 3, 1, 2).float() / 255.0
        return to(a), to(b)

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter(self.clips)
