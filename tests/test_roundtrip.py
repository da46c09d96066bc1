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


def test_fine_checkpoint_reaches_the_s3_trackers_only(tmp_path: Path):
    from s3tracker.errors import InputError

    missing = str(tmp_path / "missing.safetensors")
    assert rt.build_tracker("lk", device="cpu", fine_checkpoint=missing).name == "lk"     # not taken: ignored
    with pytest.raises(InputError, match="missing.safetensors"):
        rt.build_tracker("s3", device="cpu", fine_checkpoint=missing)


def test_s3_options_reach_the_s3_trackers_only():
    from s3tracker.errors import InputError

    opts = rt.parse_s3_options(["redetect_visible=false", "chain_step=4", "guess=velocity"])
    assert opts == {"redetect_visible": False, "chain_step": 4, "guess": "velocity"}
    assert rt.build_tracker("lk", opts).name == "lk"                                   # not taken: ignored
    tracker = rt.build_tracker("s3-lk", opts, device="cpu")
    assert not tracker.options.redetect_visible and tracker.options.chain_step == 4 and tracker.options.refine
    with pytest.raises(InputError, match="KEY=VALUE"):
        rt.parse_s3_options(["redetect_visible"])
    with pytest.raises(InputError, match="no_such_option"):
        rt.build_tracker("s3", {"no_such_option": 1})
