"""The s3 tracker's stages one at a time: frame scales and low-pass, the anchor bank, the
re-detection schedule, the rule among reference sources, the visibility decisions, points
that move on their own."""

from types import SimpleNamespace

import cv2
import numpy as np

from s3tracker.tracking.s3.frame import low_pass
from s3tracker.tracking.s3.groups import RedetectOptions, RollbackOptions, SupportOptions, VisibilityOptions
from s3tracker.tracking.s3.recover.redetect import REDETECT_MIN_POINTS, Redetection
from s3tracker.tracking.s3.recover.rollback import Anchors
from s3tracker.tracking.s3.support import Affinity, OwnMotion, OwnTracks, carried, has_support, query_chroma
from s3tracker.tracking.s3.verify import ReportedFlag, hysteresis

from conftest import texture


def test_low_pass_blurs_only_where_samples_are_sparser_than_pixels():
    frame = texture(40, 60, seed=1)
    assert low_pass(frame, 1.0, 1.0) is frame and low_pass(frame, 2.0, 0.0) is frame
    np.testing.assert_array_equal(low_pass(frame, 2.0, 1.0), cv2.GaussianBlur(frame, (0, 0), 3 ** 0.5))


def test_anchors_are_tried_every_refind_every_frames_and_bounded():
    a = Anchors(4, RollbackOptions(refind_every=2, max_anchors=1))
    idx, old = np.arange(4), np.arange(8, dtype=np.float32).reshape(4, 2)
    a.lose(idx, old, old, np.array([True, False, False, False]), np.zeros(4, bool), None, 5, ("enc4", "gray4"))
    assert a.anchor_t.tolist() == [4, -1, -1, -1] and a.anchor_xy[0].tolist() == [0, 1]
    assert a.due(5) == [] and a.due(6) == [4] and a.due(7) == []       # older than the previous frame, every 2
    hid, xy, enc, gray = a.points(4)
    assert hid.tolist() == [0] and (enc, gray) == ("enc4", "gray4")
    a.lose(idx, old, old, np.array([False, True, False, False]), np.zeros(4, bool), None, 8, ("enc7", "gray7"))
    a.prune()                                                          # two anchors, one kept: the newest
    assert list(a.frames) == [7] and a.anchor_t.tolist() == [-1, 7, -1, -1]
    a.lose(idx, old, old, np.zeros(4, bool), np.array([False, True, False, False]), None, 9, ("enc8", "gray8"))
    a.prune()                                                          # found again: its anchor goes
    assert a.anchor_t.tolist() == [-1] * 4 and not a.frames


def test_re_detection_keeps_the_newest_query_frames_and_serves_them_in_turn():
    r = Redetection(RedetectOptions(redetect_every=2, max_query_frames=2))
    r.join(0, "e0", REDETECT_MIN_POINTS - 1)                           # too few points for a consensus
    assert r.due(2) is None
    for t in (1, 2, 3):
        r.join(t, f"e{t}", REDETECT_MIN_POINTS)
    assert sorted(r.query_enc) == [2, 3]
    assert [r.due(t) for t in range(2, 9)] == [3, None, 2, None, 3, None, 2]


def test_the_found_decision_has_hysteresis_and_the_reported_flag_comes_back_after_a_streak():
    opt = VisibilityOptions(refind_frames=2, cycle_override=True)
    ok = np.array([True, True, False, False])
    prob = np.array([0.6, 0.6, 0.99, 0.3], np.float32)
    assert hysteresis(ok, prob, np.array([True, False, True, True]), opt).tolist() == [True, False, False, False]
    flag = ReportedFlag(4, opt)
    on, hidden = np.ones(4, bool), np.zeros(4, bool)
    vis, reported = flag(np.arange(4), on, ok, prob, hidden)
    assert vis.tolist() == [False, False, True, False]                 # a sure look outweighs the failed check
    assert reported.tolist() == [prob[0], prob[1], prob[2], 0.0]
    vis, _ = flag(np.arange(4), on, ok, prob, hidden)
    assert vis.tolist() == [True, True, True, False]                   # the second frame in a row at 0.5


def test_a_look_at_the_override_threshold_outweighs_a_failed_cycle_check():
    on, failed, visible = np.ones(3, bool), np.zeros(3, bool), np.ones(3, bool)
    prob = np.array([0.3, 0.6, 0.98], np.float32)
    vis, reported = ReportedFlag(3, VisibilityOptions())(np.arange(3), on, failed, prob, visible)
    assert vis.tolist() == [False, True, True] and reported.tolist() == [0.0, prob[1], prob[2]]
    vis, _ = ReportedFlag(3, VisibilityOptions(override_threshold=0.97))(np.arange(3), on, failed, prob, visible)
    assert vis.tolist() == [False, False, True]
    vis, _ = ReportedFlag(3, VisibilityOptions(cycle_override=False))(np.arange(3), on, failed, prob, visible)
    assert not vis.any()
    left = np.array([True, True, False])                               # off the frame: never by the look
    assert ReportedFlag(3, VisibilityOptions())(np.arange(3), left, failed, prob, visible)[0].tolist() == \
        [False, True, False]


