"""Shared fixtures: small videos made on the fly, and the real clips beside the project."""

import importlib
import sys
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np
import pytest

from s3tracker.data.video import VideoWriter

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
HANG_S = 1800
"""The limit on a subprocess a test runs (a CLI command, a benchmark at a tiny size): a guard
against a hang, not a speed test; a machine whose cores are busy elsewhere may be ten times slower."""


def load_benchmark(name: str) -> ModuleType:
    """benchmarks/<name>.py as a module (they are scripts, not part of the package). The
    folder goes on sys.path, as it is when a script runs, so one script can import another."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    return importlib.import_module(name)


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 smooth random texture."""
    rng = np.random.default_rng(seed)
    img = rng.random((height, width, 3)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


def write_moving_video(path: Path, frames: int = 12, width: int = 96, height: int = 80, step: float = 1.5) -> Path:
    """An mp4 of a texture translating by `step` px per frame to the right."""
    big = texture(height + 40, width + 40 + int(step * frames) + 2)
    with VideoWriter(path, 25, width, height, crf=10) as w:
        for t in range(frames):
            m = np.float32([[1, 0, step * t], [0, 1, 0]])
            w.write(cv2.warpAffine(big, m, (big.shape[1], big.shape[0]))[20:20 + height, 20:20 + width])
    return path


@pytest.fixture
def moving_video(tmp_path: Path) -> Path:
    return write_moving_video(tmp_path / "moving.mp4")


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"the real sample clips are not here ({SHARED_DATA} is absent)")
    return SHARED_DATA


@pytest.fixture(autouse=True)
def _torch_threads():
    """Each test starts with the thread count torch had when the session began: benchmarks run
    in-process set their own (`--threads`), and the tracks depend on it in the last bits."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)
