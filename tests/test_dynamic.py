"""Queries that change mid-stream (tracking/dynamic.py): adding or dropping a point leaves
every other point's track bitwise unchanged, with lk and with s3 (whose points support each
other), and an added point tracks as a fresh session from its own frame."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import write_moving_video
from s3tracker.data.video import read_frames
from s3tracker.tracking import make_tracker
from s3tracker.tracking.dynamic import DynamicSession

QUERIES = np.array([[0, 20, 20], [0, 40, 30], [0, 60, 50], [1, 30, 60]], np.float64)


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> np.ndarray:
    return read_frames(write_moving_video(tmp_path_factory.mktemp("dyn") / "clip.mp4", frames=8))


@pytest.fixture(scope="module", params=["lk", "s3"])
def tracker(request):
    return make_tracker(request.param)


def _run(session: DynamicSession, frames: np.ndarray, actions: dict) -> list:
    """Step every frame; after frame k, call actions[k](session). -> the DynamicStep of each frame."""
    out = []
    for k, frame in enumerate(frames):
        out.append(session.step(frame))
        if k in actions:
            actions[k](session)
    return out


def _track_of(steps: list, point_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames where the id is reported, its xy (K, 2), visible (K,))."""
    rows = [(k, s.xy[list(s.ids).index(point_id)], s.visible[list(s.ids).index(point_id)])
            for k, s in enumerate(steps) if point_id in s.ids]
    return np.array([r[0] for r in rows]), np.stack([r[1] for r in rows]), np.array([r[2] for r in rows])


def test_one_batch_is_the_plain_session(tracker, frames):
    ref = tracker.track(frames, QUERIES)
    steps = _run(DynamicSession(tracker, QUERIES), frames, {})
    assert all((s.ids == np.arange(4)).all() for s in steps)
    np.testing.assert_array_equal(np.stack([s.xy for s in steps]), ref.tracks)
    np.testing.assert_array_equal(np.stack([s.visible for s in steps]), ref.visible)
    np.testing.assert_array_equal(np.stack([s.visible_prob for s in steps]), ref.visible_prob)


def test_adding_and_dropping_leaves_the_other_points_bitwise_unchanged(tracker, frames):
    ref = tracker.track(frames, QUERIES)
    added = {}
    steps = _run(DynamicSession(tracker, QUERIES), frames, {
        2: lambda s: added.setdefault("a", s.add([[50.0, 40.0]])),        # joins on frame 2, the one just stepped
        4: lambda s: s.drop([1]),
        5: lambda s: added.setdefault("b", s.add([[7, 70.0, 25.0]])),     # joins on a later frame of its own
    })
    assert added["a"].tolist() == [4] and added["b"].tolist() == [5]
    assert [s.ids.tolist() for s in steps] == [[0, 1, 2, 3]] * 3 + [[0, 1, 2, 3, 4]] * 2 + [[0, 2, 3, 4]] + \
        [[0, 2, 3, 4, 5]] * 2
    for i in (0, 1, 2, 3):
        k, xy, vis = _track_of(steps, i)
        np.testing.assert_array_equal(xy, ref.tracks[k, i])
        np.testing.assert_array_equal(vis, ref.visible[k, i])
    assert _track_of(steps, 1)[0].tolist() == [0, 1, 2, 3, 4]                 # dropped after frame 4
    alone = tracker.track(frames[2:], np.array([[0, 50.0, 40.0]]))
    k, xy, vis = _track_of(steps, 4)
    assert k.tolist() == [3, 4, 5, 6, 7]
    np.testing.assert_array_equal(xy, alone.tracks[1:, 0])
    np.testing.assert_array_equal(vis, alone.visible[1:, 0])
    k, xy, vis = _track_of(steps, 5)
    assert k.tolist() == [6, 7] and not vis[0] and vis[1]                     # reported before it joins, hidden
    np.testing.assert_array_equal(xy, [[70.0, 25.0], [70.0, 25.0]])


def test_a_point_clicked_on_a_frame_shown_earlier_catches_up(tracker, frames):
    session = DynamicSession(tracker, QUERIES[:1], history=4)
    for frame in frames[:5]:
        session.step(frame)
    (new,) = session.add([[2, 50.0, 40.0]])            # two frames behind: caught up through the kept frames
    np.testing.assert_array_equal(session.last().xy[1], tracker.track(frames[2:5], [[0, 50.0, 40.0]]).tracks[-1, 0])
    rest = [session.step(f) for f in frames[5:]]
    alone = tracker.track(frames[2:], np.array([[0, 50.0, 40.0]]))
    np.testing.assert_array_equal(np.stack([s.xy[1] for s in rest]), alone.tracks[3:, 0])
    with pytest.raises(ValueError, match="no longer kept"):
        session.add([[1, 10.0, 10.0]])


def test_dropping_a_whole_batch_discards_it():
    session = DynamicSession(make_tracker("lk"))
    a = session.add([[0, 10.0, 10.0], [0, 20.0, 20.0]])
    b = session.add([[3, 30.0, 30.0]])
    assert session.batches == 2
    session.drop(a)
    assert session.batches == 1 and session.ids.tolist() == b.tolist()
    session.drop(b)
    assert session.batches == 0 and session.ids.size == 0
    with pytest.raises(KeyError, match="no point with id 0"):
        session.drop([0])
    with pytest.raises(ValueError, match="integer"):
        session.add([[0.5, 1.0, 1.0]])
