"""benchmarks/roundtrip.py: the round trip's ground truth is exact, and the benchmark ranks
a real tracker above zero motion (tiny synthetic input, in memory)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import load_benchmark, texture

rt = load_benchmark("roundtrip")


def _video(frames: int = 24, width: int = 160, height: int = 128) -> np.ndarray:
    """(T, H, W, 3) uint8: a smooth texture drifting right and down, 0.8 / 0.4 px a frame."""
    big = texture(height + 40, width + 40, seed=3)
    out = []
    for t in range(frames):
        m = np.float32([[1, 0, -20 + 0.8 * t], [0, 1, -20 + 0.4 * t]])
        out.append(cv2.warpAffine(big, m, (width, height), flags=cv2.INTER_LINEAR))
    return np.stack(out)


@pytest.fixture(scope="module")
def clip():
    video = _video()
    forward = rt.forward_indices(len(video), 23)
    return rt.build_clip("synthetic", video[forward], forward, seed=0, points=64)


def _sample(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, 3) float32 of an (H, W, 3) image at points (N, 2)."""
    xy = np.asarray(xy, np.float32)
    return cv2.remap(img.astype(np.float32), xy[None, :, 0], xy[None, :, 1], cv2.INTER_LINEAR)[0]


def test_round_trip_order_returns_to_frame_zero():
    forward = rt.forward_indices(156, 60)
    order = rt.round_trip_indices(forward)
    assert forward[0] == 0 and np.all(np.diff(forward) == forward[1])
    assert len(order) <= 60 and len(order) == 2 * len(forward) - 1
    assert order[0] == order[-1] == 0 and order[len(forward) - 1] == forward[-1]
    assert len(rt.round_trip_indices(rt.forward_indices(10, 0))) == 19


def test_forward_warp_inverts_the_remap_map():
    warp = rt.make_warp(160, 128, seed=5, name="w")
    q = np.random.default_rng(0).uniform([20, 20], [140, 108], size=(50, 2))
    p = warp.forward(q, 1.0)
    src, _ = warp.backward(p, 1.0)
    assert np.abs(src - q).max() < 1e-9                       # B(W(q)) = q
    assert np.linalg.norm(p - q, axis=1).mean() > 2.0           # and the warp does move points
    mx, my = warp.maps(1.0)                                     # the remap maps are B itself
    ij = np.round(q).astype(int)
    src_q, _ = warp.backward(ij.astype(float), 1.0, jacobian=False)
    np.testing.assert_allclose(np.stack([mx[ij[:, 1], ij[:, 0]], my[ij[:, 1], ij[:, 0]]], 1), src_q, atol=1e-3)
    assert np.allclose(warp.forward(q, 0.0), q)                 # identity at strength 0


def test_ground_truth_end_shows_the_query_content(clip):
    first, last = clip.frames[0], clip.frames[-1]
    q, gt = clip.queries[:, 1:], clip.gt_end
    assert len(q) >= 24 and np.all(clip.queries[:, 0] == 0) and clip.source_index[-1] == 0
    assert clip.info["gt_displacement_px640"]["mean"] > 10      # zero motion must fail
    ref = _sample(first, q)
    err_gt = np.abs(_sample(last, gt) - ref).mean()
    err_still = np.abs(_sample(last, q) - ref).mean()
    err_wrong_way = np.abs(_sample(last, clip.warp.backward(q, 1.0)[0]) - ref).mean()
    assert err_gt < 1.5 and err_still > 5 * err_gt and err_wrong_way > 5 * err_gt
    # whole 9x9 patches around q and W_last(q) agree too (the warp is locally near-rigid)
    for (x, y), (u, v) in zip(q[:8], gt[:8]):
        a = cv2.getRectSubPix(first, (9, 9), (float(x), float(y))).astype(np.float32)
        b = cv2.getRectSubPix(last, (9, 9), (float(u), float(v))).astype(np.float32)
        assert np.abs(a - b).mean() < 3.0


def test_ground_truth_tracks_run_from_the_query_to_the_end(clip):
    gt = rt.gt_tracks(clip)
    assert gt.shape == (len(clip.frames), len(clip.queries), 2)
    np.testing.assert_allclose(gt[0], clip.queries[:, 1:], atol=1e-9)
    np.testing.assert_allclose(gt[-1], clip.gt_end, atol=1e-9)
    src, _ = clip.warp.backward(gt[5], float(rt.strengths(len(clip.frames))[5]), jacobian=False)
    np.testing.assert_allclose(src, clip.queries[:, 1:], atol=1e-6)        # B_s(W_s(q)) = q mid-sequence


