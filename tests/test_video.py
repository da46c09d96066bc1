"""Tests of s3tracker.data.video: files, frame folders, STIR folders, broken inputs."""

from __future__ import annotations

import warnings
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from s3tracker.data.video import VideoWriter, open_video, read_frames, read_image, to_rgb8
from s3tracker.errors import InputError

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
W, H = 64, 48


def _frame(i: int) -> np.ndarray:
    """A smooth, distinct test frame (compresses well, survives yuv420p)."""
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([(xx * 3 + i * 10) % 256, (yy * 4 + i * 5) % 256, np.full_like(xx, 128)], axis=2)
    return img.astype(np.uint8)


def _write_mp4(path: Path, n: int = 10, fps: float = 10, w: int = W, h: int = H, crf: int = 0) -> None:
    with VideoWriter(path, fps, w, h, crf=crf) as wr:
        for i in range(n):
            wr.write(np.resize(_frame(i), (h, w, 3)) if (w, h) != (W, H) else _frame(i))


def _write_faststart_mp4(path: Path, n: int, faststart: bool = True) -> None:
    """An H.264 mp4 of noise frames with its index (moov) at the front (as VideoWriter and
    streamed files have, so that a truncated copy still decodes up to the cut) or at the end."""
    rng = np.random.default_rng(0)
    with av.open(str(path), mode="w", format="mp4", options={"movflags": "+faststart"} if faststart else {}) as c:
        s = c.add_stream("libx264", rate=Fraction(10))
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.options = {"crf": "20", "preset": "veryfast"}
        for _ in range(n):  # noise: every frame costs many bytes, so half the file is ~half the frames
            f = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            for pkt in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


# --- files ---------------------------------------------------------------------------

def test_mp4_round_trip(tmp_path):
    p = tmp_path / "a.mp4"
    _write_mp4(p, n=12, fps=15)
    v = open_video(p)
    assert (v.width, v.height, v.size, len(v), v.num_frames) == (W, H, (W, H), 12, 12)
    assert v.fps == pytest.approx(15)
    frames = list(v)
    assert len(frames) == 12
    for i, f in enumerate(frames):
        assert f.shape == (H, W, 3) and f.dtype == np.uint8
        assert np.abs(f.astype(int) - _frame(i)).mean() < 6  # yuv420p chroma loss only
    again = list(v)  # re-iterable, same frames
    assert all(np.array_equal(a, b) for a, b in zip(frames, again))


def test_writer_rounds_odd_size_down(tmp_path):
    p = tmp_path / "odd.mp4"
    with VideoWriter(p, 10, 33, 25) as wr:
        for _ in range(3):
            wr.write(np.zeros((25, 33, 3), np.uint8))
    v = open_video(p)
    assert v.size == (32, 24) and len(v) == 3


def test_read_frames_limit(tmp_path):
    p = tmp_path / "a.mp4"
    _write_mp4(p, n=8)
    assert read_frames(p).shape == (8, H, W, 3)
    assert read_frames(p, max_frames=3).shape == (3, H, W, 3)


def test_missing_path(tmp_path):
    with pytest.raises(InputError, match="no such video"):
        open_video(tmp_path / "absent.mp4")


def test_zero_byte_file(tmp_path):
    p = tmp_path / "empty.mp4"
    p.write_bytes(b"")
    with pytest.raises(InputError, match=r"empty \(0 bytes\)"):
        open_video(p)


def test_non_video_renamed_mp4(tmp_path):
    p = tmp_path / "notes.mp4"
    p.write_text("this is a text file, not a video\n" * 50)
    with pytest.raises(InputError, match="cannot decode video") as ei:
        open_video(p)
    assert str(p) in str(ei.value)
    # FFmpeg probes content, not the suffix: an image renamed .mp4 reads as one frame
    cv2.imwrite(str(tmp_path / "x.png"), _frame(0))
    img = tmp_path / "image.mp4"
    img.write_bytes((tmp_path / "x.png").read_bytes())
    v = open_video(img)
    assert len(v) == 1 and v.size == (W, H)


def test_truncated_mp4_yields_decoded_frames_with_warning(tmp_path):
    full = tmp_path / "full.mp4"
    _write_faststart_mp4(full, n=40)
    data = full.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    v = open_video(cut)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        frames = list(v)
    assert 5 < len(frames) < 40
    assert all(f.shape == (H, W, 3) for f in frames)
    msgs = [str(w.message) for w in caught]
    assert len(msgs) == 1 and "decoding stopped" in msgs[0] and str(cut) in msgs[0]


def test_truncated_mp4_without_index_is_input_error(tmp_path):
    # index at the end: a cut file has no index, so no frame decodes
    full = tmp_path / "full.mp4"
    _write_faststart_mp4(full, n=10, faststart=False)
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    with pytest.raises(InputError, match="cut.mp4"):
        open_video(cut)


