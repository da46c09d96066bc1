"""Real correspondences for the visibility classifier: mined by a tracker's cycle, used by the batch."""

import numpy as np
import pytest

from conftest import texture
from s3tracker.tracking import make_tracker
from s3tracker.train.frames import FrameBank
from s3tracker.train.occlusions import OcclusionMix, make_visibility_batch
from s3tracker.train.real_pairs import grid_on_tissue, mine_pairs


def sliding(frames: int = 20, width: int = 96, height: int = 80, step: int = 1) -> np.ndarray:
    """(T, H, W, 3) a texture moving right `step` px a frame (integer: exact pixels)."""
    big = texture(height, width + step * frames + 8, seed=4)
    return np.stack([big[:, step * (frames - t):step * (frames - t) + width] for t in range(frames)])


def test_mined_pairs_follow_the_motion_and_keep_their_gaps():
    clip = sliding()
    pairs = mine_pairs(clip, make_tracker("lk"), gaps=(4, 8), every=6, side=4)
    assert pairs.shape[1] == 6 and len(pairs) > 10
    t, x, y, t2, x2, y2 = pairs.T
    assert set(np.unique(t2 - t)) <= {4, 8} and (t2 < len(clip)).all()
    assert np.abs((x2 - x) - (t2 - t)).max() < 0.5 and np.abs(y2 - y).max() < 0.5      # 1 px a frame, right


def test_a_cycle_that_does_not_close_is_not_kept():
    class Drifting:                                     # forward right, backward right again: never home
        name = "drift"

        def track(self, frames, queries):
            from s3tracker.tracking.base import TrackResult
            t = np.arange(len(frames))[:, None, None]
            tracks = (queries[None, :, 1:3] + t * np.array([2.0, 0.0])).astype(np.float32)
            vis = np.ones(tracks.shape[:2], bool)
            return TrackResult(tracks, vis, np.zeros(len(frames)), vis.astype(np.float32))

    assert len(mine_pairs(sliding(), Drifting(), gaps=(4,), every=6, side=4)) == 0


def test_grid_on_tissue_leaves_out_black():
    frame = np.zeros((40, 40, 3), np.uint8)
    frame[:, 20:] = 120
    xy = grid_on_tissue(frame, 4, margin=2)
    assert len(xy) == 8 and (xy[:, 0] >= 20).all()


def test_a_batch_with_real_pairs_centres_cur_where_the_point_went():
    clip = sliding(frames=12, step=3)
    bank = FrameBank([clip])
    pairs = [np.array([[0, 40.0, 40.0, 8, 64.0, 40.0]], np.float32)]        # 8 frames, 24 px right
    mix = OcclusionMix(real=1.0, clean=1.0, instrument=0, smoke=0, glare=0, border=0, wrong=0, rotate=0.0,
                       zoom=1.0, elastic=0.0, jitter=0.01)
    b = make_visibility_batch(bank, 4, 16, np.random.default_rng(0), mix, pairs=pairs)
    assert (b.label == 1).all()
    direct = make_visibility_batch(bank, 4, 16, np.random.default_rng(0), mix)       # no pairs: the same pixel
    moved = (b.cur - b.ref).abs().mean()
    assert moved < (direct.cur - direct.ref).abs().mean() + 0.05 and moved < 0.12   # cur shows the ref's tissue


def test_real_pairs_share_is_checked(tmp_path):
    from s3tracker.errors import InputError
    from s3tracker.train.options import VisibilityOptions

    with pytest.raises(InputError, match="real-pairs"):
        VisibilityOptions(data=["x"], out=str(tmp_path / "r"), real_pairs=1.5).check()
