"""Tests of s3tracker.data.surgt on a small case built here and on the real sample."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from s3tracker.data.surgt import (
    SurgtCase,
    iter_left_frames,
    read_calibration,
    read_keypoint_gt,
    read_surgt,
    split_stereo,
)
from s3tracker.data.video import VideoWriter
from s3tracker.errors import InputError

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SAMPLE = SHARED / "surgt_sample"

VW, VH, N = 32, 24, 5  # one view's size, frames


def _video(path: Path, n: int = N, stack: str = "horizontal") -> None:
    w, h = (2 * VW, VH) if stack == "horizontal" else (VW, 2 * VH)
    with VideoWriter(path, 10, w, h, crf=0) as wr:
        for i in range(n):
            f = np.zeros((h, w, 3), np.uint8)
            if stack == "horizontal":
                f[:, :VW, 0], f[:, VW:, 2] = 200, 200  # left red, right blue
            else:
                f[:VH, :, 0], f[VH:, :, 2] = 200, 200
            wr.write(f)


def _calibration(path: Path) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    k = np.array([[30.0, 0, VW / 2], [0, 30.0, VH / 2], [0, 0, 1]], np.float32)
    fs.write("R", np.eye(3, dtype=np.float32))
    fs.write("T", np.array([[-4.0, 0.0, 0.0]], np.float32))
    fs.write("M1", k)
    fs.write("D1", np.zeros((1, 5), np.float32))
    fs.write("alpha1", 0.0)
    fs.write("M2", k)
    fs.write("D2", np.zeros((1, 5), np.float32))
    fs.release()


GT0 = [[True, False, [[1, 2, 10, 6], [0, 2, 10, 6]]],
       [True, True, [[2, 2, 10, 6], [1, 2, 10, 6]]],
       [False, False, None],
       [True, False, [[4, 3, 8, 8], [2, 3, 8, 8]]],
       [True, False, [[5, 3, 8, 8], [3, 3, 8, 8]]]]


def make_case(root: Path, *, info: bool = True, gt: bool = True, stack: str = "horizontal") -> Path:
    root.mkdir(parents=True, exist_ok=True)
    _video(root / "video.mp4", stack=stack)
    _calibration(root / "calibration.yaml")
    names = []
    if gt:
        (root / "gt_rectified_0.yaml").write_text(yaml.dump(GT0))
        # the second keypoint dumped with tuples, as PyYAML writes them (!!python/tuple)
        gt1 = [tuple(e) for e in GT0[::-1]]
        (root / "gt_rectified_1.yaml").write_text(yaml.dump(gt1))
        names = ["gt_rectified_0.yaml", "gt_rectified_1.yaml"]
    if info:
        (root / "info.yaml").write_text(yaml.dump({
            "video_stack": stack, "resolution": {"width": VW, "height": VH},
            "name_video": "video.mp4", "name_ground_truth": names}))
    return root


def test_read_case_with_everything(tmp_path):
    case = read_surgt(make_case(tmp_path / "case_1" / "1"))
    assert isinstance(case, SurgtCase)
    assert (case.view_width, case.view_height, case.num_frames, case.stack) == (VW, VH, N, "horizontal")
    assert case.info["name_video"] == "video.mp4"
    assert case.calibration["M1"].shape == (3, 3) and case.calibration["T"].shape == (1, 3)
    assert case.calibration["M1"].dtype == np.float64
    assert float(case.calibration["alpha1"]) == 0.0
    assert len(case.keypoints) == 2
    k = case.keypoints[0]
    assert k.visible.dtype == bool and k.visible.shape == (N,)
    np.testing.assert_array_equal(k.visible, [1, 1, 0, 1, 1])
    np.testing.assert_array_equal(k.difficult, [0, 1, 0, 0, 0])
    assert k.left_boxes.shape == (N, 4) and k.right_boxes.shape == (N, 4)
    np.testing.assert_array_equal(k.left_boxes[0], [1, 2, 10, 6])
    np.testing.assert_array_equal(k.right_boxes[3], [2, 3, 8, 8])
    assert np.isnan(k.left_boxes[2]).all() and np.isnan(k.centres[2]).all()
    np.testing.assert_array_equal(k.centres[0], [6, 5])  # u + w/2, v + h/2
    np.testing.assert_array_equal(k.centres[4], [9, 7])
    np.testing.assert_array_equal(k.right_centres[0], [5, 5])
    k1 = case.keypoints[1]  # the tuple-dumped file, reversed order
    np.testing.assert_array_equal(k1.visible, k.visible[::-1])
    np.testing.assert_array_equal(k1.left_boxes[0], k.left_boxes[4])


def test_case_without_info_or_gt(tmp_path):
    case = read_surgt(make_case(tmp_path / "c", info=False, gt=False))
    assert case.info == {} and case.keypoints == [] and case.stack == "horizontal"
    assert (case.view_width, case.view_height) == (VW, VH)


def test_gt_files_found_without_info_in_numeric_order(tmp_path):
    d = make_case(tmp_path / "c", info=False)
    (d / "gt_rectified_10.yaml").write_text(yaml.dump(GT0[:2]))
    case = read_surgt(d)
    assert [k.path.name for k in case.keypoints] == ["gt_rectified_0.yaml", "gt_rectified_1.yaml",
                                                    "gt_rectified_10.yaml"]
    assert case.keypoints[2].visible.shape == (2,)


def test_frames_and_split(tmp_path):
    case = read_surgt(make_case(tmp_path / "c"))
    lefts = list(case.left_frames())
    assert len(lefts) == N and lefts[0].shape == (VH, VW, 3) and lefts[0].dtype == np.uint8
    assert lefts[0][..., 0].mean() > 150 and lefts[0][..., 2].mean() < 50  # the red (left) half
    pairs = list(case.stereo_frames())
    assert pairs[0][1][..., 2].mean() > 150
    assert len(list(iter_left_frames(case))) == N
    rect = next(case.left_frames(rectify=True))
    assert rect.shape == (VH, VW, 3)


def test_vertical_stack(tmp_path):
    case = read_surgt(make_case(tmp_path / "c", stack="vertical"))
    assert (case.view_width, case.view_height, case.stack) == (VW, VH, "vertical")
    left, right = next(case.stereo_frames())
    assert left.shape == right.shape == (VH, VW, 3)
    assert left[..., 0].mean() > 150 and right[..., 2].mean() > 150


def test_split_stereo():
    f = np.arange(4 * 6 * 3).reshape(4, 6, 3)
    left, right = split_stereo(f)
    np.testing.assert_array_equal(np.concatenate([left, right], axis=1), f)
    top, bottom = split_stereo(f, "vertical")
    assert top.shape == (2, 6, 3)
    with pytest.raises(InputError, match="even width"):
        split_stereo(np.zeros((4, 5, 3)))
    with pytest.raises(ValueError):
        split_stereo(f, "diagonal")


def test_missing_video_is_error(tmp_path):
    d = make_case(tmp_path / "c")
    (d / "video.mp4").unlink()
    with pytest.raises(InputError, match="no video.*video.mp4"):
        read_surgt(d)
    with pytest.raises(InputError, match="no such SurgT case folder"):
        read_surgt(tmp_path / "absent")


def test_info_mismatch_and_bad_info(tmp_path):
    d = make_case(tmp_path / "c")
    (d / "info.yaml").write_text(yaml.dump({"video_stack": "horizontal",
                                            "resolution": {"width": 2 * VW, "height": VH}}))
    with pytest.raises(InputError, match="does not match the video"):
        read_surgt(d)
    (d / "info.yaml").write_text(yaml.dump({"video_stack": "sideways"}))
    with pytest.raises(InputError, match="video_stack"):
        read_surgt(d)
    (d / "info.yaml").write_text("a: [1, 2")
    with pytest.raises(InputError, match="info.yaml.*invalid YAML"):
        read_surgt(d)
    (d / "info.yaml").write_text(yaml.dump({"name_ground_truth": ["gt_rectified_7.yaml"]}))
    with pytest.raises(InputError, match="missing keypoint ground truth file.*gt_rectified_7.yaml"):
        read_surgt(d)


@pytest.mark.parametrize("content, needle", [
    ("- [true, false]\n", "expected [is_visible, is_difficult, bboxes]"),
    ("- [maybe, false, null]\n", "must be true or false"),
    ("- [true, false, [[1, 2, 3, 4]]]\n", "bboxes must be null or [left box, right box]"),
    ("- [true, false, [[1, 2, 3], [1, 2, 3, 4]]]\n", "a box must be [u, v, width, height]"),
    ("- [true, false, [[1, 2, .nan, 4], [1, 2, 3, 4]]]\n", "finite"),
    ("[]\n", "no frames"),
    ("hello\n", "expected a list"),
    ("- [true, false, null\n", "invalid YAML"),
    ("- !!python/object/apply:os.system ['true']\n", "invalid YAML"),
])
def test_keypoint_gt_errors(tmp_path, content, needle):
    p = tmp_path / "gt_rectified_0.yaml"
    p.write_text(content)
    with pytest.raises(InputError) as ei:
        read_keypoint_gt(p)
    assert needle in str(ei.value) and str(p) in str(ei.value)


def test_keypoint_gt_mapping_form(tmp_path):
    p = tmp_path / "gt.yaml"
    p.write_text(yaml.dump({0: GT0[0], 3: {"is_visible_in_both_stereo": True, "is_difficult": False,
                                           "bbxs": [[1, 1, 2, 2], [0, 1, 2, 2]]}}))
    k = read_keypoint_gt(p)
    np.testing.assert_array_equal(k.visible, [1, 0, 0, 1])
    np.testing.assert_array_equal(k.centres[3], [2, 2])


def test_calibration_parsing_matches_opencv(tmp_path):
    p = tmp_path / "calibration.yaml"
    _calibration(p)
    text = p.read_text()
    assert text.startswith("%YAML")  # OpenCV 4 writes "%YAML:1.0", OpenCV 5 "%YAML 1.2"
    old_style = tmp_path / "old.yaml"
    old_style.write_text("%YAML:1.0\n" + text.split("\n", 1)[1])
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    for cal in (read_calibration(p), read_calibration(old_style)):
        for key in ("R", "T", "M1", "D1", "M2", "D2"):
            np.testing.assert_array_equal(cal[key], fs.getNode(key).mat())
    fs.release()


@pytest.mark.parametrize("content, needle", [
    ("%YAML:1.0\n---\nR: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n   data: [1, 2, 3]\n",
     "holds 3 values"),
    ("%YAML:1.0\n---\nR: !!opencv-matrix\n   rows: 1\n   cols: 1\n   dt: q\n   data: [1]\n",
     "unknown matrix element type"),
    ("%YAML:1.0\n---\nR: !!opencv-matrix\n   cols: 1\n   dt: d\n   data: [1]\n", "malformed"),
    ("%YAML:1.0\n---\nR: !!opencv-matrix\n   rows: 1\n   cols: 1\n   dt: d\n   data: [abc]\n", "malformed"),
    ("%YAML:1.0\n---\nR: [1, 2\n", "invalid YAML"),
    ("%YAML:1.0\n---\n- 1\n- 2\n", "mapping"),
])
def test_calibration_errors(tmp_path, content, needle):
    p = tmp_path / "calibration.yaml"
    p.write_text(content)
    with pytest.raises(InputError) as ei:
        read_calibration(p)
    assert needle in str(ei.value) and str(p) in str(ei.value)
    with pytest.raises(InputError, match="missing calibration file"):
        read_calibration(tmp_path / "none.yaml")


def test_rectify_without_calibration(tmp_path):
    d = make_case(tmp_path / "c")
    (d / "calibration.yaml").unlink()
    case = read_surgt(d)
    assert case.calibration is None
    assert len(list(case.left_frames())) == N
    with pytest.raises(InputError, match="cannot rectify"):
        next(case.left_frames(rectify=True))


# --- the real sample -----------------------------------------------------------------

@pytest.mark.skipif(not SAMPLE.is_dir(), reason=f"real SurgT sample not present at {SAMPLE}")
def test_real_surgt_sample():
    case = read_surgt(SAMPLE)
    assert (case.view_width, case.view_height) == (1280, 1024)
    assert case.num_frames == 10 and case.keypoints == [] and case.info == {}
    cal = case.calibration
    assert cal["M1"].shape == (3, 3) and cal["D1"].shape == (1, 5) and cal["T"].shape == (1, 3)
    np.testing.assert_allclose(cal["M1"][0, 0], 1035.30811, rtol=1e-6)
    np.testing.assert_allclose(cal["T"][0, 0], -4.14339018, rtol=1e-6)
    fs = cv2.FileStorage(str(SAMPLE / "calibration.yaml"), cv2.FILE_STORAGE_READ)
    for key in ("R", "T", "M1", "D1", "M2", "D2"):
        np.testing.assert_allclose(cal[key], fs.getNode(key).mat(), rtol=1e-7)
    fs.release()
    frames = iter_left_frames(case)
    first = next(frames)
    assert first.shape == (1024, 1280, 3) and first.dtype == np.uint8
    assert 1 + sum(1 for _ in frames) == 10
    left, right = next(case.stereo_frames(rectify=True))
    assert left.shape == right.shape == (1024, 1280, 3)
