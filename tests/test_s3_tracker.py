"""The model tracker: streaming mechanics, visibility, rollback, the online API."""

from collections import deque

import cv2
import numpy as np
import pytest
import torch

from s3tracker.errors import InputError
from s3tracker.model import S3Net
from s3tracker.model.config import ModelConfig
from s3tracker.tracking import make_tracker
from s3tracker.tracking.s3 import S3Options, S3Session, S3Tracker, default_checkpoint
from s3tracker.tracking.s3.match import Matcher
from s3tracker.tracking.s3.support import carried, slipped

from conftest import texture

TINY = ModelConfig("small", channels=(8, 8, 16), stride=8, dim=16, blocks=2, windows=2, ffn_expansion=1,
                   image_size=(64, 80))


def staged(options: dict) -> S3Options:
    """The options, without support points unless asked for (the tests below drive a
    session's stages with the points they give; `test_support_grid.py` tests the grid)."""
    off = {"support_grid": 0} if options.get("support", True) else {}
    return S3Options(**{**off, **options})


def tiny_tracker(**options) -> S3Tracker:
    torch.manual_seed(0)
    return S3Tracker(model=S3Net(TINY), options=staged(options))


def shifting(frames: int, width: int = 160, height: int = 128, step: float = 2.0, occlude=None) -> np.ndarray:
    """(T, H, W, 3) texture moving right by `step` px a frame; `occlude(t)` -> (x0, y0, x1, y1) or None
    paints a grey box (an instrument) for that frame."""
    big = texture(height + 40, width + 40 + int(step * frames) + 4, seed=3)
    out = []
    for t in range(frames):
        m = np.float32([[1, 0, step * t], [0, 1, 0]])
        f = cv2.warpAffine(big, m, (big.shape[1], big.shape[0]))[20:20 + height, 20:20 + width].copy()
        box = occlude(t) if occlude else None
        if box:
            x0, y0, x1, y1 = box
            f[y0:y1, x0:x1] = (150, 150, 160)
        out.append(f)
    return np.stack(out)


def test_online_session_equals_whole_video_and_late_queries_join():
    frames = shifting(8)
    queries = np.array([[0, 40, 40], [3, 60.5, 70], [7, 100, 50]], np.float64)
    tracker = tiny_tracker(visibility=False)
    tracks, visible = tracker.track(frames, queries)
    session = tracker.online(queries)
    for t, frame in enumerate(frames):
        xy, vis = session.step(frame)
        np.testing.assert_array_equal(xy, tracks[t])
        np.testing.assert_array_equal(vis, visible[t])
    assert not visible[:3, 1].any() and visible[3, 1]
    np.testing.assert_array_equal(tracks[3, 1], [60.5, 70])
    np.testing.assert_array_equal(tracks[7, 2], [100, 50])
    np.testing.assert_array_equal(tracks[:3, 1], np.tile([60.5, 70], (3, 1)))     # before joining: the query


def held(obj, stop: tuple[type, ...]) -> tuple[int, int]:
    """(bytes of the arrays and tensors, number of container items) reachable from obj's
    attributes, not through instances of `stop`."""
    seen, total, items, todo = set(), 0, 0, [obj]
    while todo:
        o = todo.pop()
        if id(o) in seen or isinstance(o, (*stop, type, torch.nn.Module)) or callable(o) and not hasattr(o, "__dict__"):
            continue
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            total += o.nbytes
        elif isinstance(o, torch.Tensor):
            total += o.numel() * o.element_size()
        elif isinstance(o, dict):
            items += len(o)
            todo += [*o.keys(), *o.values()]
        elif isinstance(o, (list, tuple, set, frozenset, deque)):
            items += len(o)
            todo += list(o)
        elif hasattr(o, "__dict__"):
            todo += list(vars(o).values())
    return total, items


@pytest.mark.slow
def test_long_stream_keeps_memory_flat():
    tracker = tiny_tracker(fine_threshold=0.05, anchor_cycle=0.05)    # nearly every match fails: lost, anchored
    tracker.classifier = None          # the cycle check and rollback alone: keeps 1,000 frames fast
    rng = np.random.default_rng(0)
    frames = [texture(64, 80, seed=s) for s in range(4)]
    session = tracker.online(np.array([[0, 20, 20], [0, 40, 30], [0, 60, 50]], np.float64))
    sizes, full = [], 0
    for t in range(1000):
        session.step(frames[int(rng.integers(4))])          # random jumps
        assert len(session.anchors.frames) <= tracker.options.rollback.max_anchors
        full += len(session.anchors.frames) == tracker.options.rollback.max_anchors
        if t % 10 == 9:
            sizes.append(held(session, stop=(S3Tracker,)))  # the session's own state: no weights
    assert full > 500                                       # the bound is what was reached, on most frames
    first, second = np.array(sizes[:50]), np.array(sizes[50:])            # frames 0-499, 500-999
    # a few fixed states (the anchors' lazy encodings filled or not), no growth: a leak of
    # even 100 bytes a frame would add 50 kB over the second half
    assert (second.max(axis=0) <= first.max(axis=0) * 1.1).all(), (first.max(axis=0), second.max(axis=0))