def test_a_point_moves_on_its_own_after_own_after_refusals_that_leave_its_neighbours():
    own = OwnMotion(2, SupportOptions(own_after=2))
    idx, sure = np.arange(2), np.ones(2, bool)
    refused = np.ones(2, bool)
    assert not own.update(idx, np.array([[10, 0], [10, 0]], np.float32), refused, sure, limit=3.0).any()
    moved = own.update(idx, np.array([[20, 0], [11, 0]], np.float32), refused, sure, limit=3.0)
    assert moved.tolist() == [True, False]        # the first left its neighbours, the second stayed put (a look-alike)
    assert not own.update(idx, np.zeros((2, 2), np.float32), refused, np.zeros(2, bool), 3.0).any()  # unsure: off
    own.join(np.array([True, True]))
    assert not own.own.any() and not own.slips.any()


def test_a_point_whose_own_track_won_moves_on_its_own_while_its_matches_stay_sure():
    own = OwnMotion(3, SupportOptions())                # own_after 0: refusals alone never make it so
    idx, off, refused = np.arange(3), np.full((3, 2), 20.0, np.float32), np.ones(3, bool)
    for _ in range(3):
        assert not own.update(idx, off, refused, np.ones(3, bool), limit=3.0).any()
    own.start(np.array([0, 1]))                         # their own tracks won
    sure = np.array([True, False, True])
    assert own.update(idx, off, ~refused, sure, limit=3.0).tolist() == [True, False, False]
    assert own.update(idx, off, ~refused, np.ones(3, bool), limit=3.0).tolist() == [True, False, False]


def test_a_refused_match_starts_an_own_track_that_ends_where_the_track_agrees_with_it():
    own, idx = OwnTracks(3), np.arange(3)
    old = np.zeros((3, 2), np.float32)
    match = np.array([[5, 0], [6, 0], [1, 0]], np.float32)
    slip = np.array([True, True, False])
    own.update(idx, old, match, slip, np.where(slip[:, None], 0.0, match), near=2.0, t=4)
    assert own.on.tolist() == [True, True, False] and own.active(idx, 4).size == 0   # followed from the next frame
    assert own.active(idx, 5).tolist() == [0, 1] and own.guess(idx[:2]).tolist() == [[10, 0], [12, 0]]
    assert own.offset[:2].tolist() == [[5, 0], [6, 0]]                 # from the tracks they were refused for
    streak = own.follow(idx[:2], np.array([[10, 0], [12, 0]], np.float32), kept=np.array([True, False]),
                        sure=np.array([True, True]))
    assert own.on.tolist() == [True, False, False] and own.velocity[0].tolist() == [5, 0] and streak.tolist() == [1, 0]
    track = np.array([[1, 0]], np.float32)                             # the track moved 1 px, the own one 5
    assert own.away(idx[:1], own.xy[:1], track, limit=3.0).tolist() == [True]
    assert own.away(idx[:1], own.xy[:1], track, limit=5.0).tolist() == [False]
    own.won(idx[:1])
    assert not own.offset[0].any()
    own.update(idx, match, np.array([[11, 0], [1, 0], [1, 0]], np.float32), np.zeros(3, bool),
               np.array([[11, 0], [1, 0], [1, 0]], np.float32), near=2.0, t=5)
    assert not own.on.any()                        # the accepted match came within 2 px of the own track
    own.update(idx, old, match, slip, old, near=2.0, t=6)
    own.join(np.array([True, False, False]))
    assert own.on.tolist() == [False, True, False]


def test_a_neighbour_that_keeps_moving_otherwise_carries_a_point_less():
    alike = Affinity(6, SupportOptions(motion_tau=1.0, motion_memory=4, colour_sigma=0.0))
    idx = np.arange(6)
    assert np.array_equal(alike.weights(idx, idx), np.ones((6, 6)))
    move = np.array([[3.0, 0]] * 3 + [[0.0, 0]] * 3, np.float32)    # points 0-2 move alike, 3-5 otherwise
    for _ in range(6):
        alike.update(idx, move, sample_px=1.0)
    w = alike.weights(idx, idx)
    assert w[0, 1] == 1.0 and w[0, 3] < 0.05 and np.allclose(w, w.T)
    once = Affinity(2, SupportOptions(motion_tau=1.0, motion_memory=4, colour_sigma=0.0))
    once.update(np.arange(2), move[2:4], sample_px=1.0)
    assert once.weights(np.arange(2), np.arange(2))[0, 1] > 5 * w[0, 3]   # one different move (a slip) weighs less
    old = np.array([[0.0, 0], [2, 0], [0, 2], [2, 2], [-2, 0], [0, -2]])
    free = carried(old, old + move, np.ones(6, bool), old, 20.0, exclude_self=True)
    kept = carried(old, old + move, np.ones(6, bool), old, 20.0, exclude_self=True, same=w)
    assert free[0, 0] == 0.0 and kept[0, 0] == 3.0      # carried by the many, or by those that moved alike
    alike.join(np.array([False, False, False, True, False, False]), np.zeros((8, 8, 3), np.uint8), old[3:4])
    assert alike.weights(idx, idx)[0, 3] == 1.0
    assert Affinity(3, SupportOptions()).weights(idx, idx) is None           # off by default


