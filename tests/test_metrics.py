"""Hand-computed checks of s3tracker.eval.metrics (STIR, TAP-Vid, latency)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from s3tracker.eval.metrics import (
    STIR_THRESHOLDS,
    StirClipScore,
    evaluation_mask,
    latency_summary,
    mean_metrics,
    nearest_distances,
    sample_queries,
    stir_clip_distances,
    stir_clip_score,
    stir_control_distances,
    stir_summary,
    tapvid_metrics,
)

# ------------------------------------------------------------------------------ STIR


def test_nearest_distances_unequal_counts():
    pred = np.array([[0.0, 0.0], [10.0, 0.0], [100.0, 100.0]])  # N = 3
    gt = np.array([[3.0, 4.0], [10.0, 1.0]])  # M = 2
    d = nearest_distances(pred, gt)
    assert d.shape == (3,)
    np.testing.assert_allclose(d, [5.0, 1.0, math.hypot(90.0, 99.0)])
    # More ground truth than predictions: each prediction still picks its own nearest,
    # and two predictions may share the same ground-truth point.
    d2 = nearest_distances(np.array([[3.0, 4.0], [3.0, 5.0]]), np.vstack([gt, [[50.0, 50.0]]]))
    np.testing.assert_allclose(d2, [0.0, 1.0])


def test_nearest_distances_empty():
    assert nearest_distances(np.zeros((3, 2)), np.zeros((0, 2))).shape == (0,)
    assert nearest_distances(np.zeros((0, 2)), np.ones((2, 2))).shape == (0,)
    assert nearest_distances(np.zeros((2, 2)), []).shape == (0,)
    with pytest.raises(ValueError):
        nearest_distances(np.zeros((3, 3)), np.zeros((1, 2)))


def test_stir_ties_at_threshold_count():
    d = np.array([4.0, 8.0, 16.0, 32.0, 64.0, 64.5])
    s = stir_summary([d])
    assert s["acc"] == {"4": 1 / 6, "8": 2 / 6, "16": 3 / 6, "32": 4 / 6, "64": 5 / 6}
    assert s["delta_avg"] == pytest.approx(np.mean([1, 2, 3, 4, 5]) / 6)
    assert s["n_points"] == 6 and s["n_clips"] == 1


def test_stir_epe_averaged_over_clips_not_pooled():
    a = np.array([0.0, 0.0, 0.0])  # clip mean 0
    b = np.array([10.0])  # clip mean 10
    s = stir_summary([a, b])
    assert s["epe"] == pytest.approx(5.0)  # (0 + 10) / 2
    assert s["epe"] != pytest.approx(np.mean(np.concatenate([a, b])))  # pooled: 2.5
    # Accuracies are pooled over points: 3 of 4 within 4 px, all within 16 px.
    assert s["acc"]["4"] == pytest.approx(0.75)
    assert s["acc"]["8"] == pytest.approx(0.75)
    assert s["acc"]["16"] == pytest.approx(1.0)
    assert s["n_points"] == 4 and s["n_clips"] == 2


def test_stir_empty_clip_contributes_nothing():
    pred = np.array([[0.0, 0.0]])
    empty = stir_clip_distances(pred, np.zeros((0, 2)))
    s = stir_summary([np.array([2.0]), empty])
    assert s["n_clips"] == 1 and s["n_clips_empty"] == 1 and s["n_points"] == 1
    assert s["epe"] == 2.0 and s["acc"]["4"] == 1.0
    none = stir_summary([empty])
    assert none["n_points"] == 0 and math.isnan(none["delta_avg"]) and math.isnan(none["epe"])


def test_stir_resolution_scaling():
    # A clip at 640 px width: 3 px there is 6 px at 1280 -> fails 4, passes 8.
    pred = np.array([[0.0, 0.0]])
    gt = np.array([[3.0, 0.0]])
    d = stir_clip_distances(pred, gt, width=640)
    np.testing.assert_allclose(d, [6.0])
    s = stir_summary([d])
    assert s["acc"]["4"] == 0.0 and s["acc"]["8"] == 1.0
    assert s["epe"] == pytest.approx(6.0)
    np.testing.assert_allclose(stir_clip_distances(pred, gt), [3.0])  # default 1280
    with pytest.raises(ValueError):
        stir_clip_distances(pred, gt, width=0)


def test_stir_control_and_perfect():
    start = np.array([[100.0, 100.0], [200.0, 200.0]])
    gt_end = np.array([[100.0, 110.0], [205.0, 200.0], [400.0, 400.0]])
    control = stir_control_distances(start, gt_end)
    np.testing.assert_allclose(control, [10.0, 5.0])
    s = stir_summary([control])
    assert s["acc"] == {"4": 0.0, "8": 0.5, "16": 1.0, "32": 1.0, "64": 1.0}
    assert s["delta_avg"] == pytest.approx(3.5 / 5)
    assert s["epe"] == pytest.approx(7.5)
    perfect = stir_summary([stir_clip_distances(gt_end[:2], gt_end)])
    assert perfect["delta_avg"] == 1.0 and perfect["epe"] == 0.0
    assert all(v == 1.0 for v in perfect["acc"].values())


def test_stir_clip_score_and_json():
    score = stir_clip_score(np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([[0.0, 2.0]]), width=2560)
    assert isinstance(score, StirClipScore)
    assert score.n_pred == 2 and score.n_gt == 1
    np.testing.assert_allclose(score.distances, [1.0, 0.5 * math.sqrt(2)])
    assert score.epe == pytest.approx((1.0 + 0.5 * math.sqrt(2)) / 2)
    s = stir_summary([score])
    assert list(s["acc"]) == [str(t) for t in STIR_THRESHOLDS]
    json.dumps(s)  # JSON-ready
    assert all(type(v) is float for v in s["acc"].values())
    assert type(s["n_points"]) is int and type(s["epe"]) is float


# --------------------------------------------------------------------------- TAP-Vid


def test_evaluation_mask_first_vs_strided():
    q = np.array([[0.0, 1.0, 1.0], [2.0, 1.0, 1.0]])
    first = evaluation_mask(q, 4, "first")
    strided = evaluation_mask(q, 4, "strided")
    np.testing.assert_array_equal(first.T, [[0, 1, 1, 1], [0, 0, 0, 1]])
    np.testing.assert_array_equal(strided.T, [[0, 1, 1, 1], [1, 1, 0, 1]])
    with pytest.raises(ValueError):
        evaluation_mask(q, 4, "bogus")
    with pytest.raises(ValueError):
        evaluation_mask(np.array([[4.0, 0.0, 0.0]]), 4, "first")


def _static_video(T: int = 4, N: int = 2):
    gt = np.zeros((T, N, 2))
    gt[..., 0] = np.arange(N)[None, :] * 50.0 + 10.0
    gt[..., 1] = 20.0
    vis = np.ones((T, N), dtype=bool)
    q = np.concatenate([np.zeros((N, 1)), gt[0]], axis=1)
    return q, gt, vis


def test_tapvid_perfect_prediction():
    q, gt, vis = _static_video()
    vis[2, 1] = False
    m = tapvid_metrics(q, gt, vis, gt.copy(), vis.copy(), 256, 256)
    for k, v in m.items():
        assert v == 1.0, k
    assert set(m) == {
        "occlusion_accuracy",
        *(f"pts_within_{t}" for t in (1, 2, 4, 8, 16)),
        *(f"jaccard_{t}" for t in (1, 2, 4, 8, 16)),
        "average_jaccard",
        "average_pts_within_thresh",
        "delta_avg",
    }


def test_tapvid_tie_at_threshold_does_not_count():
    # One point, 2 frames, 'first': only frame 1 is scored; error exactly 4 px at 256.
    q = np.array([[0.0, 0.0, 0.0]])
    gt = np.zeros((2, 1, 2))
    pred = gt.copy()
    pred[1, 0] = [4.0, 0.0]
    vis = np.ones((2, 1), dtype=bool)
    m = tapvid_metrics(q, gt, vis, pred, vis, 256, 256)
    assert m["pts_within_4"] == 0.0 and m["pts_within_8"] == 1.0
    assert m["jaccard_4"] == 0.0 and m["jaccard_8"] == 1.0
    assert m["delta_avg"] == pytest.approx(2 / 5)
    assert m["average_jaccard"] == pytest.approx(2 / 5)


def test_tapvid_resolution_scaling():
    # At 512x1024 a (4, 8) px error is (2, 2) px at 256x256: distance 2*sqrt(2) ~ 2.83.
    q = np.array([[0.0, 0.0, 0.0]])
    gt = np.zeros((2, 1, 2))
    pred = gt.copy()
    pred[1, 0] = [4.0, 8.0]
    vis = np.ones((2, 1), dtype=bool)
    m = tapvid_metrics(q, gt, vis, pred, vis, width=512, height=1024)
    assert m["pts_within_2"] == 0.0 and m["pts_within_4"] == 1.0
    # Same error at 256x256 is 8.94 px: within 16 only.
    m256 = tapvid_metrics(q, gt, vis, pred, vis, width=256, height=256)
    assert m256["pts_within_8"] == 0.0 and m256["pts_within_16"] == 1.0


def test_tapvid_occlusion_accuracy_and_jaccard_fp_fn():
    # One point queried at frame 0, T = 5; scored frames 1..4 ('first').
    q = np.array([[0.0, 0.0, 0.0]])
    gt = np.zeros((5, 1, 2))
    pred = gt.copy()
    gt_vis = np.array([1, 1, 0, 1, 1], dtype=bool)[:, None]
    pred_vis = np.array([1, 1, 1, 0, 1], dtype=bool)[:, None]
    pred[4, 0] = [3.0, 0.0]  # visible both, 3 px off
    # frame 1: TP; frame 2: FP (gt occluded, pred visible); frame 3: FN (pred occluded);
    # frame 4: within 4/8/16 -> TP, else FP + FN.
    m = tapvid_metrics(q, gt, gt_vis, pred, pred_vis, 256, 256)
    assert m["occlusion_accuracy"] == pytest.approx(2 / 4)  # frames 1, 4 agree
    # position accuracy over gt-visible scored frames 1, 3, 4 (pred_visible ignored)
    assert m["pts_within_1"] == pytest.approx(2 / 3)
    assert m["pts_within_4"] == pytest.approx(1.0)
    # thr 1, 2: TP = 1 (frame 1), FP = 2 (frames 2, 4), FN = 2 (frames 3, 4) -> 1/5
    assert m["jaccard_1"] == pytest.approx(1 / 5)
    assert m["jaccard_2"] == pytest.approx(1 / 5)
    # thr 4, 8, 16: TP = 2, FP = 1, FN = 1 -> 2/4
    assert m["jaccard_4"] == pytest.approx(0.5)
    assert m["average_jaccard"] == pytest.approx((0.2 * 2 + 0.5 * 3) / 5)
    assert m["average_pts_within_thresh"] == m["delta_avg"]
    assert m["delta_avg"] == pytest.approx((2 / 3 * 2 + 3) / 5)


def test_tapvid_query_mode_changes_scored_frames():
    # Query at frame 2 of 4; prediction is wrong only at frame 0 (before the query).
    q = np.array([[2.0, 0.0, 0.0]])
    gt = np.zeros((4, 1, 2))
    pred = gt.copy()
    pred[0, 0] = [100.0, 0.0]
    vis = np.ones((4, 1), dtype=bool)
    first = tapvid_metrics(q, gt, vis, pred, vis, 256, 256, query_mode="first")
    strided = tapvid_metrics(q, gt, vis, pred, vis, 256, 256, query_mode="strided")
    assert first["pts_within_16"] == 1.0  # only frame 3 scored
    assert strided["pts_within_16"] == pytest.approx(2 / 3)  # frames 0, 1, 3
    # The query frame itself is never scored: an error there changes nothing.
    pred2 = gt.copy()
    pred2[2, 0] = [100.0, 0.0]
    m = tapvid_metrics(q, gt, vis, pred2, vis, 256, 256, query_mode="strided")
    assert m["delta_avg"] == 1.0


def test_tapvid_pred_visible_none_and_shapes():
    q, gt, vis = _static_video()
    m = tapvid_metrics(q, gt, vis, gt, None, 256, 256)
    assert m["occlusion_accuracy"] == 1.0
    with pytest.raises(ValueError):
        tapvid_metrics(q, gt, vis, gt[:, :1], vis, 256, 256)
    with pytest.raises(ValueError):
        tapvid_metrics(q[:1], gt, vis, gt, vis, 256, 256)


def test_mean_metrics_averages_per_video():
    a = {"delta_avg": 1.0, "average_jaccard": 0.5}
    b = {"delta_avg": 0.0, "average_jaccard": float("nan")}
    m = mean_metrics([a, b])
    assert m["delta_avg"] == 0.5  # per-video mean, not weighted by point count
    assert m["average_jaccard"] == 0.5  # NaN skipped
    assert mean_metrics([]) == {}


def test_mean_metrics_not_pooled_over_points():
    # Video 1: 1 point, perfect. Video 2: 3 points, all wrong. Per-video mean = 0.5.
    q1, gt1, vis1 = _static_video(T=3, N=1)
    q2, gt2, vis2 = _static_video(T=3, N=3)
    m1 = tapvid_metrics(q1, gt1, vis1, gt1, vis1, 256, 256)
    m2 = tapvid_metrics(q2, gt2, vis2, gt2 + 100.0, vis2, 256, 256)
    assert mean_metrics([m1, m2])["delta_avg"] == pytest.approx(0.5)


def test_sample_queries_first_and_strided():
    T, N = 7, 3
    # gt[t, n] = (t, 10 n) as (x, y): positions identify the frame and the track
    gt = np.zeros((T, N, 2))
    gt[..., 0] = np.arange(T)[:, None]
    gt[..., 1] = np.arange(N)[None, :] * 10.0
    vis = np.ones((T, N), dtype=bool)
    vis[:3, 1] = False  # track 1 first visible at frame 3
    vis[:, 2] = False  # track 2 never visible
    vis[5, 0] = False
    q, idx = sample_queries(gt, vis, mode="first")
    np.testing.assert_array_equal(idx, [0, 1])
    np.testing.assert_allclose(q, [[0, 0, 0], [3, 3, 10]])
    q, idx = sample_queries(gt, vis, mode="strided", stride=5)
    # frame 0: track 0; frame 5: track 1 (track 0 occluded there)
    np.testing.assert_array_equal(idx, [0, 1])
    np.testing.assert_allclose(q, [[0, 0, 0], [5, 5, 10]])
    q, idx = sample_queries(gt, vis, mode="strided", stride=3)
    np.testing.assert_array_equal(idx, [0, 0, 1, 0, 1])  # frames 0, 3, 3, 6, 6
    np.testing.assert_allclose(q[:, 0], [0, 3, 3, 6, 6])
    # The queries feed tapvid_metrics with gt re-indexed by track_index.
    m = tapvid_metrics(q, gt[:, idx], vis[:, idx], gt[:, idx], vis[:, idx], 256, 256, "strided")
    assert m["average_jaccard"] == 1.0
    empty_q, empty_idx = sample_queries(gt, np.zeros((T, N), bool), mode="first")
    assert empty_q.shape == (0, 3) and empty_idx.shape == (0,)


# --------------------------------------------------------------------------- latency


def test_latency_summary_skips_warmup():
    lat = np.array([500.0, 400.0, 10.0, 20.0, 30.0, 40.0])
    s = latency_summary(lat, warmup=2)
    assert s["n_frames"] == 4 and s["warmup"] == 2
    assert s["median"] == pytest.approx(25.0)
    assert s["mean"] == pytest.approx(25.0)
    assert s["p95"] == pytest.approx(np.percentile([10, 20, 30, 40], 95))  # 38.5
    assert s["p95"] == pytest.approx(38.5)
    assert s["p99"] == pytest.approx(39.7)
    assert s["stir_score"] == pytest.approx((39.7 + 38.5 + 25.0) / 3)      # the STIR challenge's bar: 200 ms
    assert s["fps"] == pytest.approx(40.0)
    json.dumps(s)


def test_latency_summary_short_uses_all():
    s = latency_summary(np.array([10.0, 30.0, 20.0]), warmup=5)
    assert s["n_frames"] == 3 and s["warmup"] == 0 and s["median"] == 20.0
    s = latency_summary(np.array([1.0] * 5 + [7.0]), warmup=5)  # exactly warmup + 1
    assert s["n_frames"] == 1 and s["median"] == 7.0
    e = latency_summary(np.zeros(0))
    assert e["n_frames"] == 0 and math.isnan(e["median"])
