"""The overlay video: decodable, right size and length, points drawn, atomic on failure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from s3tracker.data.video import open_video, read_frames
from s3tracker.tracking.overlay import write_overlay

H, W, T = 96, 128, 6


def grey_frames(n: int = T):
    for _ in range(n):
        yield np.full((H, W, 3), 110, np.uint8)


def make_tracks() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point 0 visible moving right, point 1 hidden and still, point 2 starts at frame 3."""
    tracks = np.zeros((T, 3, 2), np.float32)
    tracks[:, 0] = np.c_[30 + 2 * np.arange(T), np.full(T, 30)]
    tracks[:, 1] = (90, 60)
    tracks[:, 2] = (60, 75)
    visible = np.zeros((T, 3), bool)
    visible[:, 0] = True
    visible[3:, 2] = True
    return tracks, visible, np.array([0, 0, 3])


def is_green(px: np.ndarray) -> bool:
    r, g, b = px.astype(int)
    return g > 170 and r < 90 and b < 90


def test_overlay_video(tmp_path: Path) -> None:
    tracks, visible, qt = make_tracks()
    out = write_overlay(grey_frames(), tracks, visible, tmp_path / "o.mp4", fps=10, query_t=qt)
    assert out == tmp_path / "o.mp4" and out.is_file()
    video = open_video(out)
    assert (video.width, video.height) == (W, H) and len(video) == T
    frames = read_frames(out)
    assert frames.shape == (T, H, W, 3)
    for t in range(T):
        x, y = tracks[t, 0].round().astype(int)
        assert is_green(frames[t, y, x]), frames[t, y, x]
        # the hidden point is a hollow circle: its centre shows the background, not green
        x1, y1 = tracks[t, 1].astype(int)
        assert not is_green(frames[t, y1, x1])
        ring = frames[t, y1 - 4:y1 + 5, x1 - 4:x1 + 5].astype(int)
        assert (ring[..., 2] - ring[..., 0]).max() > 100    # a cyan ring around it
        assert ring.sum(-1).min() < 150                     # on a dark rim
        x2, y2 = tracks[t, 2].astype(int)
        if t < qt[2]:
            assert np.abs(frames[t, y2 - 4:y2 + 5, x2 - 4:x2 + 5].astype(int) - 110).max() < 20
        else:
            assert is_green(frames[t, y2, x2])
    # a trail: pixels behind the moving point are greener than the background
    x, y = tracks[-1, 0].round().astype(int)
    behind = frames[-1, y, x - 7].astype(int)
    assert behind[1] > behind[0] + 20


def test_failing_frames_leave_no_file(tmp_path: Path) -> None:
    tracks, visible, qt = make_tracks()

    def broken():
        yield from grey_frames(3)
        raise RuntimeError("decoder died")

    with pytest.raises(RuntimeError, match="decoder died"):
        write_overlay(broken(), tracks, visible, tmp_path / "o.mp4", fps=10, query_t=qt)
    assert list(tmp_path.iterdir()) == []


def test_failure_keeps_existing_file(tmp_path: Path) -> None:
    tracks, visible, _ = make_tracks()
    out = tmp_path / "o.mp4"
    out.write_bytes(b"old")
    with pytest.raises(ValueError):                       # too few frames for the tracks
        write_overlay(grey_frames(T - 2), tracks, visible, out, fps=10)
    assert out.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["o.mp4"]


def test_bad_shapes(tmp_path: Path) -> None:
    tracks, visible, _ = make_tracks()
    with pytest.raises(ValueError):
        write_overlay(grey_frames(), tracks, visible[:, :2], tmp_path / "o.mp4", fps=10)
    with pytest.raises(ValueError):
        write_overlay(grey_frames(), tracks[..., 0], visible, tmp_path / "o.mp4", fps=10)
    assert list(tmp_path.iterdir()) == []


def test_hidden_points_stand_out_on_pink_tissue(tmp_path: Path) -> None:
    """The hidden marker takes a colour far from tissue's pinks and reds (the old red ring
    was hard to see there)."""
    from s3tracker.tracking.overlay import draw_points

    pink = np.zeros((H, W, 3), np.uint8)
    pink[:] = (205, 110, 120)
    tracks, visible, qt = make_tracks()
    img = draw_points(pink, 0, tracks, visible, qt).astype(int)
    x1, y1 = tracks[0, 1].astype(int)
    ring = img[y1 - 5:y1 + 6, x1 - 5:x1 + 6]
    distance = np.linalg.norm(ring - pink[0, 0].astype(int), axis=-1)
    assert distance.max() > 200                             # far from the tissue's colour
