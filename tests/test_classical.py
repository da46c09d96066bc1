"""Classical peer trackers (zero, lk, dis) on synthetic textures with known motion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from s3tracker.errors import InputError
from s3tracker.tracking import TRACKERS, make_tracker, tracker_names
from s3tracker.tracking.classical import DISTracker, LKTracker, ZeroTracker

H, W = 128, 160
PAD = 40


def texture(h: int = H, w: int = W, sigma: float = 2.0, seed: int = 0) -> np.ndarray:
    """A blurred random texture (h + 2 PAD, w + 2 PAD) float32 in [0, 255]."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (h + 2 * PAD, w + 2 * PAD)).astype(np.float32), (0, 0), sigma)
    return cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)


def shifted(tex: np.ndarray, dx: float, dy: float, h: int = H, w: int = W) -> np.ndarray:
    """The texture moved by (dx, dy) px (content at x appears at x + dx), cropped to
    (h, w), as an (h, w, 3) uint8 RGB frame."""
    m = np.float32([[1, 0, dx - PAD], [0, 1, dy - PAD]])
    g = cv2.warpAffine(tex, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    g = np.clip(np.round(g), 0, 255).astype(np.uint8)
    return np.repeat(g[:, :, None], 3, axis=2)


def translating(offsets: np.ndarray, seed: int = 0) -> list[np.ndarray]:
    """Frames of the texture at the cumulative offsets (T, 2) px."""
    tex = texture(seed=seed)
    return [shifted(tex, dx, dy) for dx, dy in offsets]


def motion(t_len: int = 10, seed: int = 1) -> np.ndarray:
    """(T, 2) cumulative sub-pixel offsets starting at 0."""
    rng = np.random.default_rng(seed)
    steps = np.array([0.7, -0.4]) + rng.uniform(-0.3, 0.3, (t_len, 2))
    steps[0] = 0
    return np.cumsum(steps, axis=0)


def grid_queries(n: int = 12, t: int = 0, seed: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[np.full(n, t), rng.uniform(30, W - 30, n), rng.uniform(30, H - 30, n)]


@pytest.mark.parametrize("name", ["lk", "dis"])
def test_recovers_translation(name: str) -> None:
    off = motion()
    q = grid_queries()
    res = make_tracker(name).track(translating(off), q)
    assert res.tracks.shape == (len(off), len(q), 2) and res.tracks.dtype == np.float32
    assert res.visible.shape == (len(off), len(q)) and res.visible.dtype == bool
    expected = q[None, :, 1:] + off[:, None, :]
    err = np.linalg.norm(res.tracks - expected, axis=2)
    assert err.max() < 0.5, err.max(axis=1)
    assert res.visible.all()
    assert res.latency_ms.shape == (len(off),)


def test_zero_stays_put() -> None:
    q = grid_queries()
    res = ZeroTracker().track(translating(motion()), q)
    assert np.array_equal(res.tracks, np.broadcast_to(q[:, 1:].astype(np.float32), res.tracks.shape))
    assert res.visible.all()


@pytest.mark.parametrize("name", ["zero", "lk", "dis"])
def test_late_queries_join_at_their_frame(name: str) -> None:
    off = motion(9)
    q = np.array([[0, 60.0, 50.0], [3, 80.25, 70.5], [5, 100.0, 40.0]])
    res = make_tracker(name).track(translating(off), q)
    tk = q[:, 0].astype(int)
    for k in range(len(q)):
        before = slice(0, tk[k])
        assert not res.visible[before, k].any()
        assert np.array_equal(res.tracks[before, k], np.broadcast_to(q[k, 1:].astype(np.float32), (tk[k], 2)))
        assert res.visible[tk[k], k]
        assert np.array_equal(res.tracks[tk[k], k], q[k, 1:].astype(np.float32))
        if name != "zero":
            exp = q[k, 1:] + off[tk[k]:] - off[tk[k]]
            assert np.abs(res.tracks[tk[k]:, k] - exp).max() < 0.5
            assert res.visible[tk[k]:, k].all()


def test_lk_flags_occluded_point() -> None:
    t_len, occ = 12, range(4, 8)
    off = np.zeros((t_len, 2))
    off[:4] = np.cumsum([[0, 0], [0.6, 0.3], [0.6, 0.3], [0.6, 0.3]], axis=0)
    off[4:] = off[3]                          # static while occluded, so the point is findable after
    frames = translating(off)
    target = np.array([80.0, 64.0])           # the occluded point's query
    other = np.array([25.0, 25.0])            # far from the occluder
    x, y = (target + off[3]).round().astype(int)
    for t in occ:
        frames[t] = frames[t].copy()
        frames[t][y - 30:y + 30, x - 30:x + 30] = 128
    q = np.array([[0, *target], [0, *other]])
    res = LKTracker().track(frames, q)
    assert res.visible[:4].all()
    assert not res.visible[list(occ), 0].any()
    assert res.visible[:, 1].all()
    # after the occluder goes the point is found again where it was
    assert res.visible[9:, 0].all()
    assert np.abs(res.tracks[9:, 0] - (target + off[9:])).max() < 0.5


@pytest.mark.parametrize("name", ["lk", "dis"])
def test_point_leaving_frame_is_invisible(name: str) -> None:
    t_len = 10
    off = np.c_[np.arange(t_len) * 2.0, np.zeros(t_len)]          # 2 px/frame to the right
    q = np.array([[0, W - 9.0, 60.0], [0, 60.0, 60.0]])
    res = make_tracker(name).track(translating(off), q)
    x_true = q[0, 1] + off[:, 0]
    inside = x_true <= W - 1 - 1.0                                  # clearly inside
    outside = x_true > W - 1 + 1.0                                  # clearly outside
    assert res.visible[inside, 0].all()
    assert not res.visible[outside, 0].any()
    assert outside.sum() >= 3
    assert res.visible[:, 1].all()


def test_frame_size_change_is_input_error() -> None:
    session = LKTracker().online(grid_queries(3))
    session.step(np.zeros((H, W, 3), np.uint8))
    with pytest.raises(InputError):
        session.step(np.zeros((H // 2, W, 3), np.uint8))


def test_fb_threshold_scales_with_width() -> None:
    for cls in (LKTracker, DISTracker):
        s = cls().online(grid_queries(2))
        s.step(np.zeros((H, 320, 3), np.uint8))
        assert s.fb_threshold == pytest.approx(0.5)
        s = cls(fb_threshold=3.0).online(grid_queries(2))
        s.step(np.zeros((H, 320, 3), np.uint8))
        assert s.fb_threshold == 3.0


def test_registry() -> None:
    assert {"zero", "lk", "dis"} <= set(tracker_names()) == set(TRACKERS)
    assert isinstance(make_tracker("lk", win_size=15), LKTracker)
    assert make_tracker("dis", preset="fast").preset == "fast"
    with pytest.raises(InputError, match=r"unknown tracker 'nope' \(choose from: .*lk.*\)"):
        make_tracker("nope")
    with pytest.raises(InputError):
        make_tracker("lk", no_such_option=1)
    with pytest.raises(InputError):
        make_tracker("dis", preset="slowest")
    with pytest.raises(InputError):
        make_tracker("lk", fb_threshold=-1)
