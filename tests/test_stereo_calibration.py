"""Calibration readers, rectification and triangulation (s3tracker.data.stereo)."""

import json

import cv2
import numpy as np
import pytest

from s3tracker.data.stereo import project, read_stir_calibration, stir_calibration, triangulate
from s3tracker.data.surgt import read_surgt_calibration
from s3tracker.errors import InputError

K = [[1000.0, 0.0, 639.5], [0.0, 1000.0, 511.5], [0.0, 0.0, 1.0]]


def _stir(**over):
    obj = {"leftcameramat": K, "rightcameramat": [[1000.0, 0.0, 650.0], [0.0, 1000.0, 511.5], [0, 0, 1.0]],
           "leftdistortioncoeffs": [0.0] * 5, "rightdistortioncoeffs": [0.0] * 5,
           "rotation": np.eye(3).tolist(), "translation": [-0.0045, 0.0, 0.0]}
    obj.update(over)
    return obj


def test_stir_rectified_triangulation_by_hand(tmp_path):
    p = tmp_path / "calib.json"
    p.write_text(json.dumps(_stir()))
    cal = read_stir_calibration(p)
    assert cal.is_rectified and cal.baseline_mm == pytest.approx(4.5)
    rect = cal.rectification(1280, 1024)
    assert rect.identity and rect.pad == pytest.approx(10.5)
    # a point 80 mm away on the optical axis: disparity f B / Z = 56.25 px, the right x shifted by the pad
    xl, xr = np.array([[639.5, 511.5]]), np.array([[639.5 - 56.25 + 10.5, 511.5]])
    np.testing.assert_allclose(triangulate(rect, xl, xr), [[0.0, 0.0, 80.0]], atol=1e-9)
    pts = np.array([[10.0, -5.0, 60.0], [-20.0, 12.0, 110.0]])
    left, right = project(rect, pts)
    np.testing.assert_allclose(triangulate(rect, left, right), pts, atol=1e-9)
    assert np.isnan(rect.triangulate(xl, np.array([0.0]))).all()


