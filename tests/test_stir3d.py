"""The STIR 3-D protocol on hand-computed cases (s3tracker.eval.stir3d)."""

import cv2
import numpy as np
import pytest

from s3tracker.data.stereo import stir_calibration
from s3tracker.eval.metrics import stir_summary
from s3tracker.eval.stir3d import (STIR3D_THRESHOLDS, end_points_3d, nearest_distances_3d, pair_segments,
                                   segment_points_3d)

K = [[1000.0, 0.0, 639.5], [0.0, 1000.0, 511.5], [0.0, 0.0, 1.0]]
CAL = {"leftcameramat": K, "rightcameramat": K, "leftdistortioncoeffs": [0.0] * 5,
       "rightdistortioncoeffs": [0.0] * 5, "rotation": np.eye(3).tolist(), "translation": [-0.0045, 0.0, 0.0]}


def _mask(points, r=3):
    img = np.zeros((1024, 1280), np.uint8)
    for x, y in points:
        cv2.circle(img, (int(x), int(y)), r, 255, -1)
    return img


def test_pairing_keeps_the_row_and_disparity_range():
    left = _mask([(400, 300), (800, 600)])
    # (350, 300): disparity 50, kept; (280, 300): disparity 120, out of range; (760, 615): 15 rows off
    # and (770, 605): 5 rows off and disparity 30, kept for the second blob
    right = _mask([(350, 300), (280, 300), (760, 615), (770, 605)])
    pl, pr = pair_segments(left, right, left, right, pad=0.0)
    order = np.argsort(pl[:, 0])
    np.testing.assert_array_equal(pl[order], [[400, 300], [800, 600]])
    np.testing.assert_array_equal(pr[order], [[350, 300], [770, 600]])      # the right point on the left row


def test_segment_points_triangulated_by_hand(tmp_path):
    rect = stir_calibration(CAL).rectification(1280, 1024)
    for side, pts in (("left", [(639, 511)]), ("right", [(639 - 50, 511)])):
        seq = tmp_path / side / "seq00"
        (seq / "segmentation").mkdir(parents=True)
        for which in ("start", "end"):
            cv2.imwrite(str(seq / "segmentation" / f"icg{which}seg.png"), _mask(pts))
            cv2.imwrite(str(seq / f"x_icg{which}.png"), _mask(pts))
    xyz = segment_points_3d(tmp_path / "left" / "seq00", tmp_path / "right" / "seq00", rect, start=True)
    # Z = f B / d = 1000 * 4.5 / 50 = 90 mm; X = (639 - 639.5) * 90 / 1000; Y = (511 - 511.5) * 90 / 1000
    np.testing.assert_allclose(xyz, [[-0.045, -0.045, 90.0]], atol=1e-9)


def test_scoring_by_hand():
    d = nearest_distances_3d([[0, 0, 0], [3, 0, 0], [0, 0, 20]], [[0, 0, 1], [0, 0, 40]])
    np.testing.assert_allclose(d, [1.0, np.sqrt(10), 19.0])
    s = stir_summary([d], thresholds=STIR3D_THRESHOLDS)
    assert s["acc"] == {"2": pytest.approx(1 / 3), "4": pytest.approx(2 / 3), "8": pytest.approx(2 / 3),
                        "16": pytest.approx(2 / 3), "32": 1.0}
    assert s["delta_avg"] == pytest.approx((1 / 3 + 3 * 2 / 3 + 1) / 5)
    assert s["epe"] == pytest.approx((1 + np.sqrt(10) + 19) / 3)
    with pytest.raises(ValueError):
        nearest_distances_3d([[np.nan, 0, 0]], [[0, 0, 1]])


def test_end_points_take_the_last_valid_disparity():
    rect = stir_calibration(CAL).rectification(1280, 1024)
    disp = np.array([[50.0, 45.0, np.nan], [np.nan, 60.0, np.nan], [np.nan, np.nan, np.nan]])
    xy = np.array([[639.5, 511.5]] * 3)
    pts, fell = end_points_3d(rect, xy, disp)
    # point 0: 50 px (its last valid), point 1: 60 px, point 2: never valid -> median of 50 and 60
    np.testing.assert_allclose(pts[:, 2], [90.0, 75.0, 4500 / 55.0])
    assert fell == 1