def test_intact_file_gives_no_warning(tmp_path):
    p = tmp_path / "a.mp4"
    _write_faststart_mp4(p, n=12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(list(open_video(p))) == 12


# --- frame folders ---------------------------------------------------------------------

def test_png_folder_numeric_order_and_non_images_ignored(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for i in [0, 1, 2, 10, 11]:  # natural order: 2 before 10
        cv2.imwrite(str(d / f"frame{i}.png"), cv2.cvtColor(_frame(i), cv2.COLOR_RGB2BGR))
    (d / "notes.txt").write_text("not an image")
    (d / "meta.json").write_text("{}")
    (d / ".hidden.png").write_bytes(b"junk")
    (d / "sub").mkdir()
    v = open_video(d)
    assert len(v) == 5 and v.size == (W, H)
    frames = list(v)
    for f, i in zip(frames, [0, 1, 2, 10, 11]):
        np.testing.assert_array_equal(f, _frame(i))  # png is lossless, channels are RGB


def test_jpg_folder(tmp_path):
    d = tmp_path / "jpgs"
    d.mkdir()
    for i in range(3):
        cv2.imwrite(str(d / f"{i:05d}.jpg"), cv2.cvtColor(_frame(i), cv2.COLOR_RGB2BGR))
    frames = list(open_video(d))
    assert len(frames) == 3
    assert np.abs(frames[2].astype(int) - _frame(2)).mean() < 8


def test_grayscale_and_16bit_png(tmp_path):
    d = tmp_path / "gray"
    d.mkdir()
    g = (np.arange(W * H).reshape(H, W) % 256).astype(np.uint8)
    cv2.imwrite(str(d / "0.png"), g)
    g16 = (g.astype(np.uint16) << 8) | 0x7F
    cv2.imwrite(str(d / "1.png"), g16)
    assert cv2.imread(str(d / "1.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    f0, f1 = list(open_video(d))
    assert f0.shape == f1.shape == (H, W, 3) and f0.dtype == f1.dtype == np.uint8
    np.testing.assert_array_equal(f0[..., 0], g)
    np.testing.assert_array_equal(f0[..., 2], g)
    np.testing.assert_array_equal(f1, f0)  # 16-bit scaled to its top 8 bits


def test_to_rgb8_bgra_and_float():
    bgra = np.zeros((2, 2, 4), np.uint8)
    bgra[..., 0] = 255  # blue
    np.testing.assert_array_equal(to_rgb8(bgra)[0, 0], [0, 0, 255])
    assert to_rgb8(np.full((2, 2, 3), 300.0)).max() == 255


def test_mixed_sizes_folder(tmp_path):
    d = tmp_path / "mixed"
    d.mkdir()
    cv2.imwrite(str(d / "0.png"), np.zeros((H, W, 3), np.uint8))
    cv2.imwrite(str(d / "1.png"), np.zeros((H + 2, W, 3), np.uint8))
    with pytest.raises(InputError, match="1.png is 64x50, the first frame is 64x48"):
        list(open_video(d))


def test_empty_folder_and_corrupt_frame(tmp_path):
    d = tmp_path / "none"
    d.mkdir()
    (d / "readme.txt").write_text("x")
    with pytest.raises(InputError, match="no .png/.jpg frames"):
        open_video(d)
    d2 = tmp_path / "corrupt"
    d2.mkdir()
    cv2.imwrite(str(d2 / "0.png"), np.zeros((H, W, 3), np.uint8))
    (d2 / "1.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(InputError, match="cannot decode image.*1.png"):
        list(open_video(d2))
    with pytest.raises(InputError, match="cannot decode image"):
        read_image(tmp_path / "missing.png")


def test_stir_sequence_folder(tmp_path):
    seq = tmp_path / "7" / "left" / "seq03"
    (seq / "frames").mkdir(parents=True)
    (seq / "segmentation").mkdir()
    cv2.imwrite(str(seq / "segmentation" / "icgstartseg.png"), np.zeros((H, W), np.uint8))
    cv2.imwrite(str(seq / "x_icgstart.png"), np.zeros((H, W), np.uint8))  # not frames
    _write_mp4(seq / "frames" / "100ms-700ms-visible.mp4", n=6)
    v = open_video(seq)
    assert v.path.name == "100ms-700ms-visible.mp4" and len(v) == 6 and v.size == (W, H)
    assert len(list(v)) == 6


# --- a real clip ---------------------------------------------------------------------

REAL = SHARED / "endonerf_pulling.mp4"


@pytest.mark.skipif(not REAL.is_file(), reason=f"real clip not present at {REAL} (../shared/data absent)")
def test_real_clip():
    v = open_video(REAL)
    assert v.size == (640, 512) and len(v) == 63 and v.fps == pytest.approx(30, abs=0.5)
    n = 0
    for f in v:
        assert f.shape == (512, 640, 3) and f.dtype == np.uint8
        n += 1
    assert n == 63
    first = next(iter(v))
    assert 20 < first.mean() < 235  # real content, not a blank frame
