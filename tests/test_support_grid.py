"""Support points beside a few queries (`tracking/s3/support_grid.py`)."""

import numpy as np
import pytest

from s3tracker.errors import InputError
from s3tracker.tracking.s3 import S3Options, S3Tracker
from s3tracker.tracking.s3.support_grid import SPARSE_QUERIES, SupportGridSession, support_points

from conftest import texture


def test_support_points_are_a_grid_off_the_black():
    frame = np.full((120, 160, 3), 128, np.uint8)
    frame[:, :60] = 0                                                  # outside an endoscope's view
    xy = support_points(frame, 8)
    assert len(xy) == 8 * 6 - 3 * 6                                    # 8 columns, 6 rows; 3 columns black
    assert (xy[:, 0] > 60).all() and (xy[:, 1] > 0).all() and (xy[:, 1] < 120).all()


def _panning(frames: int = 14, speed: int = 6) -> np.ndarray:
    """A 160x128 view whose content moves right `speed` px a frame."""
    big = texture(256, 400, seed=5)
    return np.stack([np.ascontiguousarray(big[40:168, 100 - speed * t:260 - speed * t]) for t in range(frames)])


@pytest.mark.slow
def test_a_lone_point_is_carried_out_of_the_frame_by_the_support_points():
    frames = _panning()
    queries = np.array([[0, 140.0, 60.0], [0, 30.0, 90.0]])            # too far apart to support each other
    tracker = S3Tracker.load()
    session = tracker.online(queries)
    assert isinstance(session, SupportGridSession)
    res = tracker.track(frames, queries)
    assert res.tracks.shape == (len(frames), 2, 2) and res.visible_prob.shape == (len(frames), 2)
    assert (res.tracks[5:, 0, 0] > 159).all() and not res.visible[5:, 0].any()     # left at frame 4, hidden
    np.testing.assert_allclose(res.tracks[:, 1, 0], 30 + 6 * np.arange(len(frames)), atol=1.5)
    alone = S3Tracker.load(options=S3Options(support_grid=0)).track(frames, queries)
    assert alone.visible[5:, 0].all() and (alone.tracks[5:, 0, 0] < 159).any()      # re-matched inside instead


def test_only_sparse_queries_get_support_points_and_joins_follow_the_schedule():
    tracker = S3Tracker.load()
    dense = np.c_[np.zeros(SPARSE_QUERIES), np.tile([[20.0, 20.0]], (SPARSE_QUERIES, 1))]
    assert not isinstance(tracker.online(dense), SupportGridSession)
    frames = _panning(4)
    session = tracker.online(np.array([[0, 40.0, 40.0], [2, 80.0, 60.0]]))
    session.query_t[1] = 3                                             # rescheduled, as a live source does
    for t, frame in enumerate(frames):
        xy, visible = session.step(frame)
        assert xy.shape == (2, 2) and visible.tolist() == [True, t >= 3]
    assert len(session.inner.queries) > 2 and session.visible_prob.shape == (2,)
    with pytest.raises(InputError, match="support_grid must be at least 0"):
        S3Options(support_grid=-1)