def _trained(**options) -> S3Tracker:
    """The packaged checkpoint (part of the installation: fail, never skip, without it)."""
    try:
        return S3Tracker(default_checkpoint(), options=staged(options))
    except Exception as exc:
        pytest.fail(f"default checkpoint unavailable: {exc}")


def test_trained_model_follows_motion():
    frames = shifting(10, step=3.0)
    q = np.array([[0, 50, 50], [0, 80, 64], [0, 100, 80]], np.float64)
    tracks, visible = _trained(visibility=False).track(frames, q)
    expected = q[:, 1:] + np.array([3.0 * 9, 0])
    assert np.abs(tracks[-1] - expected).max() < 2.0
    assert visible.all()


@pytest.mark.slow
def test_cycle_check_flags_an_occluded_point_and_rollback_refinds_it():
    # a grey instrument covers the point's tissue on frames 4..8 while the texture keeps moving
    step = 2.0
    box = lambda t: (40, 30, 120, 90) if 4 <= t <= 8 else None
    frames = shifting(14, step=step, occlude=box)
    q = np.array([[0, 70, 60]], np.float64)
    truth = q[0, 1:] + np.array([step * 13, 0])
    tracks, visible = make_tracker("s3").track(frames, q)
    assert not visible[5:8, 0].any()                        # judged hidden under the occluder
    assert visible[-1, 0]                                   # and visible again after it
    err_rollback = np.linalg.norm(tracks[-1, 0] - truth)
    chained, _ = make_tracker("s3-novis", fine=False).track(frames, q)    # chaining through the occluder
    err_chained = np.linalg.norm(chained[-1, 0] - truth)
    assert err_rollback < 3.0
    assert err_chained > 2 * err_rollback


@pytest.mark.parametrize("options", [{"refind_every": 0}, {"max_anchors": -1}, {"support_sigma": 0},
                                     {"slip_threshold": -1}, {"milestone_every": -1}, {"chain_step": -1},
                                     {"antialias": -1}, {"redetect_every": -1}, {"consensus_tolerance": 0},
                                     {"consensus_share": 1.5}, {"own_after": -1}])
def test_bad_rollback_support_and_milestone_options_are_refused(options):
    with pytest.raises(InputError):
        make_tracker("s3", **options)


def test_milestone_reference_moves_only_every_k_frames():
    """The milestone reference is the chained one as it stood at the last multiple of
    milestone_every; in between it stays while the chained one follows the tissue."""
    session = _trained(milestone_every=4, visibility=False).online(np.array([[0, 60, 60], [0, 90, 70]], np.float64))
    previous = None
    for t, frame in enumerate(shifting(10, step=2.0)):
        session.step(frame)
        m, c = session.fine.mref.xy.clone(), session.fine.cref.xy.clone()
        if t % 4 == 0:
            assert torch.equal(m, c)
        else:
            assert torch.equal(m, previous) and not torch.equal(m, c)
        previous = m
    assert session.fine.cref.xy[0, 0] > session.fine.mref.xy[0, 0] + 1.0      # frame 9's reference, frame 8's milestone


def test_the_chained_reference_moves_only_once_the_point_has_moved_chain_step_samples():
    """With chain_step, a point's chained reference stays on its frame until the point's
    position is that many fine samples away, then moves to the current frame."""
    session = _trained(chain_step=6.0, visibility=False).online(np.array([[0, 60, 60]], np.float64))
    limit = 6.0 * session.nets.fine.step(160)                  # shifting(): 160 px wide, 1.5 px
    moves = 0
    for frame in shifting(12, step=0.5):
        before = None if session.fine.cref is None else session.fine.cref.xy[0].numpy().copy()
        session.step(frame)
        if before is None:
            continue
        away = np.linalg.norm(session.xy[0] - before)
        if np.array_equal(session.fine.cref.xy[0].numpy(), before):
            assert away < limit
        else:
            moves += 1
            assert away >= limit and np.allclose(session.fine.cref.xy[0].numpy(), session.xy[0])
    assert 1 <= moves <= 5                                   # 5.5 px of motion: not on every frame