def test_a_neighbour_of_another_colour_at_its_query_carries_a_point_less():
    frame = np.zeros((40, 80, 3), np.uint8)
    frame[:, :40] = (200, 90, 80)                  # pink tissue on the left, grey metal on the right
    frame[:, 40:] = (150, 150, 155)
    xy = np.array([[10.0, 20], [20, 20], [30, 20], [50, 20], [60, 20], [70, 20]], np.float32)
    chroma = query_chroma(frame, xy)
    assert chroma[0, 0] > 20 and np.abs(chroma[4]).max() < 5                 # a* of pink, metal near grey
    alike = Affinity(6, SupportOptions(colour_sigma=10.0))
    alike.join(np.ones(6, bool), frame, xy)
    w = alike.weights(np.arange(6), np.arange(6))
    assert w[0, 1] == 1.0 and w[4, 5] == 1.0 and w[0, 4] < 0.01 and np.allclose(w, w.T)
    move = np.array([[0.0, 0]] * 3 + [[5.0, 0]] * 3, np.float32)              # the metal moves, the tissue not
    tip = carried(xy, xy + move, np.ones(6, bool), xy, 100.0, exclude_self=True, same=w)
    assert np.allclose(tip[3:], xy[3:] + [5, 0]) and np.allclose(tip[:3], xy[:3])   # each carried by its own kind
    assert np.allclose(carried(xy, xy + move, np.ones(6, bool), xy, 100.0, exclude_self=True)[3:], xy[3:])


def test_support_means_about_one_neighbour_within_a_sigma():
    at = np.array([[0.0, 0.0]])
    assert has_support(at, np.array([[0.0, 0.0]]), 10.0) and not has_support(at, np.array([[30.0, 0.0]]), 10.0)


class _Rule:
    """A matcher as the rule sees it: 10 px between fine samples; the fine similarity of a
    position is 1 - x / 100 and the classifier's query look 1 - y / 100 (a look-alike far to
    the right or below looks less like the point)."""

    def __init__(self, **options):
        from s3tracker.tracking.base import SectionTimer
        from s3tracker.tracking.s3.options import S3Options

        self.opt, self.timer, self.looks = S3Options(**options), SectionTimer(), True
        self.geo = SimpleNamespace(width=200, height=100, sample_px=10.0)
        self.fine = SimpleNamespace(descriptors_at=lambda full, xy: xy,
                                    similarity=lambda idx, desc: 1 - np.asarray(desc)[:, 0] / 100)

    def classify(self, idx, xy, frame):
        return np.stack([1 - xy[:, 1] / 100] * 2, 1)


FRAME = SimpleNamespace(full=None, image=None)


def test_one_rule_takes_a_candidate_from_another_frame_only_where_it_beats_the_track():
    from s3tracker.tracking.s3.references import Candidate, consistent, recovered

    m = _Rule()
    here = np.array([[50, 2], [50, 2], [50, 2], [70, 5], [50, 2], [50, 1]], np.float32)
    xy = np.array([[90, 1], [20, 1], [40, 1], [40, 3], [20, 1], [20, 2]], np.float32)
    fine = SimpleNamespace(fb=np.array([5, 5, 5, 5, 15.0, 5]), ref=SimpleNamespace(desc=xy))
    ok = consistent("query", xy, fine, None, m)
    assert ok.tolist() == [True, True, True, True, False, True]    # 4: 1.5 samples forward-backward
    prob = np.stack([1 - xy[:, 1] / 100] * 2, 1)
    query = Candidate("query", np.arange(6), xy, ok, prob, fine)
    # 0: a jump (4 samples) to where the fine stage sees less of the point; 1: a jump that
    # looks better to both; 2: 1 sample from the track, which it only confirms; 3: a jump at
    # 0.97 that looks better; 5: a jump the classifier sees less of the point at (0.98 < 0.99)
    assert recovered(query, here, m, FRAME).tolist() == [False, True, False, True, False, False]
    anchor = query._replace(source="anchor", ok=consistent("anchor", xy, fine, None, m))
    assert anchor.ok.all()                                          # rollback's limit: 2 samples
    assert recovered(anchor, here, m, FRAME).tolist() == [True, True, False, True, True, True]   # no looks test
    prob[1, 0] = 0.96
    assert not recovered(query, here, m, FRAME)[1] and not recovered(anchor, here, m, FRAME)[1]   # < refind
    assert consistent("query", xy, fine, None, _Rule(query_cycle=2.0)).all()
    no_fine = np.array([True, False, True, False, True, True])
    assert consistent("anchor", xy, None, no_fine, m).tolist() == no_fine.tolist()    # the cycle check's verdict
