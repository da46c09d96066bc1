"""Streaming video input and output.

`open_video` accepts a video file (.mp4/.avi/.mov/.mkv), a folder of numbered .png/.jpg
frames, or a STIR sequence folder (`seqNN/` holding `frames/*.mp4`). Frames are yielded
one at a time as (H, W, 3) uint8 RGB arrays, so a video is never held whole in memory.

A file that stops decoding part-way (a truncated mp4) yields the frames that decode and
emits one warning; a file that yields no frame at all is an `InputError`.
"""

from __future__ import annotations

import re
import warnings
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import av
import cv2
import numpy as np

from s3tracker.errors import InputError

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def to_rgb8(img: np.ndarray) -> np.ndarray:
    """Any decoded image (gray, BGR, BGRA; 8 or 16 bit) -> (H, W, 3) uint8 RGB."""
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1])


def read_image(path: str | Path) -> np.ndarray:
    """Read one image file -> (H, W, 3) uint8 RGB; `InputError` if it cannot be decoded."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot decode image: {path}")
    return to_rgb8(img)


def _frame_number(p: Path) -> tuple[int, str]:
    nums = re.findall(r"\d+", p.stem)
    return (int(nums[-1]) if nums else -1, p.name)


class Video:
    """A re-iterable stream of frames with its size, rate and length.

    Attributes: `width`, `height` (pixels), `fps` (float), `num_frames` (int, counted
    from the container's packets for files, so it is exact for intact files).
    """

    def __init__(self, path: str | Path):
        path = Path(path)
        if not path.exists():
            raise InputError(f"no such video: {path}")
        if path.is_dir():
            stir = sorted((path / "frames").glob("*.mp4")) if (path / "frames").is_dir() else []
            if stir:
                path = stir[0]
        self.path = path
        self._images: list[Path] | None = None
        if path.is_dir():
            imgs = [p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")]
            if not imgs:
                raise InputError(f"folder holds no .png/.jpg frames and no frames/*.mp4: {path}")
            self._images = sorted(imgs, key=_frame_number)
            first = read_image(self._images[0])
            self.height, self.width = first.shape[:2]
            self.fps = 25.0
            self.num_frames = len(self._images)
        else:
            self._probe_file()

    def _probe_file(self) -> None:
        if self.path.stat().st_size == 0:
            raise InputError(f"video file is empty (0 bytes): {self.path}")
        try:
            with av.open(str(self.path)) as container:
                if not container.streams.video:
                    raise InputError(f"no video stream in: {self.path}")
                stream = container.streams.video[0]
                self.fps = float(stream.average_rate or stream.guessed_rate or 25)
                count = sum(1 for pkt in container.demux(stream) if pkt.size > 0)
        except av.error.FFmpegError as exc:
            raise InputError(f"cannot decode video {self.path}: {exc.__class__.__name__}") from None
        first = next(iter(self), None)
        if first is None:
            raise InputError(f"no frame could be decoded from: {self.path}")
        self.height, self.width = first.shape[:2]
        self.num_frames = count

    def __len__(self) -> int:
        return self.num_frames

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    def __iter__(self) -> Iterator[np.ndarray]:
        if self._images is not None:
            yield from self._iter_images()
        else:
            yield from self._iter_file()

    def _iter_images(self) -> Iterator[np.ndarray]:
        for i, p in enumerate(self._images):
            img = read_image(p)
            if img.shape[:2] != (self.height, self.width):
                raise InputError(
                    f"frame {p.name} is {img.shape[1]}x{img.shape[0]}, the first frame is {self.width}x{self.height}")
            yield img

    def _iter_file(self) -> Iterator[np.ndarray]:
        n = 0
        try:
            with av.open(str(self.path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                for frame in container.decode(stream):
                    n += 1
                    yield frame.to_ndarray(format="rgb24")
        except av.error.FFmpegError as exc:
            if n == 0:
                raise InputError(f"cannot decode video {self.path}: {exc.__class__.__name__}") from None
            warnings.warn(f"{self.path}: decoding stopped after {n} frames ({exc.__class__.__name__}); "
                          "using the frames that decoded")
            return
        # Threaded decoding can end early on a truncated file without raising.
        expected = getattr(self, "num_frames", 0)
        if 0 < n < expected:
            warnings.warn(f"{self.path}: decoding stopped after {n} of {expected} frames "
                          "(truncated or corrupt file?); using the frames that decoded")


def open_video(path: str | Path) -> Video:
    """Open a video file, frame folder or STIR sequence folder for streaming."""
    return Video(path)


def read_frames(path: str | Path, max_frames: int | None = None) -> np.ndarray:
    """Read a whole (short) video -> (T, H, W, 3) uint8. For tests and small clips only."""
    frames = []
    for i, f in enumerate(open_video(path)):
        if max_frames is not None and i >= max_frames:
            break
        frames.append(f)
    return np.stack(frames)


class VideoWriter:
    """Write RGB frames to an H.264 .mp4 (yuv420p). `crf` sets the compression (0 = lossless
    luma, 23 = x264's default, higher = stronger artefacts). Width and height are rounded
    down to even numbers as H.264 requires; frames are cropped to match."""

    def __init__(self, path: str | Path, fps: float, width: int, height: int, crf: int = 20):
        self.path = Path(path)
        self._container = av.open(str(self.path), mode="w", format="mp4", options={"movflags": "+faststart"})
        self._stream = self._container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        self.width, self.height = width - width % 2, height - height % 2
        self._stream.width, self._stream.height = self.width, self.height
        self._stream.pix_fmt = "yuv420p"
        self._stream.options = {"crf": str(crf), "preset": "veryfast"}

    def write(self, frame: np.ndarray) -> None:
        """frame: (H, W, 3) uint8 RGB."""
        frame = np.ascontiguousarray(frame[: self.height, : self.width])
        for pkt in self._stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
            self._container.mux(pkt)

    def close(self) -> None:
        for pkt in self._stream.encode():
            self._container.mux(pkt)
        self._container.close()

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
