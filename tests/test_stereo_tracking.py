"""Stereo 3-D tracking (s3tracker.tracking.stereo) and `track --stereo`."""

import shutil

import numpy as np
import pytest

from s3tracker.cli import main
from s3tracker.data.stereo import read_stir_calibration
from s3tracker.data.synthetic import make_dataset
from s3tracker.data.video import read_frames
from s3tracker.errors import InputError
from s3tracker.tracking import make_tracker
from s3tracker.tracking.stereo import SGBMDisparity, StereoTracker, open_stereo


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    root = tmp_path_factory.mktemp("stereo")
    seq, = make_dataset(root, clips=1, frames=3, width=320, height=256, seed=1004, points=6, progress=False,
                        stereo=True)
    return seq


def test_session_step_left_right_sgbm(clip):
    rect = read_stir_calibration(clip.parent.parent / "calib.json").rectification(320, 256)
    gt = np.load(clip / "groundtruth.npz")
    L = read_frames(next((clip / "frames").glob("*.mp4")))
    R = read_frames(next((clip.parent.parent / "right" / "seq00" / "frames").glob("*.mp4")))
    session = StereoTracker(make_tracker("zero"), rect, SGBMDisparity()).online(gt["queries"])
    out = session.step(L[0], R[0])
    assert out.points_3d.shape == (6, 3) and out.points_3d.dtype == np.float32
    assert out.xy_right.shape == (6, 2) and out.visible_right.shape == (6,)
    ok = np.isfinite(out.points_3d).all(1)
    assert (ok == out.visible_right).all() and ok.sum() >= 3
    err = np.abs(out.points_3d[ok, 2] - gt["points_3d"][0, ok, 2])
    assert np.median(err) < 3.0                                   # mm at about 80 mm
    with pytest.raises(InputError, match="differ in size"):
        session.step(L[1], R[1][:, :100])


def test_track_stereo_cli_writes_3d(clip, tmp_path, capsys):
    q = tmp_path / "q.csv"
    q.write_text("t,x,y\n0,160,128\n0,100,90\n")
    out = tmp_path / "o.npz"
    assert main(["track", str(clip), "--queries", str(q), "--output", str(out), "--stereo", "--tracker", "lk",
                 "--disparity", "sgbm"]) == 0
    z = np.load(out)
    assert z["points_3d"].shape == (3, 2, 3) and z["points_3d"].dtype == np.float32
    assert z["tracks_right"].shape == (3, 2, 2) and z["visible_right"].shape == (3, 2)
    assert np.isnan(z["points_3d"][~z["visible_right"]]).all()


def test_stereo_refused_without_right_view(clip, tmp_path, capsys):
    root = tmp_path / "case"
    shutil.copytree(clip.parent.parent, root)
    shutil.rmtree(root / "right")
    q = tmp_path / "q.csv"
    q.write_text("t,x,y\n0,160,128\n")
    out = tmp_path / "o.npz"
    assert main(["track", str(root / "left" / "seq00"), "--queries", str(q), "--output", str(out),
                 "--stereo", "--tracker", "lk"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no right view" in err and "Traceback" not in err
    assert not out.exists()
    with pytest.raises(InputError, match="--stereo needs"):
        open_stereo(tmp_path)
    assert main(["evaluate", str(root), "--tracker", "zero", "--3d", "--json", str(tmp_path / "e.json")]) == 2
    assert "--3d needs the right view" in capsys.readouterr().err


def test_evaluate_3d_writes_json_and_positions(clip, tmp_path):
    import json

    out = tmp_path / "e.json"
    assert main(["evaluate", str(clip.parent.parent), "--tracker", "zero", "--3d", "--disparity", "sgbm",
                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["stir3d"]["acc"]) == {"2", "4", "8", "16", "32"} and r["disparity"] == "sgbm"
    assert r["stir3d_control"]["n_points"] >= 1 and r["dense3d"]["n"] >= 1
    pos = json.loads((tmp_path / "e_positions3d.json").read_text())
    (key, pts), = pos.items()
    assert key.endswith("left/seq00") and all(len(p) == 3 for p in pts)


def test_surface_outliers_on_a_plane():
    from s3tracker.tracking.stereo import surface_outliers

    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 1280, (20, 2))
    d = 60 + 0.01 * xy[:, 0] - 0.02 * xy[:, 1]
    d[3] += 45.0                                                  # a false match
    d[7] = np.nan                                                 # no disparity
    bad, pred = surface_outliers(xy, d, tol=8.0)
    assert bad.tolist() == [i == 3 for i in range(20)]
    np.testing.assert_allclose(pred[3], d[3] - 45.0, atol=1e-6)
    few, p = surface_outliers(xy[:4], d[:4], tol=8.0)
    assert not few.any() and np.isnan(p).all()



def test_exact_truth_ceiling_scores_the_true_end_points(clip, tmp_path):
    import json
    from dataclasses import replace

    from s3tracker.data.stir import find_stir_clips

    stir_clip, = find_stir_clips(clip.parent.parent.parent)
    assert stir_clip.dense_gt_tracks_start_points()
    assert not replace(stir_clip, start_points=stir_clip.start_points + 1.0).dense_gt_tracks_start_points()
    out = tmp_path / "e.json"
    assert main(["evaluate", str(clip.parent.parent), "--tracker", "zero", "--3d", "--disparity", "sgbm",
                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    gt = stir_clip.dense_gt
    seen = (gt["visible"][-1] & gt["visible_right"][-1]).mean()      # the share a perfect tracker can score
    e, e3, c = r["stir_exact_truth"], r["stir3d_exact_truth"], r["stir_control"]
    assert e["n_points"] == e3["n_points"] == len(stir_clip.start_points)
    assert e["delta_avg"] >= max(seen, c["delta_avg"]) and e["epe"] < min(c["epe"], 4 * 0.5 ** 0.5)  # blob rounding,
    assert e3["delta_avg"] >= seen and e3["epe"] < 2.0                                               # x4 to 1280 px


def test_stereo_with_a_classical_tracker_loads_the_fine_stage_only_and_takes_device(clip, tmp_path, monkeypatch):
    from s3tracker.tracking import s3

    def no_tracker(*args, **kwargs):
        raise AssertionError("a whole S3Tracker was loaded for the disparity")

    monkeypatch.setattr(s3.S3Tracker, "__init__", no_tracker)
    q = tmp_path / "q.csv"
    q.write_text("t,x,y\n0,160,128\n")
    out = tmp_path / "o.npz"
    assert main(["track", str(clip), "--queries", str(q), "--output", str(out), "--stereo", "--tracker", "lk",
                 "--device", "cpu"]) == 0
    assert np.load(out)["points_3d"].shape == (3, 1, 3)