def test_unrectified_pair_rectified_and_triangulated():
    rvec = np.array([0.01, -0.02, 0.005])
    R, _ = cv2.Rodrigues(rvec)
    T = np.array([-5.0, 0.1, 0.05])
    D1, D2 = np.array([-0.1, 0.02, 0.0, 0.0, 0.0]), np.array([-0.08, 0.01, 0.0, 0.0, 0.0])
    K2 = [[1010.0, 0.0, 630.0], [0.0, 1008.0, 500.0], [0, 0, 1.0]]
    cal = stir_calibration(_stir(rightcameramat=K2, leftdistortioncoeffs=D1.tolist(),
                                 rightdistortioncoeffs=D2.tolist(), rotation=rvec.tolist(),
                                 translation=(T / 1000).tolist()))
    assert not cal.is_rectified
    rect = cal.rectification(1280, 1024)
    assert not rect.identity and rect.baseline_mm == pytest.approx(np.linalg.norm(T), rel=1e-6)
    pts = np.array([[5.0, 3.0, 70.0], [-15.0, -10.0, 95.0], [20.0, 8.0, 50.0]])
    l_px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.array(K), D1)
    r_px, _ = cv2.projectPoints(pts, rvec, T, np.array(K2), D2)
    lr, rr = rect.left_to_rectified(l_px.reshape(-1, 2)), rect.right_to_rectified(r_px.reshape(-1, 2))
    np.testing.assert_allclose(lr[:, 1], rr[:, 1], atol=1e-6)               # same rows
    np.testing.assert_allclose(triangulate(rect, lr, rr), pts, atol=1e-4)
    np.testing.assert_allclose(rect.rectified_to_right(rr), r_px.reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(rect.rectified_to_left(lr), l_px.reshape(-1, 2), atol=1e-6)
    frame = np.zeros((1024, 1280, 3), np.uint8)
    a, b = rect.rectify(frame, frame)
    assert a.shape == b.shape == frame.shape


@pytest.mark.parametrize("over, needle", [
    ({"translation": [-4.5, 0.0, 0.0]}, "implausible"),            # millimetres where STIR has metres
    ({"translation": [0.0045, 0.0, 0.0]}, "positive"),
    ({"translation": [0.0, -0.0045, 0.0]}, "side by side"),
    ({"rotation": [[1, 0, 0], [0, 2, 0], [0, 0, 1]]}, "not a rotation"),
    ({"leftcameramat": [[1000, 0, 5000], [0, 1000, 500], [0, 0, 1]], "width": 1280, "height": 1024}, "outside"),
    ({"leftcameramat": [[-1000, 0, 600], [0, 1000, 500], [0, 0, 1]]}, "camera matrix"),
    ({"leftcameramat": [[1000, 0, 600], [0, 1000, 500]]}, "shape"),
    ({"translation": [float("nan"), 0, 0]}, "NaN"),
    ({"rightdistortioncoeffs": [0.1, 0.2, 0.3]}, "coefficients"),
    ({"rotation": "identity"}, "rotation"),
    ({"width": 1280}, "width"),
])
def test_bad_stir_calibration_refused(over, needle):
    with pytest.raises(InputError, match=needle) as exc:
        stir_calibration(_stir(**over))
    assert "\n" not in str(exc.value)


def test_missing_keys_and_files(tmp_path):
    obj = _stir()
    del obj["rotation"]
    with pytest.raises(InputError, match="lacks rotation"):
        stir_calibration(obj)
    with pytest.raises(InputError, match="missing calibration file"):
        read_stir_calibration(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(InputError, match="invalid JSON"):
        read_stir_calibration(tmp_path / "bad.json")
    cal = stir_calibration(_stir(width=2560, height=2048))
    with pytest.raises(InputError, match="2560x2048"):
        cal.rectification(1280, 1024)


def test_generator_legacy_format():
    cal = stir_calibration({"K_left": K, "K_right": K, "baseline_mm": 4.0, "rectified": True})
    assert cal.is_rectified and cal.baseline_mm == 4.0
    with pytest.raises(InputError, match="rectified"):
        stir_calibration({"K_left": K, "K_right": K, "baseline_mm": 4.0})


def _surgt_yaml(path, T="[ -4.1, 0.02, 0.1 ]"):
    mats = {"R": (3, 3, "[ 0.9999, -0.0010, 0.0141, 0.0010, 1.0, 0.0002, -0.0141, -0.0002, 0.9999 ]"),
            "T": (1, 3, T), "M1": (3, 3, "[ 1035.3, 0., 596.9, 0., 1035.3, 520.3, 0., 0., 1. ]"),
            "D1": (1, 5, "[ -0.35, 0.5, 0.0, 0.0, -0.3 ]"),
            "M2": (3, 3, "[ 1035.3, 0., 688.5, 0., 1035.3, 517.1, 0., 0., 1. ]"),
            "D2": (1, 5, "[ -0.33, 0.4, 0.0, 0.0, -0.2 ]")}
    body = "".join(f"{k}: !!opencv-matrix\n   rows: {r}\n   cols: {c}\n   dt: d\n   data: {d}\n"
                   for k, (r, c, d) in mats.items())
    path.write_text("%YAML:1.0\n---\n" + body)


def test_surgt_calibration_matches_surgt_maps(tmp_path):
    from s3tracker.data.surgt import read_calibration, rectification_maps

    p = tmp_path / "calibration.yaml"
    _surgt_yaml(p)
    cal = read_surgt_calibration(p)
    rect = cal.rectification(320, 256)
    (a, b), (c, d) = rectification_maps(read_calibration(p), 320, 256)
    np.testing.assert_allclose(rect.maps[0][0], a)
    np.testing.assert_allclose(rect.maps[1][1], d)
    _surgt_yaml(p, T="[ 4.1, 0.02, 0.1 ]")
    with pytest.raises(InputError, match="positive"):
        read_surgt_calibration(p)
    _surgt_yaml(p, T="[ -0.0041, 0.0, 0.0 ]")
    with pytest.raises(InputError, match="implausible"):
        read_surgt_calibration(p)


def test_the_calibration_module_reads_no_dataset_layout():
    """data/stereo.py (calibration, rectification, triangulation) sits under the dataset
    readers (data/surgt.py, data/stir.py): they import it, never the reverse."""
    import ast
    from pathlib import Path

    import s3tracker.data.stereo as stereo

    imported = {n.module for n in ast.walk(ast.parse(Path(stereo.__file__).read_text()))
                if isinstance(n, ast.ImportFrom) and n.module}
    assert not imported & {"s3tracker.data.surgt", "s3tracker.data.stir"}