def test_hidden_all_counts_point_frames_inside_after_the_query_frame():
    # S = 5 frames, N = 3 points in a 10 x 8 frame (inside: 0 <= x <= 9, 0 <= y <= 7)
    gt = np.full((5, 3, 2), 4.0)
    gt[2, 1] = (-0.5, 4.0)                     # point 1 is left of the frame at s = 2
    gt[3, 1] = (4.0, 7.5)                      # and below it at s = 3
    gt[4, 2] = (9.0, 7.0)                      # point 2 on the last pixel centre: still inside
    visible = np.ones((5, 3), bool)
    visible[0] = False                         # the query frame does not count
    visible[2, 1] = visible[3, 1] = False      # hidden while outside: not counted
    visible[1, 0] = visible[4, 0] = False      # hidden while inside: counted (2)
    visible[4, 2] = False                      # (3)
    assert rt.hidden_all_counts(visible, gt, 10, 8) == (3, 4 * 3 - 2)
    assert rt.hidden_all_counts(np.ones((5, 3), bool), gt, 10, 8) == (0, 10)
    assert rt.hidden_all_counts(np.zeros((1, 3), bool), gt[:1], 10, 8) == (0, 0)   # only the query frame
    with pytest.raises(ValueError):
        rt.hidden_all_counts(visible[:4], gt, 10, 8)


