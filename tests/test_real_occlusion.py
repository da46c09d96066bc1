"""benchmarks/real_occlusion.py: its ground truth is exact (positions and visibility), and
the benchmark runs end to end with the classical trackers (small sizes, in memory)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from conftest import load_benchmark, texture

ro = load_benchmark("real_occlusion")
CLEAN = dict(flicker=0.0, noise=0.0, shadow=False)      # no nuisance: pixels can be compared exactly
OFFSETS = np.stack(np.meshgrid(np.arange(-3, 4), np.arange(-3, 4)), -1).reshape(-1, 2).astype(np.float64)


def _sample(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples (K, 3) float32 of an (H, W, 3) image at points (K, 2)."""
    xy = np.asarray(xy, np.float32)
    return cv2.remap(img.astype(np.float32), xy[None, :, 0], xy[None, :, 1], cv2.INTER_LINEAR)[0]


def _patch_errors(seq, s: int, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Per point: mean |frame_s(p_s + J o + shift) - frame_0(q + o)| over a 7x7 patch of
    offsets o, with p_s the ground truth at frame s and J the warp's local Jacobian there
    (the inverse of the backward map's), and whether the whole patch is clear of occluders."""
    a = ro.rt.strengths(len(seq.frames))[s]
    q = seq.queries[:, 1:]
    src = (q[:, None, :] + OFFSETS[None]).reshape(-1, 2)
    _, jac_b = seq.warp.backward(seq.gt_tracks[s], float(a))
    jac = np.linalg.inv(jac_b)                                                    # (N, 2, 2)
    dst = seq.gt_tracks[s][:, None, :] + np.einsum("nij,kj->nki", jac, OFFSETS)
    dst = dst.reshape(-1, 2) + np.array([shift, 0.0])
    err = np.abs(_sample(seq.frames[s], dst) - _sample(seq.frames[0], src)).reshape(len(q), -1, 3).mean(axis=(1, 2))
    lo, hi = np.floor(dst), np.ceil(dst)
    corners = [lo, hi, np.stack([lo[:, 0], hi[:, 1]], 1), np.stack([hi[:, 0], lo[:, 1]], 1)]   # bilinear support
    cover = sum(ro.coverage_at(seq.instruments, c, s) for c in corners)
    return err, (cover.reshape(len(q), -1) == 0).all(axis=1)


def _check_ground_truth(seq, source: np.ndarray) -> None:
    t, n = seq.gt_visible.shape
    assert seq.gt_tracks.shape == (t, n, 2) and seq.frames.shape[0] == t and n > 10
    assert seq.gt_visible[0].all() and np.allclose(seq.gt_tracks[0], seq.queries[:, 1:], atol=1e-9)
    a = ro.rt.strengths(t)
    # positions: the tissue patch around W_s(q) in frame s is frame 0's patch around q
    checked = 0
    for s in range(1, t):
        back, _ = seq.warp.backward(seq.gt_tracks[s], float(a[s]), jacobian=False)
        assert np.abs(back - seq.queries[:, 1:]).max() < 1e-6                     # B_s(W_s(q)) = q
        err, clear = _patch_errors(seq, s)
        wrong, _ = _patch_errors(seq, s, shift=1.0)
        assert clear.sum() >= n // 3
        # grey levels: only bilinear resampling separates the two (~0.3-0.8 median)
        assert np.median(err[clear]) < 1.0 and np.percentile(err[clear], 90) < 2.0, (s, np.sort(err[clear])[-5:])
        assert np.median(wrong[clear]) > 2 * np.median(err[clear]) + 0.5         # the check can tell 1 px apart
        checked += clear.sum()
    assert checked > 0
    # visibility: hidden points lie under the pasted shaft, visible ones show the tissue
    hidden_total = 0
    for s in range(t):
        clean = seq.warp.render(source, float(a[s])).astype(int)
        frame = seq.frames[s].astype(int)
        ix, iy = np.round(seq.gt_tracks[s]).astype(int).T
        cov = seq.coverage[s]
        assert np.array_equal(seq.gt_visible[s], cov <= 0.5)
        hid = ~seq.gt_visible[s]
        hidden_total += hid.sum()
        diff = np.abs(frame[iy, ix] - clean[iy, ix]).max(axis=1)
        assert np.all(diff[cov == 0] == 0)                                        # untouched tissue
        if hid.any():
            assert np.mean(diff[hid] > 8) >= 0.8                                   # not the tissue any more
            full = hid & (cov == 1)
            colour = np.zeros((seq.height, seq.width, 3))
            for inst in seq.instruments:
                al, col, _ = inst.layer(seq.width, seq.height, s)
                colour = colour * (1 - al[..., None]) + col * al[..., None]
            assert np.abs(frame[iy[full], ix[full]] - np.round(255 * colour[iy[full], ix[full]])).max(initial=0) <= 1
            spread = frame[iy[full], ix[full]].max(axis=1) - frame[iy[full], ix[full]].min(axis=1)
            assert np.all(spread <= 30)                                            # metallic grey, not tissue colour
    assert 0.02 < hidden_total / (t * n) < 0.5


def _check_metrics(seq, results) -> None:
    assert [r["tracker"] for r in results] == ["zero", "lk"]
    for r in results:
        for key in ("occlusion_accuracy", "average_jaccard", "delta_avg", "visible_called_hidden",
                    "hidden_called_visible"):
            assert 0.0 <= r[key] <= 1.0, (r["tracker"], key, r[key])
        assert r["latency_ms"]["median"] >= 0
    zero, lk = results
    mask = ro.evaluation_mask(seq.queries, len(seq.frames), "first")
    assert zero["visible_called_hidden"] == 0.0 and zero["hidden_called_visible"] == 1.0
    assert math.isclose(zero["occlusion_accuracy"], seq.gt_visible[mask].mean())
    assert lk["delta_avg"] > zero["delta_avg"]


def test_synthetic_texture_ground_truth_and_metrics():
    """No shared data needed: a smooth random texture as the 'tissue'."""
    source = texture(128, 160, seed=5)
    seq = ro.build_sequence(source, "texture", num_frames=12, seed=1, points=48, **CLEAN)
    assert len(seq.instruments) == 2 and not seq.gt_visible.all()
    _check_ground_truth(seq, source)
    _check_metrics(seq, ro.evaluate(seq, ["zero", "lk"], progress=False))
    img, s = ro.overlay(seq)
    assert img.shape == seq.frames[0].shape and (~seq.gt_visible[s]).any()


def test_nuisance_changes_pixels_not_ground_truth():
    source = texture(128, 160, seed=5)
    clean = ro.build_sequence(source, "texture", num_frames=12, seed=1, points=48, **CLEAN)
    noisy = ro.build_sequence(source, "texture", num_frames=12, seed=1, points=48)
    assert np.array_equal(clean.gt_tracks, noisy.gt_tracks) and np.array_equal(clean.gt_visible, noisy.gt_visible)
    d = np.abs(clean.frames.astype(int) - noisy.frames.astype(int))
    assert 0.5 < d.mean() < 12 and not np.allclose(noisy.gains, 1.0)


def test_real_clip_ground_truth(shared_data: Path):
    seq = ro.load_sequence(shared_data, "endonerf_cutting.mp4", 14, True, 0, seed=0, points=64, **CLEAN)
    assert seq.width == 640 and seq.height == 496 and seq.static and seq.info["exact_gt"]
    source = ro.read_source(shared_data / "endonerf_cutting.mp4", ro._crop_for("endonerf_cutting.mp4"), 0, 1)[0]
    _check_ground_truth(seq, source)
    for st in seq.info["instruments"]:
        assert 0.1 <= st["peak_hidden_share"] <= 0.35
    _check_metrics(seq, ro.evaluate(seq, ["zero", "lk"], progress=False))


def test_main_writes_report(shared_data: Path, tmp_path: Path, capsys):
    out, png = tmp_path / "out", tmp_path / "frame.png"
    rc = ro.main(["--data", str(shared_data), "--trackers", "zero", "lk", "--frames", "10", "--points", "32",
                  "--out", str(out), "--png", str(png)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "| zero |" in text and "| lk |" in text and "OA" in text
    report = json.loads((out / "real_occlusion.json").read_text())
    assert [r["tracker"] for r in report["results"]] == ["zero", "lk"]
    assert report["sequence"]["frames"] == 10 and report["sequence"]["static"]
    assert cv2.imread(str(png)).shape == (496, 640, 3)


def test_bad_input_is_one_line(tmp_path: Path, capsys):
    assert ro.main(["--data", str(tmp_path), "--trackers", "zero", "--png", ""]) == 2
    assert "clip not found" in capsys.readouterr().err
    assert ro.main(["--data", str(tmp_path), "--trackers", "nope", "--png", ""]) == 2
