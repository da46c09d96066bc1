"""Synthetic benchmark: exact ground truth, rendering consistency, STIR layout, determinism."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from s3tracker.data import synthetic
from s3tracker.data.synthetic import blob_radius, disk_crf, make_dataset, render_clip
from s3tracker.data.video import open_video, read_frames
from s3tracker.errors import InputError

W, H, T = 160, 128, 10


@pytest.fixture(scope="module")
def clip():
    return render_clip(1000, T, W, H, points=24)


@pytest.fixture(scope="module")
def clean():
    return render_clip(1000, T, W, H, points=24, nuisances=False)


def _image_residual(c, t, xy, target):
    """|M_t(p) - target| mapped back to image pixels through the local Jacobian."""
    r = c.tissue_map(t, xy) - target
    return np.linalg.norm(np.einsum("nij,nj->ni", np.linalg.inv(c.tissue_jacobian(t, xy)), r), axis=1)


def test_inversion_residual_below_hundredth_pixel(clip):
    q = clip.queries[:, 1:].astype(np.float64)
    assert np.all(clip.queries[:, 0] == 0) and np.all(q == np.round(q))
    np.testing.assert_array_equal(clip.tracks[0], q)
    target = clip.tissue_map(0, q)
    worst = max(_image_residual(clip, t, clip.tracks[t].astype(np.float64), target).max() for t in range(T))
    assert worst < 0.01  # float32 storage included
    assert clip.inversion_residual < 1e-6
    assert np.abs(clip.tracks[-1] - clip.tracks[0]).max() > 1.0  # the points do move


def test_map_is_invertible_and_jacobian_is_right(clip):
    sc = clip.scene
    gx, gy = np.meshgrid(np.linspace(-20, W + 20, 25), np.linspace(-20, H + 20, 21))
    xy = np.stack([gx.ravel(), gy.ravel()], 1)
    e = 1e-4
    for t in range(T):
        J = sc.tissue_jacobian(t, xy)
        assert np.linalg.det(J).min() > 0
        num = np.stack([(sc.tissue_map(t, xy + [e, 0]) - sc.tissue_map(t, xy - [e, 0])) / (2 * e),
                        (sc.tissue_map(t, xy + [0, e]) - sc.tissue_map(t, xy - [0, e])) / (2 * e)], axis=2)
        np.testing.assert_allclose(J, num, atol=1e-5)


def test_rendering_samples_the_analytic_map(clip):
    sc = clip.scene
    rng = np.random.default_rng(0)
    px = np.stack([rng.integers(0, W, 200), rng.integers(0, H, 200)], 1)
    for t in (0, T - 1):
        u, v = sc.grid_maps(t)
        uv = np.stack([u[px[:, 1], px[:, 0]], v[px[:, 1], px[:, 0]]], 1)
        np.testing.assert_allclose(uv, sc.tissue_map(t, px), atol=2e-3)


def test_nuisances_do_not_change_geometry(clip, clean):
    np.testing.assert_array_equal(clip.queries, clean.queries)
    np.testing.assert_array_equal(clip.tracks, clean.tracks)
    assert not clean.instrument_mask.any()
    assert not np.array_equal(clip.frames, clean.frames)


def test_patch_matches_after_undoing_local_warp(clean):
    f0 = clean.frames[0].astype(np.float32)
    q = clean.queries[:, 1:].astype(np.float64)
    r, shift = 6, np.array([4.0, 3.0])
    good, bad = [], []
    for t in (T // 2, T - 1):
        ft = clean.frames[t].astype(np.float32)
        for n in range(len(q)):
            p = clean.tracks[t, n].astype(np.float64)
            if not (2 * r < p[0] < W - 2 * r and 2 * r < p[1] < H - 2 * r):
                continue
            # frame-0 coords -> frame-t coords near q: x -> p + A (x - q)
            A = np.linalg.inv(clean.tissue_jacobian(t, p[None]))[0] @ clean.tissue_jacobian(0, q[n][None])[0]
            back = cv2.warpAffine(ft, np.hstack([A, (p - A @ q[n])[:, None]]), (W, H),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            x, y = q[n].astype(int)
            ref = f0[y - r:y + r + 1, x - r:x + r + 1]
            good.append(np.abs(back[y - r:y + r + 1, x - r:x + r + 1] - ref).mean())
            wx, wy = (q[n] + shift).astype(int)
            bad.append(np.abs(f0[wy - r:wy + r + 1, wx - r:wx + r + 1] - ref).mean())
    assert len(good) > 10
    assert np.median(good) < 1.5  # grey levels: resampling only
    assert np.median(good) < 0.2 * np.median(bad)


def _rounded_inside(tracks):
    r = np.floor(tracks + 0.5).astype(int)
    inside = (r[..., 0] >= 0) & (r[..., 0] < W) & (r[..., 1] >= 0) & (r[..., 1] < H)
    return r, inside


@pytest.mark.slow
def test_visibility_false_under_instruments_and_outside():
    occluded = outside = 0
    for seed in (1000, 1001, 1002, 1003):
        c = render_clip(seed, 40, W, H, points=24)
        r, inside = _rounded_inside(c.tracks)
        t_idx = np.arange(c.tracks.shape[0])[:, None]
        under = np.zeros_like(inside)
        under[inside] = c.instrument_mask[np.broadcast_to(t_idx, inside.shape)[inside],
                                          r[..., 1][inside], r[..., 0][inside]]
        np.testing.assert_array_equal(c.visible, inside & ~under)
        assert not c.instrument_mask[0][r[0, :, 1], r[0, :, 0]].any()  # queries start on tissue
        occluded += int(under.sum())
        outside += int((~inside).sum())
        assert c.visible.mean() > 0.75
    assert occluded > 0 and outside > 0


def test_instrument_points_ride_their_instrument():
    c = render_clip(905, 24, 320, 256, points=8)
    queries, tracks, visible = synthetic.instrument_points(c)
    assert len(queries) >= 9 and tracks.shape == (24, len(queries), 2) and visible.shape == (24, len(queries))
    np.testing.assert_array_equal(queries[:, 1:], tracks[0])
    assert (queries[:, 0] == 0).all()
    r = np.floor(tracks + 0.5).astype(int)
    t, i = np.nonzero(visible)
    assert c.instrument_mask[t, r[t, i, 1], r[t, i, 0]].all()          # on an instrument wherever visible
    assert np.abs(np.diff(tracks, axis=0)).max() > 1                     # and moving with it, not the tissue
    off = render_clip(905, 4, 320, 256, points=8, nuisances=False)
    q, tr, vis = synthetic.instrument_points(off)
    assert q.shape == (0, 3) and tr.shape == (4, 0, 2) and vis.shape == (4, 0)


def _centres(png):
    seg = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert seg.dtype == np.uint8 and seg.ndim == 2 and set(np.unique(seg)) <= {0, 255}
    contours, _ = cv2.findContours(seg, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return sorted((x + w // 2, y + h // 2) for x, y, w, h in map(cv2.boundingRect, contours))


def test_make_dataset_writes_stir_layout(tmp_path):
    frames = 8
    paths = make_dataset(tmp_path, 2, frames, W, H, seed=1000, points=16, progress=False)
    assert [p.parent.parent.name for p in paths] == ["synth_01000", "synth_01001"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    seq = paths[0]
    root = seq.parent.parent
    calib = json.loads((root / "calib.json").read_text())
    assert {"K_left", "K_right", "baseline_mm", "width", "height"} <= set(calib)
    gt = np.load(seq / "groundtruth.npz")
    assert gt["queries"].shape == (16, 3) and gt["queries"].dtype == np.float32
    assert gt["tracks"].shape == (frames, 16, 2) and gt["tracks"].dtype == np.float32
    assert gt["visible"].shape == (frames, 16) and gt["visible"].dtype == bool
    # blob centres as the STIR reader computes them
    assert _centres(seq / "segmentation" / "icgstartseg.png") == sorted(map(tuple, gt["queries"][:, 1:].astype(int)))
    ends = _centres(seq / "segmentation" / "icgendseg.png")
    assert ends == sorted(map(tuple, gt["end_points"])) and len(ends) > 0
    visible_ends = {tuple(p) for p in np.floor(gt["tracks"][-1][gt["visible"][-1]] + 0.5).astype(int)}
    assert set(ends) <= visible_ends
    for view in ("left", "right"):
        s = root / view / "seq00"
        mp4 = s / "frames" / f"0ms-{round(1000 * (frames - 1) / 25)}ms-visible.mp4"
        assert mp4.is_file()
        v = open_video(s)
        assert v.num_frames == frames and v.size == (W, H)
        assert read_frames(s).shape == (frames, H, W, 3)
        for name in ("icgstart", "icgend"):
            ir = cv2.imread(str(s / f"{root.name}_{name}.png"), cv2.IMREAD_UNCHANGED)
            assert ir.shape == (H, W)
        assert len(_centres(s / "segmentation" / "icgstartseg.png")) > 0
    # the on-disk clip is the in-memory one, frames through H.264 at the seed's quality included
    assert calib["crf"] == disk_crf(1000) and 23 <= disk_crf(1000) <= 28
    mem = render_clip(1000, frames, W, H, points=16, crf=disk_crf(1000))
    np.testing.assert_array_equal(gt["tracks"], mem.tracks)
    np.testing.assert_array_equal(gt["visible"], mem.visible)
    assert np.abs(read_frames(seq).astype(int) - mem.frames).mean() < 1.0     # x264 threads vary a little (raw: ~4)


def test_deterministic_per_seed():
    a, b, c = (render_clip(s, 6, W, H, points=12) for s in (7, 7, 8))
    np.testing.assert_array_equal(a.queries, b.queries)
    np.testing.assert_array_equal(a.tracks, b.tracks)
    np.testing.assert_array_equal(a.visible, b.visible)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.right_frames, b.right_frames)
    assert not np.array_equal(a.queries, c.queries)
    assert not np.array_equal(a.tracks, c.tracks)


def test_failed_clip_leaves_nothing(tmp_path, monkeypatch):
    def boom(self, t):
        raise RuntimeError("render failed")

    monkeypatch.setattr(synthetic.Scene, "render", boom)
    with pytest.raises(RuntimeError):
        make_dataset(tmp_path, 1, 4, W, H, seed=5, points=8, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_bad_arguments_are_input_errors(tmp_path):
    with pytest.raises(InputError):
        make_dataset(tmp_path, 1, 4, 161, 128, seed=0, progress=False)
    with pytest.raises(InputError):
        make_dataset(tmp_path, 1, 1, W, H, seed=0, progress=False)
    with pytest.raises(InputError):
        make_dataset(tmp_path, 1, 4, 64, 64, seed=0, points=500, progress=False)


def test_blob_radius_scales_with_width():
    assert blob_radius(1280) == 3 and blob_radius(160) == 1 and blob_radius(2560) == 6


def test_optional_h264_roundtrip():
    raw = render_clip(3, 4, W, H, points=8)
    enc = render_clip(3, 4, W, H, points=8, crf=26)
    assert enc.frames.shape == raw.frames.shape and enc.right_frames.shape == raw.right_frames.shape
    diff = np.abs(enc.frames.astype(int) - raw.frames.astype(int)).mean()
    assert 0 < diff < 8


def test_seed_ranges_are_one_convention():
    from s3tracker.data import seeds
    from s3tracker.train import options, validation

    assert (seeds.TRAIN.stop, seeds.VALIDATION.start, seeds.VALIDATION.stop, seeds.EVALUATION_START) == \
        (900, 900, 1000, 1000)
    assert [seeds.split_of(s) for s in (0, 899, 900, 999, 1000, 1500)] == \
        ["training", "training", "validation", "validation", "evaluation", "evaluation"]
    assert seeds.crossing(0, 900) is None and seeds.crossing(900, 100) is None and seeds.crossing(1000, 8) is None
    assert "training into the validation" in seeds.crossing(899, 2)
    assert "training into the evaluation" in seeds.crossing(0, 1001)
    for first, clips in ((validation.VAL_SEED, validation.MAX_VAL_CLIPS), (options.VAL_SEED, options.MAX_VAL_CLIPS)):
        assert seeds.split_of(first) == seeds.split_of(first + clips - 1) == "validation"