def test_palindrome_counts_mirrored_pairs_once_without_query_and_turn():
    # S = 7 (m = 3): the pairs are (1, 5) and (2, 4); s = 0 / 6 and the turn s = 3 are left out
    visible = np.ones((7, 2), bool)
    visible[0, :] = False                      # the query frame against the last: not a pair
    visible[3, 1] = False                      # the turn frame: not a pair
    assert rt.palindrome_counts(visible) == (0, 4)
    visible[1, 0] = False                      # (1, 5) disagree for point 0
    visible[4, 1] = False                      # (2, 4) disagree for point 1
    visible[2, 0] = visible[4, 0] = False      # (2, 4) both hidden for point 0: they agree
    assert rt.palindrome_counts(visible) == (2, 4)
    assert rt.palindrome_counts(np.ones((3, 5), bool)) == (0, 0)         # S = 3: no pair
    order = rt.round_trip_indices(np.arange(4))                          # and the pairs show one clip frame
    assert all(order[s] == order[len(order) - 1 - s] for s in range(1, (len(order) - 1) // 2))


def test_score_pools_the_visibility_counts_over_clips():
    d = [np.zeros(4), np.zeros(2)]
    lat = [np.ones(5), np.ones(5)]
    out = rt.score(d, [(1, 4), (0, 2)], lat, hidden_all=[(3, 10), (1, 30)], palindrome=[(1, 4), (0, 0)])
    assert out["hidden_at_end"] == pytest.approx(1 / 6)
    assert out["hidden_all"] == pytest.approx(4 / 40) and out["hidden_all_counts"] == [4, 40]
    assert out["palindrome_disagreement"] == pytest.approx(1 / 4) and out["palindrome_counts"] == [1, 4]
    single = rt.score(d[1:], [(0, 2)], lat[1:], hidden_all=[(1, 30)], palindrome=[(0, 0)])
    assert np.isnan(single["palindrome_disagreement"]) and single["hidden_all"] == pytest.approx(1 / 30)


def test_zero_scores_worse_than_lk(clip):
    zero, lk = rt.evaluate_clips([clip], ["zero", "lk"], progress=False)
    disp = np.linalg.norm(clip.gt_end - clip.queries[:, 1:], axis=1) * 640 / clip.width
    np.testing.assert_allclose(zero["clips"]["synthetic"]["distances_px640"], disp, atol=1e-3)
    for r in (zero, lk):
        assert r["n_points"] == len(clip.queries)
        assert all(0.0 <= v <= 1.0 for v in r["acc"].values()) and 0.0 <= r["hidden_at_end"] <= 1.0
        assert 0.0 <= r["delta_avg"] <= 1.0 and r["epe"] >= 0 and r["latency_ms"]["median"] > 0
    assert zero["hidden_at_end"] == 0.0
    assert lk["delta_avg"] > zero["delta_avg"] + 0.3 and lk["epe"] < zero["epe"] / 2
    assert "| lk |" in rt.table([zero, lk])
    n, steps = len(clip.queries), len(clip.frames)
    for r in (zero, lk):
        for scope in (r, r["clips"]["synthetic"]):
            assert 0.0 <= scope["hidden_all"] <= 1.0 and 0.0 <= scope["palindrome_disagreement"] <= 1.0
            assert scope["hidden_all_counts"][1] == (steps - 1) * n             # every point inside every frame
            assert scope["palindrome_counts"][1] == (steps - 3) // 2 * n
    assert zero["hidden_all"] == 0.0 and zero["palindrome_disagreement"] == 0.0
    head = rt.table([zero, lk]).splitlines()[0]
    assert "hidden at end | hidden all | palindrome |" in head
    assert all(len(row.split("|")) == len(head.split("|")) for row in rt.table([zero, lk]).splitlines())
    text = rt.report_text([zero, lk], [clip])
    assert "synthetic end / all / palindrome" in text and "| zero | 0.000 / 0.000 / 0.000 |" in text


def test_main_reports_missing_data(tmp_path: Path, capsys):
    assert rt.main(["--data", str(tmp_path), "--trackers", "zero", "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err


def test_main_on_a_real_clip(shared_data: Path, tmp_path: Path):
    out, png = tmp_path / "out", tmp_path / "acc.png"
    code = rt.main(["--data", str(shared_data), "--clips", "surgt_left", "--trackers", "zero", "--max-frames", "5",
                    "--points", "16", "--out", str(out), "--plot", str(png)])
    assert code == 0 and png.stat().st_size > 0
    report = json.loads((out / "roundtrip.json").read_text())
    assert report["clips"]["surgt_left"]["size"] == "1280x1024" and report["clips"]["surgt_left"]["steps"] == 5
    zero = report["results"][0]
    assert zero["tracker"] == "zero" and zero["n_points"] == 16 and zero["acc"]["2"] < 0.5
    assert zero["hidden_all"] == 0.0 and zero["hidden_all_counts"] == [0, 4 * 16]
    assert zero["palindrome_disagreement"] == 0.0 and zero["palindrome_counts"] == [0, 16]   # S = 5: pair (1, 3)
    assert zero["clips"]["surgt_left"]["hidden_all_counts"] == [0, 64]
    table_md = (out / "table.md").read_text()
    assert "| hidden at end | hidden all | palindrome |" in table_md and "surgt_left end / all / palindrome" in table_md


def test_fine_checkpoint_reaches_the_s3_trackers_only(tmp_path: Path):
    from s3tracker.errors import InputError

    missing = str(tmp_path / "missing.safetensors")
    assert rt.build_tracker("lk", device="cpu", fine_checkpoint=missing).name == "lk"     # not taken: ignored
    with pytest.raises(InputError, match="missing.safetensors"):
        rt.build_tracker("s3", device="cpu", fine_checkpoint=missing)


def test_s3_options_reach_the_s3_trackers_only(capsys):
    from s3tracker.errors import InputError
    from s3tracker.tracking import parse_options

    opts = parse_options(["redetect_visible=false", "chain_step=4", "guess=velocity"])
    assert opts == {"redetect_visible": False, "chain_step": 4, "guess": "velocity"}
    assert parse_options(["support=False", "fine=True", "x=None"]) == {"support": False, "fine": True, "x": None}
    assert rt.build_tracker("lk", opts).name == "lk"                                   # not taken: ignored
    tracker = rt.build_tracker("s3-lk", opts, device="cpu")
    assert not tracker.options.redetection.redetect_visible and tracker.options.fine_stage.chain_step == 4 \
        and tracker.options.polish.refine
    with pytest.raises(InputError, match="KEY=VALUE"):
        parse_options(["redetect_visible"])
    with pytest.raises(InputError, match="no_such_option"):
        rt.build_tracker("s3", {"no_such_option": 1})
    novis = rt.build_tracker("s3-novis", {"appearance_lag": 0, "chain_step": 4}, device="cpu")
    assert novis.options.check.appearance_lag == 8 and novis.options.fine_stage.chain_step == 4
    assert "s3-novis: appearance_lag left out (with visibility off)" in capsys.readouterr().err
