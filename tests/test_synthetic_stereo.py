"""make-data --stereo: depth, a geometric right view, STIR's calib.json and exact 3-D truth."""

import json

import cv2
import numpy as np

from s3tracker.data.stereo import read_stir_calibration, triangulate
from s3tracker.data.stir import mask_centres, read_stir_clip
from s3tracker.data.synthetic import make_dataset, render_clip


def test_stereo_clip_truth_triangulates_and_matches_both_views():
    c = render_clip(1003, 3, 320, 256, points=12, nuisances=False, stereo=True)
    s = c.scene
    cal = json.loads(json.dumps(c.calib))
    assert cal["translation"][0] < 0 and cal["rotation"] == np.eye(3).tolist()
    from s3tracker.data.stereo import stir_calibration

    rect = stir_calibration(cal).rectification(320, 256)
    for t in range(3):
        pts = s.points_3d(t, c.tracks[t])
        assert 40 < pts[:, 2].min() and pts[:, 2].max() < 140
        right = s.right_of(t, c.tracks[t])
        np.testing.assert_allclose(triangulate(rect, c.tracks[t], right), pts, atol=1e-6)
        for (x, y), (xr, yr) in zip(c.tracks[t], right):       # the same tissue in both renders
            a = cv2.getRectSubPix(c.frames[t].astype(np.float32), (7, 7), (float(x), float(y)))
            b = cv2.getRectSubPix(c.right_frames[t].astype(np.float32), (7, 7), (float(xr), float(yr)))
            b1 = cv2.getRectSubPix(c.right_frames[t].astype(np.float32), (7, 7), (float(xr) + 1, float(yr)))
            assert np.abs(a - b).mean() < 0.5 * np.abs(a - b1).mean() + 0.5


def test_make_data_stereo_files(tmp_path):
    seq, = make_dataset(tmp_path, clips=1, frames=3, width=192, height=160, seed=1001, points=8, progress=False,
                        stereo=True)
    clip = read_stir_clip(seq)
    cal = read_stir_calibration(seq.parent.parent / "calib.json")
    assert cal.is_rectified and (cal.width, cal.height) == (192, 160)
    gt = clip.dense_gt
    assert gt["points_3d"].shape == (3, 8, 3) and gt["points_3d"].dtype == np.float32
    assert gt["tracks_right"].shape == (3, 8, 2) and gt["visible_right"].dtype == bool
    rect = cal.rectification(192, 160)
    np.testing.assert_allclose(triangulate(rect, gt["tracks"][-1], gt["tracks_right"][-1]), gt["points_3d"][-1],
                               atol=2e-3)
    # the end blobs' exact 3-D positions are those of the blob centres
    np.testing.assert_array_equal(np.sort(mask_centres(seq / "segmentation" / "icgendseg.png"), 0),
                                  np.sort(gt["end_points"].astype(float), 0))
    assert gt["end_points_3d"].shape == (len(gt["end_points"]), 3)
    right_start = mask_centres(seq.parent.parent / "right" / "seq00" / "segmentation" / "icgstartseg.png")
    assert len(right_start) >= 1 and np.all(right_start[:, 0] < 192)


def test_plain_make_data_keeps_its_calibration(tmp_path):
    seq, = make_dataset(tmp_path, clips=1, frames=2, width=96, height=64, seed=1002, points=4, progress=False)
    cal = json.loads((seq.parent.parent / "calib.json").read_text())
    assert "K_left" in cal and "leftcameramat" not in cal
    assert "points_3d" not in read_stir_clip(seq).dense_gt