@pytest.mark.parametrize("width, antialias, sigma", [(1280, 1.0, 3 ** 0.5), (1280, 2.0, 2 * 3 ** 0.5),
                                                     (1280, 0.0, 0.0), (640, 1.0, 0.0)])
def test_the_fine_stage_samples_a_frame_low_passed_where_its_samples_are_sparser_than_pixels(width, antialias, sigma):
    """antialias: Gaussian sigma = antialias x sqrt(step^2 - 1) px before the fine stage
    samples a frame every step = width / 640 px; none at one sample a pixel (as in training)."""
    frame = texture(96, width, seed=5)
    session = _trained(antialias=antialias, visibility=False).online(np.array([[0, 40, 40]], np.float64))
    session.step(frame)
    expected = cv2.GaussianBlur(frame, (0, 0), sigma) if sigma else frame
    seen = (session.prev.full[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    np.testing.assert_array_equal(seen, expected)
    assert sigma == 0 or np.abs(seen.astype(int) - frame).mean() > 1    # the blur is not a no-op


def _knocked_off(tracker: S3Tracker, hide: bool):
    """A 4x3 grid on a texture shifting 3 px a frame (8 frames, 640x512); point 0 is knocked
    40 px off its tissue at frame 5 (a slip, say), and judged hidden there if `hide` ->
    (the session, point 0's end error px, its visibility per frame (T,) bool)."""
    step = 3.0
    xs, ys = np.meshgrid(np.linspace(120, 520, 4), np.linspace(120, 390, 3))
    q = np.stack([np.zeros(xs.size), xs.ravel(), ys.ravel()], 1)
    session, seen = tracker.online(q), []
    for t, frame in enumerate(shifting(8, width=640, height=512, step=step)):
        if t == 5:
            session.xy[0] += [0, 40]
            if hide:
                session.found[0] = session.visible[0] = False      # what steers recovery, and the flag
        xy, visible = session.step(frame)
        seen.append(visible[0])
    return session, float(np.linalg.norm(xy[0] - (q[0, 1:] + [step * 7, 0]))), np.array(seen)


def test_a_hidden_point_off_its_tissue_is_re_detected_from_its_query_frame():
    """Re-detection: the points of a query frame agree on one motion (the texture shifts), so
    a hidden point knocked off its tissue is found again where that motion carries it, and is
    visible there; without re-detection it stays where it was knocked to, not found."""
    for every in (2, 0):
        session, err, seen = _knocked_off(_trained(redetect_every=every), hide=True)
        if every:
            assert err < 1.0 and seen[-1], err
            assert len(session.redetection.query_enc) == 1
        else:
            assert err > 30 and not session.found[0], err       # not re-found (the reported flag may come
            assert not session.redetection.query_enc                      # back on a look-alike: refind_frames)


def test_re_detection_serves_one_query_frame_per_try_in_turn(monkeypatch):
    """Points queried on two frames: each try re-detects from one of them, alternately, so
    the cost does not grow with the number of query frames."""
    served = []
    real = S3Session._redetect
    monkeypatch.setattr(S3Session, "_redetect", lambda self, q, cur: served.append((self.t, q)) or real(self, q, cur))
    xs, ys = np.meshgrid(np.linspace(30, 130, 4), np.linspace(30, 100, 2))
    grid = np.stack([xs.ravel(), ys.ravel()], 1)
    q = np.concatenate([np.c_[np.zeros(8), grid], np.c_[np.ones(8), grid + 3]])
    _trained().track(shifting(9, step=1.0), q)
    assert [t for t, _ in served] == [2, 4, 6, 8]
    assert [f for _, f in served] == [1, 0, 1, 0]


def test_at_most_max_query_frames_keep_their_encoding_the_newest():
    xs, ys = np.meshgrid(np.linspace(30, 130, 4), np.linspace(30, 100, 2))
    grid = np.stack([xs.ravel(), ys.ravel()], 1)
    q = np.concatenate([np.c_[np.full(8, t), grid + t] for t in range(5)])     # 8 points on each of frames 0-4
    session = _trained(max_query_frames=3).online(q)
    for frame in shifting(6, step=1.0):
        session.step(frame)
    assert sorted(session.redetection.query_enc) == [2, 3, 4]
    with pytest.raises(InputError, match="max_query_frames"):
        make_tracker("s3", max_query_frames=0)


def test_a_visible_point_off_the_consensus_is_re_detected_only_with_redetect_visible():
    """A point knocked off its tissue that is still judged visible (here the checks cannot
    lose it: no forward-backward limit, no classifier floor) has left the motion its query
    frame's points agree on: with `redetect_visible` (the default) it is found again where
    that motion carries it; with re-detection of hidden points only it stays off."""
    for redetect_visible in (True, False):
        tracker = _trained(redetect_visible=redetect_visible, fine_threshold=float("inf"), classifier_threshold=0.0)
        _, err, seen = _knocked_off(tracker, hide=False)
        assert seen.all()
        assert (err < 1.0) if redetect_visible else (err > 30), (redetect_visible, err)


@pytest.mark.parametrize("options, encodes", [({"guess": "velocity"}, 0), ({"guess": "coarse"}, 8)])
def test_the_velocity_guess_needs_no_coarse_encoding(options, encodes, monkeypatch):
    """With the velocity guess, points that all have neighbours are guessed from their
    neighbours' last motion, so the coarse network never runs; the coarse guess (the
    default) encodes every frame; without the fine stage the velocity guess would do
    nothing (the coarse match is then the motion) and is refused."""
    tracker = _trained(visibility=False, **options)
    calls = []
    real = tracker.model.encode
    monkeypatch.setattr(tracker.model, "encode", lambda x: calls.append(1) or real(x))
    ys, xs = np.mgrid[50:91:20, 50:111:30]
    q = np.stack([np.zeros(xs.size), xs.ravel(), ys.ravel()], 1).astype(np.float64)
    tracks, visible = tracker.track(shifting(8, step=2.0), q)
    assert len(calls) == encodes
    np.testing.assert_allclose(tracks[-1], q[:, 1:] + [14.0, 0.0], atol=1.5)
    assert visible.all()
    with pytest.raises(InputError, match="guess"):
        S3Options(guess="velocity", fine=False)


def test_options_are_keyword_only_frozen_and_checked():
    with pytest.raises(TypeError):
        S3Tracker.load(default_checkpoint(), "cpu")            # the device can no longer pass for a path
    with pytest.raises(TypeError):
        S3Tracker(default_checkpoint(), "cpu")
    options = S3Options(refine=True)
    with pytest.raises(AttributeError):
        options.refine = False                                  # frozen
    with pytest.raises(InputError):
        S3Options(references="sideways")
    with pytest.raises(InputError):
        S3Options(guess="sideways")
    with pytest.raises(InputError):
        make_tracker("s3", no_such_option=1)
    assert make_tracker("s3-lk", fine=False).options == S3Options(refine=True, fine=False)


def test_refinement_takes_its_lucas_kanade_settings_from_the_options():
    from s3tracker.tracking.classical import LKSettings
    from s3tracker.tracking.s3.groups import REFINE_LK

    frames = shifting(4)
    q = np.array([[0, 40, 40], [0, 90, 60]], np.float64)
    base = tiny_tracker(visibility=False, fine=False, refine=True).track(frames, q).tracks
    same = tiny_tracker(visibility=False, fine=False, refine=True, lk=REFINE_LK).track(frames, q).tracks
    np.testing.assert_array_equal(base, same)
    other = tiny_tracker(visibility=False, fine=False, refine=True,
                         lk=LKSettings(win_size=5, max_level=0, max_iter=1, eps=1.0)).track(frames, q).tracks
    assert not np.array_equal(base, other)
    with pytest.raises(InputError):
        LKSettings(win_size=1)


SIGMA = 0.2 * 640                                                # support_sigma 0.2 at 640 px wide


def test_carried_points_move_with_the_weighted_median_of_their_neighbours():
    old = np.array([[100, 100], [140, 100], [100, 140], [140, 140], [120, 120]], np.float32)
    new = old + np.array([5.0, -2.0], np.float32)
    new[4] += [40, 40]                                           # one neighbour dragged by an instrument
    at = np.array([[120, 110], [600, 600]], np.float32)
    out = carried(old, new, np.ones(5, bool), at, SIGMA)
    np.testing.assert_allclose(out[0], at[0] + [5, -2])           # the median ignores the outlier
    assert np.isnan(out[1]).all()                                 # no neighbour within reach: no support
    moved = np.array([True, True, True, True, False])             # only points that stayed visible carry
    np.testing.assert_allclose(carried(old, new, moved, at[:1], SIGMA), at[:1] + [5, -2])


def test_carried_can_leave_each_point_out():
    old = np.array([[100, 100], [110, 100], [120, 100]], np.float32)
    new = old + [[3, 0], [3, 0], [30, 0]]
    out = carried(old, new, np.ones(3, bool), old, SIGMA, exclude_self=True)
    np.testing.assert_allclose(out[2], old[2] + [3, 0])           # the third is predicted by the other two
    alone = carried(old[:1], new[:1], np.ones(1, bool), old[:1], SIGMA, exclude_self=True)
    assert np.isnan(alone).all()                                  # a lone point has nobody to follow


def test_a_direct_match_that_undoes_drift_is_not_a_slip():
    start = np.array([[100, 100], [140, 100], [100, 140], [140, 140], [120, 120]], np.float32)
    query_t = np.zeros(5, np.int64)
    limit = S3Options().neighbours.slip_threshold * tiny_tracker().fine.step(640)
    truth = start + [30, 10]                                     # where the tissue is now
    drift = np.array([[2, 0], [-2, 1], [0, -2], [1, 2], [-1.5, -1.5]], np.float32) * limit
    old, new = truth - [1, 0] + drift, truth.copy()              # chained tracks drifted apart
    on = np.ones(5, bool)
    slip, pred = slipped(old, new, on, np.zeros(5, bool), start, query_t, limit, SIGMA)
    assert slip.all()                                            # each jump leaves its neighbours' moves
    new[4] += [3 * limit, 0]                                     # ... one direct match on a look-alike
    slip, _ = slipped(old, new, on, np.ones(5, bool), start, query_t, limit, SIGMA)
    np.testing.assert_array_equal(slip, [False, False, False, False, True])
    new[4], query_t[4] = truth[4], 3                           # points queried on another frame
    slip, _ = slipped(old, new, on, np.ones(5, bool), start, query_t, limit, SIGMA)    # do not vouch for it
    np.testing.assert_array_equal(slip, [False, False, False, False, True])


@pytest.mark.slow
def test_neighbours_carry_occluded_points_and_they_are_found_again():
    # a grey instrument covers a band of the moving texture on frames 4..9; points outside
    # it keep moving, so the hidden ones are carried with them and found again after it
    step = 2.0
    box = lambda t: (60, 0, 110, 128) if 4 <= t <= 9 else None
    frames = shifting(16, step=step, occlude=box)
    xs, ys = np.meshgrid([20, 40, 70, 85, 115, 125], [40, 64, 90])
    q = np.stack([np.zeros(xs.size), xs.ravel(), ys.ravel()], 1).astype(np.float64)
    moving = q[None, :, 1:] + np.arange(len(frames))[:, None, None] * np.array([step, 0])    # (T, N, 2) truth
    under = (q[:, 1] >= 70) & (q[:, 1] <= 85)                    # passes under the instrument
    tracks, visible = make_tracker("s3").track(frames, q)
    assert (~visible[5:9][:, under]).any(axis=0).all()            # each is judged hidden for a while
    assert visible[-1, under].all()                               # and visible again after it
    err = np.linalg.norm(tracks[-1] - moving[-1], axis=1)
    assert err.max() < 3.0, err

    def during(tr):                                               # error px of the hidden points, frames 5-9
        return np.linalg.norm(tr[5:10] - moving[5:10], axis=-1)[:, under]

    assert during(tracks).max() < 3.0                             # carried with the tissue while hidden
    alone, _ = make_tracker("s3", support=False).track(frames, q)
    assert during(alone).mean() > 3 * during(tracks).mean()       # without support they are not
    novis, flags = make_tracker("s3-novis").track(frames, q)      # the flag does not move a point; recovery
    assert np.abs(tracks - novis).max() < 1.5                     # of the points judged lost may, a little
    assert np.linalg.norm(tracks - moving, axis=-1).mean() <= np.linalg.norm(novis - moving, axis=-1).mean() + 0.01
    assert flags.all() and not visible.all()


def _tinted(frames: int = 24, width: int = 160, height: int = 128, blue_loss: float = 0.5) -> np.ndarray:
    """(T, H, W, 3) texture moving right 1 px a frame while its light turns slowly yellow
    (blue down by `blue_loss` over the clip): a real change of look, no occluder."""
    big = texture(height + 40, width + 40 + frames + 4, seed=3)
    out = []
    for t in range(frames):
        m = np.float32([[1, 0, t], [0, 1, 0]])
        f = cv2.warpAffine(big, m, (big.shape[1], big.shape[0]))[20:20 + height, 20:20 + width].astype(np.float32)
        f[..., 2] *= 1 - blue_loss * t / (frames - 1)
        out.append(f.astype(np.uint8))
    return np.stack(out)


def _instrument_error(seed: int, frames: int):
    """A validation clip (320x256) with an instrument in view -> error(**options): the mean
    error px of its instrument points, tracked by `s3` with those options beside 16 tissue
    points."""
    from s3tracker.data.synthetic import instrument_points, render_clip

    clip = render_clip(seed, frames, 320, 256, points=16)
    queries, truth, _ = instrument_points(clip)
    both = np.concatenate([clip.queries, queries])
    n = len(clip.queries)

    def error(**options) -> float:
        tracks = make_tracker("s3", **options).track(clip.frames, both).tracks
        return np.linalg.norm(tracks[:, n:] - truth, axis=2).mean()

    return error


def test_a_point_on_an_instrument_keeps_its_own_matches_by_alike_motion_or_colour_own_after_or_its_own_track():
    error = _instrument_error(905, 16)
    dragged = error(own_track=False)                              # by distance alone the tissue drags them
    assert error(own_track=False, motion_tau=2.5) < dragged / 2
    assert error(own_track=False, colour_sigma=10.0) < dragged / 2  # carried by the other points on metal
    assert error(own_track=False, own_after=2) < min(dragged / 2, 5)
    assert error() < min(dragged / 2, 5)                          # the default: each keeps its own track


def test_a_point_whose_own_track_won_keeps_moving_on_its_own():
    error = _instrument_error(906, 24)                            # its instrument moves off the tissue's motion
    assert error() < 0.85 * error(own_moves=False)                # else each win is dragged back by the tissue


def test_a_point_whose_look_changes_slowly_stays_visible_with_its_recent_look():
    frames = _tinted()
    q = np.array([[0, x, y] for x in (40, 80, 110) for y in (40, 64, 90)], np.float64)
    old = _trained(appearance_lag=0, refind_frames=0).track(frames, q)
    new = _trained(appearance_lag=1, refind_frames=0).track(frames, q)
    assert old.visible[-1].mean() <= 0.2                  # the query patch alone: the tint reads as hidden
    assert new.visible[-1].mean() >= 0.5                   # the last sure look follows the tint
    assert np.array_equal(old.tracks[:2], new.tracks[:2])


def test_the_recent_look_follows_a_point_seen_at_recent_threshold():
    frames = _tinted(blue_loss=0.9)             # a strong tint, which a look seen at 0.97 cannot keep up with
    q = np.array([[0, x, y] for x in (40, 80, 110) for y in (40, 64, 90)], np.float64)

    def run(bar):
        res = _trained(recent_threshold=bar, appearance_lag=2).track(frames, q)
        return res.tracks, res.visible[-1].mean()

    (strict, strict_vis), (kept, kept_vis) = run(0.97), run(0.5)
    assert kept_vis >= 0.8 and kept_vis > strict_vis + 0.2     # a look seen at 0.5 keeps up with the tint
    assert np.array_equal(strict, kept)                        # the flag only: no position moves


def test_visible_prob_is_reported_and_agrees_with_the_flags():
    frames = shifting(8, step=2.0)
    q = np.array([[0, 50, 50], [0, 80, 64], [3, 100, 80]], np.float64)
    res = _trained().track(frames, q)
    prob = res.visible_prob
    assert prob.shape == (8, 3) and prob.dtype == np.float32
    assert ((prob >= 0) & (prob <= 1)).all()
    assert (prob[:3, 2] == 0).all() and prob[3, 2] == 1.0 and prob[0, :2].tolist() == [1.0, 1.0]
    assert (prob[res.visible] >= S3Options().check.classifier_threshold).all()    # visible -> at least the bar
    lk = make_tracker("lk").track(frames, q)
    assert np.array_equal(lk.visible_prob, lk.visible.astype(np.float32))   # no classifier: the flag


class ScheduledClassifier:
    """Stands in for the visibility classifier: every point's probability on frame t is
    schedule[t] (whatever the patches), so the decision's logic is seen alone."""

    def __init__(self, real, schedule: list[float]):
        self.patch_size, self.config, self.schedule, self.session = real.patch_size, real.config, schedule, None

    def probability(self, ref: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
        return torch.full((len(ref),), self.schedule[self.session.t])


def _scheduled(schedule: list[float], frames: np.ndarray, q: np.ndarray, reporter: list[float] | None = None,
               **options):
    """Track with the tracker's classifier, and its reporter (the reported flag's), replaced by
    `ScheduledClassifier`s of `schedule` (the reporter's: `reporter`, default the same)
    -> (tracks (T, N, 2), visible (T, N), the session)."""
    tracker = _trained(**options)
    fakes = [ScheduledClassifier(tracker.classifier, s) for s in (schedule, reporter or schedule)]
    tracker.classifier, tracker.reporter = fakes
    session = fakes[0].session = fakes[1].session = tracker.online(q)
    steps = [session.step(f) for f in frames]
    return np.stack([s[0] for s in steps]), np.stack([s[1] for s in steps]), session


def test_a_point_either_classifier_sees_is_reported_visible_and_the_reporter_moves_no_position():
    frames = shifting(10, step=1.0)
    q = np.array([[0, 60, 50], [0, 90, 70], [0, 110, 60]], np.float64)
    assert _trained().reporter is not None                 # the packaged reporter, apart from the classifier
    xy_low, vis_low, low = _scheduled([0.2] * 10, frames, q, reporter=[0.2] * 10)
    xy_high, vis_high, high = _scheduled([0.2] * 10, frames, q, reporter=[0.99] * 10)
    _, vis_either, _ = _scheduled([0.99] * 10, frames, q, reporter=[0.2] * 10)
    assert not vis_low[1:].any() and vis_high.all() and vis_either.all()
    assert (low.visible_prob[1:] <= np.float32(0.2)).all() and (high.visible_prob[1:] == np.float32(0.99)).all()
    assert not low.found.any() and np.array_equal(low.found, high.found)     # recovery reads the classifier alone
    assert np.array_equal(xy_low, xy_high)


def test_a_classifier_of_ones_own_serves_the_reported_flag_too():
    from s3tracker.model.checkpoint import PACKAGED, packaged

    own = packaged(PACKAGED["report"])                      # any classifier checkpoint stands in for one's own
    assert S3Tracker.load(visibility_checkpoint=own).reporter is None
    assert S3Tracker.load(report_checkpoint=packaged(PACKAGED["visibility"])).reporter is None


def test_a_hidden_point_seen_for_refind_frames_in_a_row_is_visible_again_and_positions_do_not_change():
    frames = shifting(12, step=1.0)
    q = np.array([[0, 60, 50], [0, 90, 70]], np.float64)
    schedule = [1.0] * 4 + [0.1] * 3 + [0.8] * 5          # hidden on 4-6, then seen at 0.8 (< the 0.97 bar)
    xy_old, vis_old, _ = _scheduled(schedule, frames, q, appearance_lag=0, refind_frames=0)
    xy_new, vis_new, session = _scheduled(schedule, frames, q, appearance_lag=0, refind_frames=3)
    assert vis_old[:4].all() and not vis_old[4:].any()      # the bar alone: hidden for good
    assert not vis_new[4:9].any() and vis_new[9:].all()     # back on the third frame in a row at 0.8
    assert not session.found[:].any()                        # recovery still asks for the bar
    assert np.array_equal(xy_old, xy_new)                    # the reported flag moves no position


def test_new_decision_options_are_checked():
    for bad in ({"appearance_lag": -1}, {"refind_frames": -2}, {"appearance_lag": 1.5}):
        with pytest.raises(InputError):
            S3Options(**bad)


def test_a_sure_look_outweighs_a_failed_cycle_check_only_in_the_reported_flag(monkeypatch):
    frames = shifting(8, step=1.0)
    q = np.array([[0, 60, 50], [0, 90, 70]], np.float64)
    match = Matcher.match

    def inconsistent(self, *args, **kwargs):             # every cycle check fails, rollback's too
        m = match(self, *args, **kwargs)
        return m._replace(ok=np.zeros_like(m.ok), fine=m.fine._replace(fb=np.full_like(m.fine.fb, np.inf)))

    monkeypatch.setattr(Matcher, "match", inconsistent)
    xy_on, vis_on, on = _scheduled([0.99] * 8, frames, q)
    xy_off, vis_off, off = _scheduled([0.99] * 8, frames, q, cycle_override=False)
    assert vis_on[1:].all() and not vis_off[1:].any()
    assert not on.found.any() and not off.found.any()     # recovery still sees the failed check
    assert np.array_equal(xy_on, xy_off)
    assert (on.visible_prob == np.float32(0.99)).all() and (off.visible_prob == 0).all()


@pytest.mark.parametrize("missing, stage", [("fine.safetensors", "fine stage"),
                                            ("visibility.safetensors", "visibility classifier"),
                                            ("visibility_report.safetensors", "reported flag's classifier")])
def test_a_missing_packaged_stage_is_an_error_not_a_weaker_tracker(missing, stage, monkeypatch, tmp_path):
    import s3tracker.tracking.s3.tracker as s3

    packaged = s3.packaged
    monkeypatch.setattr(s3, "packaged", lambda name: tmp_path / name if name == missing else packaged(name))
    with pytest.raises(InputError, match=f"packaged {stage} is missing"):
        S3Tracker.load()
    off = {"fine": False} if stage == "fine stage" else {"visibility": False}
    if missing == "visibility_report.safetensors":
        assert S3Tracker.load(report_checkpoint=packaged("visibility.safetensors")).reporter is None
    assert S3Tracker.load(options=S3Options(**off))              # asked for explicitly: fine


def test_with_the_polish_the_chained_reference_stands_where_the_point_is_reported():
    """s3-lk: the Lucas-Kanade polish moves the fine match; the point chains on from the
    reported (polished) position, not from the fine stage's (issue 25's defect)."""
    session = _trained(refine=True, chain_step=0.0).online(np.array([[0, 50, 50], [0, 80, 64], [0, 110, 80]],
                                                                       np.float64))
    for t, frame in enumerate(shifting(6, step=1.5)):
        xy, _ = session.step(frame)
        if t:
            np.testing.assert_array_equal(session.fine.cref.xy.numpy(), xy)


def test_the_fine_check_at_another_position_measures_the_error_from_there():
    tracker = _trained(visibility=False)
    session = tracker.online(np.array([[0, 60, 60], [0, 90, 70]], np.float64))
    frames = shifting(2, step=2.0)
    session.step(frames[0])
    cur = session._read(frames[1])
    m = session.fine.match(np.arange(2), cur.full, np.float32([[62, 60], [92, 70]]), chained=True)
    same = session.fine.at(m, cur.full, np.arange(2), m.xy)
    np.testing.assert_allclose(same.fb, m.fb, atol=0.5 * session.geo.sample_px)
    away = (m.xy[1:] + [0, 12]).astype(np.float32)                 # 12 px off: the check fails (2 samples)
    off = session.fine.at(m, cur.full, np.array([1]), away)
    assert off.fb[0] > 2 * session.geo.sample_px and np.array_equal(off.ref.xy.numpy(), away)


def test_a_slipped_point_is_judged_where_its_neighbours_put_it(monkeypatch):
    """A point whose match slips (here: forced 100 px off, onto open texture, and called sure
    there) is put where its neighbours carry it, under an instrument (a grey shaded shaft),
    and is judged there: hidden, not visible by the refused match's verdict (issue 25's defect)."""
    step = 3.0
    frames = shifting(8, width=640, height=512, step=step)
    shade = 110 + 90 * np.sin(np.linspace(0, np.pi, 80)) ** 2    # a cylinder's shading across it
    tool = np.repeat(np.repeat(shade[None, :, None], 80, 0), 3, 2).astype(np.uint8)      # over point 0
    for t in range(4, 8):
        x0 = int(120 + step * t - 40)
        frames[t, 80:160, x0:x0 + 80] = tool
    xs, ys = np.meshgrid(np.linspace(120, 520, 4), np.linspace(120, 390, 3))
    q = np.stack([np.zeros(xs.size), xs.ravel(), ys.ravel()], 1)
    real, sessions = Matcher.match, []

    def off(self, pair, gray0, frame, start, idx, chained=True, guess=None):
        m = real(self, pair, gray0, frame, start, idx, chained, guess)
        k = np.flatnonzero(idx == 0)
        if chained and sessions[0].t >= 4 and len(k):
            m.xy[k] += [0, 100]
            m.ok[k], m.prob[k] = True, 0.99
        return m

    monkeypatch.setattr(Matcher, "match", off)
    session = _trained().online(q)
    sessions.append(session)
    seen = [session.step(f) for f in frames]
    tracks, visible = np.stack([s[0] for s in seen]), np.stack([s[1] for s in seen])
    truth = q[0, 1:] + [step * 7, 0]
    assert np.linalg.norm(tracks[-1, 0] - truth) < 3.0           # put where the tissue is
    assert not visible[4:, 0].any() and visible[4:, 1:].all()    # and judged there: under the box
