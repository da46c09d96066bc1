"""Tests of s3tracker.data.stir on small STIR-layout folders built here."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from s3tracker.data.stir import (
    StirClip,
    find_stir_clips,
    mask_centres,
    read_dense_gt,
    read_labels_json,
    read_stir_clip,
    write_positions_json,
)
from s3tracker.data.video import VideoWriter, open_video
from s3tracker.errors import InputError

W, H = 64, 48


def _mask(path: Path, rects: list[tuple[int, int, int, int]], dtype=np.uint8, color=False) -> None:
    """White filled rectangles (x, y, w, h) on black."""
    full = np.iinfo(dtype).max
    img = np.zeros((H, W, 3) if color else (H, W), dtype=dtype)
    for x, y, w, h in rects:
        img[y:y + h, x:x + w] = full
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def _video(path: Path, n: int = 4) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with VideoWriter(path, 10, W, H) as w:
        for i in range(n):
            w.write(np.full((H, W, 3), 20 * i, np.uint8))


START = [(10, 10, 5, 4), (30, 20, 6, 6)]  # centres (12, 12), (33, 23)
END = [(40, 30, 3, 3)]  # centre (41, 31)


def make_seq(root: Path, cid: str, seq: str, *, start=START, end=END, right=True,
             calib=True, labels=None, gt=False) -> Path:
    left = root / cid / "left" / seq
    _video(left / "frames" / "0ms-400ms-visible.mp4")
    if start is not None:
        _mask(left / "segmentation" / "icgstartseg.png", start)
    if end is not None:
        _mask(left / "segmentation" / "icgendseg.png", end)
    _mask(left / "frame_icgstart.png", [])
    _mask(left / "frame_icgend.png", [])
    if right:
        r = root / cid / "right" / seq
        _video(r / "frames" / "0ms-400ms-visible.mp4")
        _mask(r / "segmentation" / "icgstartseg.png", start or [])
        _mask(r / "segmentation" / "icgendseg.png", end or [])
    if calib:
        (root / cid / "calib.json").write_text(json.dumps({"leftcameramat": np.eye(3).tolist(),
                                                           "translation": [-0.005, 0, 0]}))
    if labels is not None:
        (left / "segmentation" / "labels.json").write_text(
            labels if isinstance(labels, str) else json.dumps(labels))
    if gt:
        np.savez(left / "groundtruth.npz", queries=np.zeros((2, 3), np.float32),
                 tracks=np.zeros((4, 2, 2), np.float32), visible=np.ones((4, 2), bool))
    return left


# --- mask centres --------------------------------------------------------------------

def test_mask_centres_bbox_centre(tmp_path):
    p = tmp_path / "m.png"
    _mask(p, START)
    c = mask_centres(p)
    assert c.dtype == np.float64 and c.shape == (2, 2)
    assert sorted(map(tuple, c.tolist())) == [(12.0, 12.0), (33.0, 23.0)]


def test_mask_centres_irregular_blob_and_hole(tmp_path):
    img = np.zeros((H, W), np.uint8)
    cv2.circle(img, (20, 25), 7, 255, -1)
    cv2.circle(img, (20, 25), 2, 0, -1)  # a hole: still one external contour
    p = tmp_path / "m.png"
    cv2.imwrite(str(p), img)
    x, y, w, h = cv2.boundingRect(cv2.findNonZero(img))
    np.testing.assert_array_equal(mask_centres(p), [[x + w // 2, y + h // 2]])


def test_mask_centres_16bit_colour_and_empty(tmp_path):
    p16 = tmp_path / "m16.png"
    _mask(p16, END, dtype=np.uint16)
    np.testing.assert_array_equal(mask_centres(p16), [[41, 31]])
    pc = tmp_path / "mc.png"
    _mask(pc, END, color=True)
    np.testing.assert_array_equal(mask_centres(pc), [[41, 31]])
    pe = tmp_path / "empty.png"
    _mask(pe, [])
    assert mask_centres(pe).shape == (0, 2)


def test_mask_centres_dim_pixels_ignored(tmp_path):
    img = np.zeros((H, W), np.uint8)
    img[5:8, 5:8] = 40  # faint noise, below half scale
    img[20:24, 30:34] = 255
    p = tmp_path / "m.png"
    cv2.imwrite(str(p), img)
    np.testing.assert_array_equal(mask_centres(p), [[32, 22]])


def test_mask_centres_missing_and_corrupt(tmp_path):
    with pytest.raises(InputError, match="missing segmentation mask"):
        mask_centres(tmp_path / "none.png")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(InputError, match="cannot decode segmentation mask"):
        mask_centres(bad)


# --- finding and reading clips -------------------------------------------------------

def test_find_clips_dataset_root(tmp_path):
    make_seq(tmp_path, "3", "seq10")
    make_seq(tmp_path, "3", "seq2", right=False)
    make_seq(tmp_path, "12", "seq00", calib=False, gt=True)
    clips = find_stir_clips(tmp_path)
    assert [c.name for c in clips] == ["3/left/seq2", "3/left/seq10", "12/left/seq00"]
    c = clips[1]
    assert isinstance(c, StirClip)
    assert c.seq_dir == tmp_path / "3" / "left" / "seq10"
    assert c.video.name == "0ms-400ms-visible.mp4" and c.video.parent.name == "frames"
    assert c.start_points.shape == (2, 2) and c.start_points.dtype == np.float64
    assert sorted(map(tuple, c.start_points.tolist())) == [(12, 12), (33, 23)]
    np.testing.assert_array_equal(c.end_points, [[41, 31]])
    assert c.calib["translation"] == [-0.005, 0, 0]
    assert c.right_video is not None and "right" in c.right_video.parts
    assert c.labels is None and c.dense_gt is None and c.label_frames is None
    assert c.start_ir.name == "frame_icgstart.png" and c.end_ir.name == "frame_icgend.png"
    assert clips[0].right_video is None
    assert clips[2].calib is None
    assert clips[2].dense_gt["tracks"].shape == (4, 2, 2)
    assert clips[2].dense_gt["visible"].dtype == bool
    # the video of a clip is readable through open_video, from the file or the folder
    assert len(open_video(c.video)) == 4 and len(open_video(c.seq_dir)) == 4


def test_find_clips_nested_deeper(tmp_path):
    make_seq(tmp_path / "STIR" / "part1", "0", "seq00")
    clips = find_stir_clips(tmp_path)
    assert [c.name for c in clips] == ["STIR/part1/0/left/seq00"]


def test_find_clips_single_id_and_single_seq(tmp_path):
    seq = make_seq(tmp_path, "7", "seq03")
    make_seq(tmp_path, "7", "seq01")
    by_id = find_stir_clips(tmp_path / "7")
    assert [c.name for c in by_id] == ["7/left/seq01", "7/left/seq03"]
    single = find_stir_clips(seq)
    assert len(single) == 1 and single[0].name == "7/left/seq03" and single[0].seq_dir == seq
    by_left = find_stir_clips(tmp_path / "7" / "left")
    assert [c.name for c in by_left] == ["7/left/seq01", "7/left/seq03"]


def test_find_clips_ignores_right_folders(tmp_path):
    make_seq(tmp_path, "1", "seq00")
    names = [c.name for c in find_stir_clips(tmp_path)]
    assert names == ["1/left/seq00"]


def test_find_clips_none(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no STIR sequences"):
        find_stir_clips(tmp_path / "empty")
    with pytest.raises(InputError, match="no such dataset folder"):
        find_stir_clips(tmp_path / "absent")
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(InputError, match="must be a folder"):
        find_stir_clips(f)


def test_missing_masks_and_video(tmp_path):
    seq = make_seq(tmp_path, "1", "seq00", start=None)
    with pytest.raises(InputError, match="missing segmentation mask.*icgstartseg.png"):
        find_stir_clips(tmp_path)
    seq2 = make_seq(tmp_path / "b", "1", "seq00", end=None)
    with pytest.raises(InputError, match="icgendseg.png"):
        read_stir_clip(seq2)
    seq3 = make_seq(tmp_path / "c", "1", "seq00")
    for f in (seq3 / "frames").iterdir():
        f.unlink()
    with pytest.raises(InputError, match="no .mp4"):
        read_stir_clip(seq3)
    assert seq.exists()


def test_two_videos_is_an_error(tmp_path):
    seq = make_seq(tmp_path, "1", "seq00")
    _video(seq / "frames" / "400ms-800ms-visible.mp4")
    with pytest.raises(InputError, match="expected one .mp4, found 2"):
        read_stir_clip(seq)


def test_empty_start_mask_is_error_empty_end_allowed(tmp_path):
    make_seq(tmp_path / "a", "1", "seq00", start=[])
    with pytest.raises(InputError, match="start mask has no blobs.*icgstartseg.png"):
        find_stir_clips(tmp_path / "a")
    seq = make_seq(tmp_path / "b", "1", "seq00", end=[])
    clip = read_stir_clip(seq)
    assert clip.end_points.shape == (0, 2) and clip.start_points.shape == (2, 2)


def test_non_strict_skips_broken_clips(tmp_path):
    make_seq(tmp_path, "1", "seq00", start=[])
    make_seq(tmp_path, "1", "seq01")
    with pytest.warns(UserWarning, match="skipping STIR clip"):
        clips = find_stir_clips(tmp_path, strict=False)
    assert [c.name for c in clips] == ["1/left/seq01"]


def test_bad_calib_json(tmp_path):
    make_seq(tmp_path, "1", "seq00")
    (tmp_path / "1" / "calib.json").write_text("{not json")
    with pytest.raises(InputError, match="calib.json"):
        find_stir_clips(tmp_path)


def test_bad_dense_gt(tmp_path):
    seq = make_seq(tmp_path, "1", "seq00")
    (seq / "groundtruth.npz").write_bytes(b"garbage")
    with pytest.raises(InputError, match="groundtruth.npz"):
        read_stir_clip(seq)
    np.savez(seq / "groundtruth.npz", queries=np.zeros((2, 3)), tracks=np.zeros((4, 3, 2)),
             visible=np.ones((4, 3), bool))
    with pytest.raises(InputError, match="'tracks' must be"):
        read_stir_clip(seq)
    np.savez(seq / "groundtruth.npz", queries=np.zeros((2, 3)))
    with pytest.raises(InputError, match="lacks the array 'tracks'"):
        read_dense_gt(seq / "groundtruth.npz")


# --- labels.json ---------------------------------------------------------------------

def test_labels_json(tmp_path):
    labels = {"10": [[1, 2], None, [5.5, 6]], "0": [[1, 1], [2, 2], [3, 3]], "000005": [None, None, [4, 4]]}
    seq = make_seq(tmp_path, "1", "seq00", labels=labels)
    clip = read_stir_clip(seq)
    tracks, visible = clip.labels
    np.testing.assert_array_equal(clip.label_frames, [0, 5, 10])
    assert tracks.shape == (3, 3, 2) and visible.shape == (3, 3) and visible.dtype == bool
    np.testing.assert_array_equal(visible, [[1, 1, 1], [0, 0, 1], [1, 0, 1]])
    np.testing.assert_array_equal(tracks[2, 2], [5.5, 6])
    assert np.isnan(tracks[1, 0]).all() and np.isnan(tracks[2, 1]).all()


def test_labels_frame_key_forms(tmp_path):
    p = tmp_path / "labels.json"
    p.write_text(json.dumps({"frame_3": [[1, 2]], "7.png": [None]}))
    frames, tracks, visible = read_labels_json(p)
    np.testing.assert_array_equal(frames, [3, 7])
    np.testing.assert_array_equal(visible, [[True], [False]])


@pytest.mark.parametrize("content, needle", [
    ("[1, 2]", "expected an object"),
    ("{}", "no labelled frames"),
    ('{"a": [[1, 2]]}', "not a frame number"),
    ('{"0": [[1, 2]], "1": [[1, 2], null]}', "different numbers of points"),
    ('{"0": [[1, 2, 3]]}', "expected [x, y] or null"),
    ('{"0": [["1", 2]]}', "expected [x, y] or null"),
    ('{"0": [[NaN, 2]]}', "finite"),
    ('{"0": 5}', "expected a list"),
    ('{"0": [[1, 2]], "00": [[1, 2]]}', "labelled twice"),
    ('{"0": [[1, 2]]', "invalid JSON"),
])
def test_labels_errors(tmp_path, content, needle):
    p = tmp_path / "labels.json"
    p.write_text(content)
    with pytest.raises(InputError) as ei:
        read_labels_json(p)
    assert needle in str(ei.value) and str(p) in str(ei.value)


def test_labels_missing_and_binary(tmp_path):
    with pytest.raises(InputError, match="missing labels file"):
        read_labels_json(tmp_path / "labels.json")
    p = tmp_path / "labels.json"
    p.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InputError, match="not UTF-8"):
        read_labels_json(p)


# --- positions file ------------------------------------------------------------------

def test_write_positions_json(tmp_path):
    out = tmp_path / "positions.json"
    write_positions_json(out, {"/data/3/left/seq01": np.array([[1.5, 2.0], [3, 4]]),
                               "/data/3/left/seq02": np.zeros((0, 2))})
    data = json.loads(out.read_text())
    assert data == {"/data/3/left/seq01": [[1.5, 2.0], [3.0, 4.0]], "/data/3/left/seq02": []}
    assert [f.name for f in tmp_path.iterdir()] == ["positions.json"]


def test_write_positions_json_rejects_bad_and_keeps_old(tmp_path):
    out = tmp_path / "positions.json"
    out.write_text("{}")
    with pytest.raises(ValueError):
        write_positions_json(out, {"a": np.zeros((3, 3))})
    with pytest.raises(ValueError):
        write_positions_json(out, {"a": np.array([[np.nan, 1]])})
    assert out.read_text() == "{}"
    with pytest.raises(InputError, match="output folder does not exist"):
        write_positions_json(tmp_path / "no" / "p.json", {})


def test_positions_from_clips_round_trip(tmp_path):
    make_seq(tmp_path, "3", "seq01")
    clips = find_stir_clips(tmp_path)
    out = tmp_path / "p.json"
    write_positions_json(out, {c.name: c.start_points for c in clips})
    data = json.loads(out.read_text())
    np.testing.assert_array_equal(np.array(data["3/left/seq01"]), clips[0].start_points)
