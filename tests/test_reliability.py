"""Reliability: every bad input and fault either works or ends with one clear line on
stderr and exit status 2 (no traceback, no output file created or overwritten).

1. Inputs through the real CLI (`python -m s3tracker track/evaluate` in a subprocess).
2. Fuzzing of the label and SurgT readers and of checkpoint files: only `InputError`.
3. Training faults: SIGKILL and resume, non-finite losses, a full disk while saving.
4. Safe loading of checkpoints (future format, unknown keys, wrong shapes, pickles).
5. No network: tracking and training with every socket refused.
6. Determinism on CPU: tracks and trained weights are bitwise repeatable.

docs/failure_behaviour.md summarises these cases as a table.
"""

from __future__ import annotations

import errno
import functools
import json
import os
import pickle
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import HANG_S, texture, write_moving_video
from s3tracker.cli import main
from s3tracker.data.queries import MAX_QUERIES
from s3tracker.data.stir import read_labels_json
from s3tracker.data.surgt import read_calibration, read_keypoint_gt
from s3tracker.data.video import VideoWriter, open_video
from s3tracker.errors import InputError
from s3tracker.model import S3Net
from s3tracker.model import checkpoint as ckpt_mod
from s3tracker.model.checkpoint import FORMAT_VERSION, load_model, read_checkpoint, save_checkpoint
from s3tracker.model.config import ModelConfig

# A network small enough to build, save and run in a fraction of a second.
TINY = ModelConfig("small", channels=(8, 8, 16), stride=8, dim=16, blocks=2, windows=2, ffn_expansion=1,
                   image_size=(64, 80))
# Child processes use one thread each: modest CPU use beside other work, and the same
# arithmetic in every run (determinism is compared between processes).
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _cli(*args: str, timeout: float = HANG_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "s3tracker", *args], capture_output=True, text=True,
                          timeout=timeout, env=ENV)


def _track(video, out, *extra: str, queries=None) -> subprocess.CompletedProcess:
    args = ["track", str(video), "--output", str(out)]
    args += ["--queries", str(queries)] if queries is not None else ["--grid", "3"]
    return _cli(*args, *(extra or ("--tracker", "lk")))


def _refused(proc: subprocess.CompletedProcess, needle: str) -> str:
    """Exit 2, exactly one stderr line 's3tracker: error: ...' holding `needle`, no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("s3tracker: error:") and needle in lines[0], lines[0]
    assert "Traceback" not in proc.stderr
    return lines[0]


def _no_temporaries(folder: Path) -> None:
    left = [p.name for p in folder.iterdir() if p.name.startswith(".")]
    assert not left, f"temporary files left behind: {left}"


def _queries(path: Path, rows: str) -> Path:
    path.write_text("t,x,y\n" + rows)
    return path


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """In-process torch work on one thread, like the child processes: modest CPU use beside
    other work (two threads competing with a busy machine are many times slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(tmp_path / "tiny.safetensors", TINY, S3Net(TINY).state_dict(), meta={"step": 0})


# --------------------------------------------------------------------------------------
# 1. Inputs, through the CLI
# --------------------------------------------------------------------------------------

def test_truncated_mp4_tracks_the_frames_that_decode_with_one_warning(tmp_path):
    full = write_moving_video(tmp_path / "full.mp4", frames=40)      # faststart: the index is at the front
    data = full.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    q = _queries(tmp_path / "q.csv", "0,40,40\n0,60,30\n")
    out = tmp_path / "cut.npz"
    proc = _track(cut, out, queries=q)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("s3tracker: warning:") and "decoding stopped" in lines[0], \
        proc.stderr
    decoded = int(re.search(r"after (\d+)", lines[0]).group(1))
    assert 0 < decoded < 40
    with np.load(out) as z:
        assert z["tracks"].shape == (decoded, 2, 2) and z["visible"].shape == (decoded, 2)
        assert z["latency_ms"].shape == (decoded,) and np.isfinite(z["tracks"]).all()
    with pytest.warns(UserWarning, match="decoding stopped"):
        assert len(list(open_video(cut))) == decoded

    # A query on a frame the index promised but that never decoded: refused, no output.
    promised = len(open_video(cut))
    assert promised > decoded
    q2 = _queries(tmp_path / "late.csv", f"0,40,40\n{decoded},40,40\n")
    out2 = tmp_path / "late.npz"
    proc = _track(cut, out2, queries=q2)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("s3tracker: warning:"), proc.stderr   # the warning, then
    assert lines[1].startswith("s3tracker: error:") and "could be decoded" in lines[1]    # the one error line
    assert not out2.exists()
    _no_temporaries(tmp_path)


def test_zero_byte_video_is_refused_and_the_old_output_survives(tmp_path):
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    out = tmp_path / "out.npz"
    out.write_bytes(b"previous result")
    _refused(_track(empty, out), "empty (0 bytes)")
    assert out.read_bytes() == b"previous result"
    _no_temporaries(tmp_path)


def _frames_folder(folder: Path, n: int = 6, mode: str = "rgb", odd: int | None = None) -> Path:
    folder.mkdir()
    big = texture(120, 140)
    for i in range(n):
        img = big[i: i + 80, i: i + 96]                 # moves by (-1, -1) px per frame
        if odd == i:
            img = big[:70, :90]
        if mode == "gray":
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif mode == "16bit":
            img = img.astype(np.uint16) * 257
        assert cv2.imwrite(str(folder / f"frame_{i:04d}.png"), img)
    return folder


def test_frame_folder_with_mixed_sizes_is_refused_without_output(tmp_path):
    folder = _frames_folder(tmp_path / "mixed", odd=3)
    out = tmp_path / "out.npz"
    out.write_bytes(b"previous result")
    line = _refused(_track(folder, out), "frame_0003.png is 90x70")
    assert "96x80" in line
    assert out.read_bytes() == b"previous result"     # the error comes mid-way through tracking
    _refused(_track(folder, tmp_path / "new.npz"), "90x70")
    assert not (tmp_path / "new.npz").exists()        # and no output is created
    _no_temporaries(tmp_path)


@pytest.mark.parametrize("mode", ["gray", "16bit"])
def test_gray_and_16bit_frames_with_stray_files_work(mode, tmp_path):
    folder = _frames_folder(tmp_path / mode, mode=mode)
    (folder / "notes.txt").write_text("not a frame")
    (folder / "Thumbs.db").write_bytes(b"\x00" * 64)
    (folder / ".hidden.png").write_bytes(b"not even a png")
    out = tmp_path / "t.npz"
    proc = _track(folder, out, queries=_queries(tmp_path / "q.csv", "0,40,40\n"))
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    with np.load(out) as z:
        tracks = z["tracks"]
    assert tracks.shape == (6, 1, 2)
    assert np.abs(tracks[:, 0] - (40 - np.arange(6))[:, None]).max() < 0.5     # the true motion


def test_one_frame_video_works(tmp_path):
    one = tmp_path / "one.mp4"
    with VideoWriter(one, 25, 96, 80) as w:
        w.write(texture(80, 96))
    out = tmp_path / "t.npz"
    proc = _track(one, out, queries=_queries(tmp_path / "q.csv", "0,10,20\n0,50.5,60\n"))
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as z:
        assert z["tracks"].shape == (1, 2, 2) and z["visible"].shape == (1, 2)
        np.testing.assert_array_equal(z["tracks"][0], [[10, 20], [50.5, 60]])
        assert z["visible"].all()


@pytest.mark.parametrize("t, needle", [("nan", "finite"), ("inf", "finite"), ("-1", "must be >= 0"),
                                       ("2.5", "integer frame index"), ("1e400", "finite")])
def test_bad_frame_index_in_queries_is_refused(t, needle, moving_video, tmp_path):
    out = tmp_path / "out.npz"
    _refused(_track(moving_video, out, queries=_queries(tmp_path / "q.csv", f"0,5,5\n{t},10,10\n")), needle)
    assert not out.exists()


def test_ten_thousand_queries_with_lk(moving_video, tmp_path):
    rng = np.random.default_rng(0)
    n = 10_000
    q = np.stack([rng.integers(0, 12, n), rng.uniform(0, 95, n), rng.uniform(0, 79, n)], 1)
    path = tmp_path / "q.csv"
    path.write_text("t,x,y\n" + "\n".join(f"{int(t)},{float(x)!r},{float(y)!r}" for t, x, y in q) + "\n")
    out = tmp_path / "t.npz"
    proc = _track(moving_video, out, queries=path)
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as z:
        assert z["tracks"].shape == (12, n, 2) and np.isfinite(z["tracks"]).all()
        assert z["visible"][q[:, 0].astype(int), np.arange(n)].all()      # every point at its own frame


def test_more_queries_than_the_limit_names_the_limit(moving_video, tmp_path):
    path = tmp_path / "q.csv"
    path.write_text("t,x,y\n" + "0,10,10\n" * (MAX_QUERIES + 1))
    out = tmp_path / "out.npz"
    line = _refused(_track(moving_video, out, queries=path), f"more than {MAX_QUERIES}")
    assert "limit" in line
    assert not out.exists()


@pytest.mark.parametrize("case, needle", [
    ("parent-is-a-file", "output folder is not a folder"),
    ("output-is-a-folder", "output path is a folder"),
    ("unwritable-folder", "output folder"),       # /proc refuses new files, even to root
])
def test_unwritable_output_is_refused_before_tracking(case, needle, moving_video, tmp_path):
    if case == "parent-is-a-file":
        (tmp_path / "afile").write_text("x")
        out = tmp_path / "afile" / "out.npz"
    elif case == "output-is-a-folder":
        out = tmp_path / "adir"
        out.mkdir()
    else:
        if not Path("/proc/self").is_dir():
            pytest.skip("no /proc on this system")
        out = Path("/proc") / "s3tracker-test-out.npz"
    _refused(_track(moving_video, out), needle)
    if case == "output-is-a-folder":
        assert out.is_dir() and not any(out.iterdir())
    else:
        assert not out.exists()
    _no_temporaries(tmp_path)


@pytest.mark.parametrize("args, needle", [
    (["track", "{video}", "--grid", "0", "--output", "{out}", "--tracker", "lk"], "--grid: must be >= 1"),
    (["track", "{video}", "--grid", "100000", "--output", "{out}", "--tracker", "lk"], f"at most {MAX_QUERIES}"),
    (["track", "{video}", "--grid", "3"], "required: --output"),
    (["track", "{video}", "--grid", "3", "--output", "{out}", "--device", "tpu"], "invalid choice: 'tpu'"),
    (["track", "{video}", "--grid", "3", "--output", "{out}", "--checkpoint", "w.safetensors", "--tracker", "lk"],
     "applies to"),
    (["evaluate", "{tmp}", "--json", "{tmp}/e.json", "--max-clips", "0"], "--max-clips: must be >= 1"),
    (["make-data", "{tmp}/d", "--size", "abc"], "expected WxH"),
    (["train", "--data", "{video}", "--out", "{tmp}/r", "--steps", "0"], "--steps: must be >= 1"),
    (["train", "--data", "{video}", "--out", "{tmp}/r", "--batch-size", "0"], "--batch-size: must be >= 1"),
    (["train", "--data", "{video}", "--out", "{tmp}/r", "--gap", "0"], "--gap: must be >= 1"),
    (["train", "--data", "{video}", "--out", "{tmp}/r", "--lr", "nan"], "--lr: must be a positive finite"),
    (["train", "--data", "{video}", "--out", "{tmp}/r", "--checkpoint-every", "0"], "--checkpoint-every"),
    (["train", "--data", "{video}", "--out", "{tmp}/r", "--seed", "-1"], "--seed: must be >= 0"),
    (["train", "--data", "{video}", "--out", "{tmp}/r", "--steps", "2", "--size", "80x64", "--val-every", "0",
      "--crop-bottom", "80", "--device", "cpu"], "removes every row"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
])
def test_bad_options_are_one_line_exit_2(args, needle, moving_video, tmp_path):
    fill = {"video": str(moving_video), "out": str(tmp_path / "o.npz"), "tmp": str(tmp_path)}
    proc = _cli(*(a.format(**fill) for a in args))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and re.match(r"s3tracker( [a-z-]+)?: error: ", lines[0]) and needle in lines[0], \
        proc.stderr
    assert not (tmp_path / "o.npz").exists() and not (tmp_path / "e.json").exists()
    run = tmp_path / "r"
    assert not run.exists() or not any(run.iterdir())      # no checkpoint, log or curves


def _stir_dataset(root: Path, start=((10, 10, 5, 4), (30, 20, 6, 6)), end=((40, 30, 3, 3),)) -> Path:
    seq = root / "1" / "left" / "seq01"
    (seq / "frames").mkdir(parents=True)
    (seq / "segmentation").mkdir()
    write_moving_video(seq / "frames" / "0ms-400ms-visible.mp4", frames=4, width=64, height=48)
    for name, rects in (("icgstartseg.png", start), ("icgendseg.png", end)):
        mask = np.zeros((48, 64), np.uint8)
        for x, y, w, h in rects:
            mask[y: y + h, x: x + w] = 255
        cv2.imwrite(str(seq / "segmentation" / name), mask)
    return seq


@pytest.mark.parametrize("case, needle", [("missing-end-mask", "missing segmentation mask"),
                                          ("empty-start-mask", "start mask has no blobs"),
                                          ("corrupt-start-mask", "cannot decode segmentation mask"),
                                          ("corrupt-video", "cannot decode video")])   # found mid-evaluation
def test_evaluate_refuses_a_broken_stir_folder_and_writes_no_json(case, needle, tmp_path):
    seq = _stir_dataset(tmp_path / "ds", start=() if case == "empty-start-mask" else ((10, 10, 5, 4),))
    if case == "missing-end-mask":
        (seq / "segmentation" / "icgendseg.png").unlink()
    elif case == "corrupt-start-mask":
        (seq / "segmentation" / "icgstartseg.png").write_bytes(b"\x89PNG garbage")
    elif case == "corrupt-video":
        (seq / "frames" / "0ms-400ms-visible.mp4").write_bytes(b"\x00garbage" * 50)
    out = tmp_path / "out"
    out.mkdir()
    proc = _cli("evaluate", str(tmp_path / "ds"), "--tracker", "lk", "--json", str(out / "res.json"))
    _refused(proc, needle)
    assert not any(out.iterdir())         # neither the JSON nor the positions file, no temporaries
    (out / "res.json").write_text("previous")
    _refused(_cli("evaluate", str(tmp_path / "ds"), "--tracker", "lk", "--json", str(out / "res.json")), needle)
    assert (out / "res.json").read_text() == "previous" and len(list(out.iterdir())) == 1


def test_evaluate_works_on_a_sound_stir_folder(tmp_path):
    _stir_dataset(tmp_path / "ds")
    js = tmp_path / "res.json"
    proc = _cli("evaluate", str(tmp_path / "ds"), "--tracker", "lk", "--json", str(js))
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    res = json.loads(js.read_text())
    assert res["stir"]["n_points"] == 2 and (tmp_path / "res_positions.json").is_file()
    assert (js.stat().st_mode & 0o777) == 0o666 & ~_umask()      # the usual permissions, not mkstemp's 0600


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# --------------------------------------------------------------------------------------
# 2. Fuzzing the readers: nothing but InputError
# --------------------------------------------------------------------------------------

def _only_input_error(reader, path: Path) -> None:
    try:
        reader(path)
    except InputError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg and len(msg) < 1000, msg      # one line for the CLI to print


def _in_temp_file(name: str, data: bytes):
    d = tempfile.TemporaryDirectory()
    p = Path(d.name) / name
    p.write_bytes(data)
    return d, p


_JSON_LEAF = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True, allow_infinity=True),
                       st.text(max_size=8), st.integers(min_value=-10**30, max_value=10**30))
_JSON = st.recursive(_JSON_LEAF, lambda kids: st.lists(kids, max_size=4)
                     | st.dictionaries(st.text(max_size=6), kids, max_size=4), max_leaves=20)
_POINT = st.one_of(st.none(), st.lists(st.one_of(st.floats(), st.integers(), st.none(), st.text(max_size=3),
                                                 st.booleans()), min_size=1, max_size=3), _JSON)
_FRAME_KEY = st.one_of(st.integers(0, 10**12).map(str), st.integers(0, 999).map(lambda i: f"frame_{i:06d}"),
                       st.integers(0, 99).map(lambda i: f"{i}.png"), st.text(max_size=6))
_LABELS = st.one_of(st.dictionaries(_FRAME_KEY, st.lists(_POINT, max_size=4), max_size=5), _JSON)


@FUZZ
@given(data=st.binary(max_size=300))
def test_fuzz_labels_json_arbitrary_bytes(data):
    d, p = _in_temp_file("labels.json", data)
    with d:
        _only_input_error(read_labels_json, p)


@FUZZ
@given(obj=_LABELS)
def test_fuzz_labels_json_structured(obj):
    text = json.dumps(obj, allow_nan=True)
    d, p = _in_temp_file("labels.json", text.encode())
    with d:
        _only_input_error(read_labels_json, p)


_YAML_LEAF = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.integers(), st.floats(),
                       st.text(max_size=6))
_YAML = st.recursive(_YAML_LEAF, lambda kids: st.lists(kids, max_size=4)
                     | st.dictionaries(st.one_of(st.text(max_size=6), st.integers()), kids, max_size=4),
                     max_leaves=20)
_BOX = st.one_of(st.none(), st.lists(st.one_of(st.floats(), st.integers(), st.integers(-10**500, 10**500),
                                               st.none(), st.text(max_size=2)), max_size=5), _YAML)
_ENTRY = st.one_of(
    st.none(),
    st.tuples(_YAML_LEAF, _YAML_LEAF, st.one_of(st.none(), st.lists(_BOX, max_size=3), _YAML)).map(list),
    st.fixed_dictionaries({"is_visible_in_both_stereo": _YAML_LEAF, "is_difficult": _YAML_LEAF,
                           "bbxs": st.one_of(st.none(), st.lists(_BOX, max_size=3))}),
    _YAML)
_GT = st.one_of(st.lists(_ENTRY, max_size=5),
                st.dictionaries(st.one_of(st.integers(-5, 10**8), st.floats(), st.text(max_size=4)), _ENTRY,
                                max_size=4),
                _YAML)
# YAML text with the tokens that reach the special constructors and odd scalars.
_YAML_WORDS = st.sampled_from(["!!opencv-matrix", "!!opencv-nd-matrix", "!!python/tuple", "!!python/object:os.system",
                               "rows:", "cols:", "dt:", "data:", "sizes:", "d", "3f", "u", ".inf", "-.inf", ".nan",
                               "9" * 400, "[", "]", "{", "}", "-", ":", ",", "&a", "*a", "%YAML:1.0", "\n", "  ",
                               "1", "0", "-1", "true", "null", "M1", "'x'", "?"])
_YAML_TEXT = st.lists(_YAML_WORDS, max_size=25).map(" ".join)


def _cv_matrix(rows, cols, dt, data) -> str:
    return f"%YAML:1.0\n---\nM1: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: {dt}\n   data: {data}\n"


_CV_SCALAR = st.one_of(st.integers(-3, 5), st.sampled_from([".inf", "-.inf", ".nan", "9" * 400, "x", "[]", "null",
                                                            "1.5", "[1, 2]", "{a: 1}"]))
_CALIB_TEXT = st.builds(_cv_matrix, _CV_SCALAR, _CV_SCALAR,
                        st.sampled_from(["d", "f", "3d", "q", "", "[d]", "1"]),
                        st.one_of(st.lists(st.one_of(st.floats(), st.integers(-10**400, 10**400), st.text(max_size=2)),
                                           max_size=9).map(lambda v: yaml.safe_dump(v, default_flow_style=True).strip()),
                                  _CV_SCALAR.map(str)))


def _dump(obj) -> bytes:
    return yaml.safe_dump(obj, allow_unicode=True).encode()


@FUZZ
@given(data=st.binary(max_size=300), reader=st.sampled_from([read_keypoint_gt, read_calibration]))
def test_fuzz_surgt_yaml_arbitrary_bytes(data, reader):
    d, p = _in_temp_file("x.yaml", data)
    with d:
        _only_input_error(reader, p)


@FUZZ
@given(data=st.one_of(_GT.map(_dump), _YAML_TEXT.map(str.encode)),
       reader=st.sampled_from([read_keypoint_gt, read_calibration]))
def test_fuzz_surgt_yaml_structured(data, reader):
    d, p = _in_temp_file("gt_rectified_1.yaml", data)
    with d:
        _only_input_error(reader, p)


@FUZZ
@given(text=_CALIB_TEXT)
def test_fuzz_surgt_calibration_structured(text):
    d, p = _in_temp_file("calibration.yaml", text.encode())
    with d:
        _only_input_error(read_calibration, p)


def test_surgt_overflowing_numbers_are_input_errors(tmp_path):
    """The cases the fuzzing found (OverflowError escaped the readers before the fix)."""
    cases = [(read_calibration, _cv_matrix(".inf", 1, "d", "[1]")),
             (read_calibration, _cv_matrix(1, 1, "d", "[" + "9" * 400 + "]")),
             (read_calibration, "rows: " + "9" * 400 + "\n"),
             (read_keypoint_gt, "{.inf: [true, false, null]}\n"),
             (read_keypoint_gt, "- [true, false, [[" + "9" * 400 + ", 1, 1, 1], null]]\n")]
    for i, (reader, text) in enumerate(cases):
        p = tmp_path / f"{i}.yaml"
        p.write_text(text)
        with pytest.raises(InputError, match=str(p)):
            reader(p)


# --------------------------------------------------------------------------------------
# 3. Training faults
# --------------------------------------------------------------------------------------

def _train_args(video: Path, out: Path, steps: int, *extra: str) -> list[str]:
    return ["train", "--data", str(video), "--out", str(out), "--steps", str(steps), "--size", "80x64",
            "--batch-size", "1", "--checkpoint-every", "1", "--val-every", "0", "--device", "cpu", *extra]


def _saved_step(path: Path) -> int:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return int(json.loads(f.metadata()["meta"])["step"])
    except Exception:      # not there yet (the rename is atomic, so never half-written)
        return -1


def _tensors(path: Path) -> dict[str, torch.Tensor]:
    _, model, other, _ = read_checkpoint(path)
    return {**{f"model.{k}": v for k, v in model.items()}, **other}


@pytest.mark.slow
def test_sigkill_during_training_then_resume_equals_an_uninterrupted_run(moving_video, tmp_path):
    n = 12
    py = [sys.executable, "-m", "s3tracker"]
    full = subprocess.Popen(py + _train_args(moving_video, tmp_path / "full", n), env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _kill_and_resume(py, n, moving_video, tmp_path / "killed")
        assert full.wait(timeout=HANG_S) == 0, full.stderr.read()[-2000:]
    finally:
        if full.poll() is None:
            full.kill()
            full.wait()
    a = _tensors(tmp_path / "full" / "checkpoint.safetensors")
    b = _tensors(tmp_path / "killed" / "checkpoint.safetensors")
    assert _saved_step(tmp_path / "killed" / "checkpoint.safetensors") == n
    assert _saved_step(tmp_path / "full" / "checkpoint.safetensors") == n
    assert a.keys() == b.keys() and any(k.startswith("optim.") for k in a)
    for k in a:
        assert torch.equal(a[k], b[k]), k          # weights and optimiser moments, bitwise


def _kill_and_resume(py: list[str], n: int, moving_video: Path, run: Path) -> None:
    victim = subprocess.Popen(py + _train_args(moving_video, run, n), env=ENV,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = run / "checkpoint.safetensors"
    deadline = time.monotonic() + HANG_S
    try:
        while _saved_step(ckpt) < 2:
            assert victim.poll() is None, f"training ended (status {victim.returncode}) before it was killed"
            assert time.monotonic() < deadline, f"no checkpoint at step >= 2 within {HANG_S} s"
            time.sleep(0.01)
        victim.send_signal(signal.SIGKILL)
        victim.wait(timeout=30)
    finally:
        if victim.poll() is None:
            victim.kill()
            victim.wait()
    assert victim.returncode == -signal.SIGKILL
    killed_at = _saved_step(ckpt)
    assert 2 <= killed_at < n, killed_at
    load_model(ckpt)                                 # the checkpoint left by the kill loads
    load_model(run / "model.safetensors")
    # A kill during a save leaves that save's temporary (a hidden file); plant one for sure.
    (run / ".checkpoint.k1ll3d.safetensors").write_bytes(b"half a checkpoint")

    proc = _cli(*_train_args(moving_video, run, n, "--resume"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    _no_temporaries(run)                             # resuming removed them


def _spy_training(monkeypatch, nan_steps):
    """Patch the trainer so that the images of `nan_steps` (a set, or None for all) are NaN;
    returns {step: the weights at the start of that step}."""
    import s3tracker.train.trainer as trainer

    nets, snapshots = [], {}
    real_batch = trainer.make_batch

    class SpyNet(trainer.S3Net):
        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            nets.append(self)

    def batch(bank, opts, size, step, rank, grid):
        snapshots[step] = {k: v.detach().clone() for k, v in nets[-1].state_dict().items()}
        vf_t, *rest = real_batch(bank, opts, size, step, rank, grid)
        if nan_steps is None or step in nan_steps:
            vf_t = torch.full_like(vf_t, float("nan"))
        return (vf_t, *rest)

    monkeypatch.setattr(trainer, "S3Net", SpyNet)
    monkeypatch.setattr(trainer, "make_batch", batch)
    return nets, snapshots


def _equal_states(a, b) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_non_finite_losses_are_skipped_and_never_reach_the_weights(moving_video, tmp_path, monkeypatch, capsys):
    from s3tracker.train.trainer import TrainOptions, train

    nets, snaps = _spy_training(monkeypatch, nan_steps={1, 2})
    opts = TrainOptions(data=[str(moving_video)], out=str(tmp_path / "run"), steps=5, batch_size=1, size=(64, 80),
                        warmup=1, checkpoint_every=1, log_every=1, val_every=0, progress=False, device="cpu")
    train(opts)
    out = capsys.readouterr().out
    assert "step 1: non-finite loss, step skipped (1 in a row)" in out
    assert "step 2: non-finite loss, step skipped (2 in a row)" in out
    assert not _equal_states(snaps[0], snaps[1])                    # a good step moves the weights
    assert _equal_states(snaps[1], snaps[2]) and _equal_states(snaps[2], snaps[3])   # a NaN step does not
    tensors = _tensors(tmp_path / "run" / "checkpoint.safetensors")
    assert all(torch.isfinite(v).all() for v in tensors.values())   # weights and Adam moments
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 4, 5] and all(np.isfinite(r["loss"]) for r in log)


def test_only_non_finite_losses_stop_training_with_one_line(moving_video, tmp_path, monkeypatch, capsys):
    from s3tracker.train.trainer import MAX_BAD_STEPS

    nets, snaps = _spy_training(monkeypatch, nan_steps=None)
    run = tmp_path / "run"
    rc = main(_train_args(moving_video, run, 50))
    cap = capsys.readouterr()
    assert rc == 2
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and f"{MAX_BAD_STEPS} non-finite losses in a row" in lines[0], cap.err
    assert len(snaps) == MAX_BAD_STEPS                           # it stopped right there
    torch.manual_seed(0)
    initial = S3Net(_small_80x64()).state_dict()
    assert _equal_states(initial, nets[-1].state_dict())        # the weights never moved
    assert not (run / "checkpoint.safetensors").exists()         # nothing worth saving was written


def _small_80x64() -> ModelConfig:
    from s3tracker.model.config import get_config

    return ModelConfig(**{**get_config("small").to_dict(), "image_size": (64, 80)})


def test_disk_full_while_saving_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    torch.manual_seed(0)
    net = S3Net(TINY)
    path = save_checkpoint(tmp_path / "checkpoint.safetensors", TINY, net.state_dict(), meta={"step": 1})
    before = path.read_bytes()

    def full_disk(tensors, filename, metadata):
        with open(filename, "wb") as f:
            f.write(b"\x00" * 1000)                  # a part was written when the disk filled up
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ckpt_mod, "write_safetensors", full_disk)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    with pytest.raises(InputError) as ei:
        save_checkpoint(path, TINY, net.state_dict(), meta={"step": 2})
    msg = str(ei.value)
    assert str(path) in msg and os.strerror(errno.ENOSPC) in msg and "\n" not in msg
    assert path.read_bytes() == before
    _, _, _, meta = read_checkpoint(path)
    assert meta["step"] == 1
    load_model(path)
    _no_temporaries(tmp_path)


def test_disk_full_during_training_is_one_line_and_keeps_the_last_checkpoint(moving_video, tmp_path, monkeypatch,
                                                                            capsys):
    real_save = ckpt_mod.write_safetensors
    calls = []

    def fills_up(tensors, filename, metadata):
        calls.append(filename)
        if len(calls) > 2:                           # step 1 saves two files; step 2 finds the disk full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_save(tensors, filename, metadata)

    monkeypatch.setattr(ckpt_mod, "write_safetensors", fills_up)
    run = tmp_path / "run"
    rc = main(_train_args(moving_video, run, 4))
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "No space left on device" in err[0], err
    assert _saved_step(run / "checkpoint.safetensors") == 1
    load_model(run / "checkpoint.safetensors")
    _no_temporaries(run)


# --------------------------------------------------------------------------------------
# 4. Safe loading
# --------------------------------------------------------------------------------------

def _raw_checkpoint(path: Path, config: dict | str, fmt: str = str(FORMAT_VERSION), kind: str = "s3net",
                    state: dict | None = None) -> Path:
    from safetensors.torch import save_file

    torch.manual_seed(0)
    state = S3Net(TINY).state_dict() if state is None else state
    save_file({f"model.{k}": v.contiguous() for k, v in state.items()}, str(path),
              metadata={"format": fmt, "kind": kind, "meta": "{}",
                        "config": config if isinstance(config, str) else json.dumps(config)})
    return path


class _Tripwire:
    """Unpickling this creates a marker file: proof that a loader ran pickle."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_checkpoint_refusals_say_why(tmp_path):
    good = TINY.to_dict()
    cases = {
        "future-format": (_raw_checkpoint(tmp_path / "f.safetensors", good, fmt=str(FORMAT_VERSION + 1)),
                          f"has format '{FORMAT_VERSION + 1}'"),
        "unknown-key": (_raw_checkpoint(tmp_path / "u.safetensors", {**good, "heads": 4}),
                        "unknown or missing keys: ['heads']"),
        "missing-name": (_raw_checkpoint(tmp_path / "n.safetensors", {k: v for k, v in good.items() if k != "name"}),
                         "missing keys"),
        "other-kind": (_raw_checkpoint(tmp_path / "k.safetensors", good, kind="visibility"),
                       "holds a 'visibility' model"),
        "config-not-json": (_raw_checkpoint(tmp_path / "j.safetensors", "{not json"), "unreadable config"),
        "config-deep": (_raw_checkpoint(tmp_path / "d.safetensors", "[" * 100_000 + "]" * 100_000),
                        "config"),
        "channels-text": (_raw_checkpoint(tmp_path / "c.safetensors", {**good, "channels": "abc"}), "channels"),
        "absurd-size": (_raw_checkpoint(tmp_path / "b.safetensors", {**good, "blocks": 10**9}), "blocks"),
        "wrong-shapes": (_raw_checkpoint(tmp_path / "w.safetensors", {**good, "dim": 32}),
                         "with wrong shapes"),
        "missing-tensor": (_raw_checkpoint(tmp_path / "m.safetensors", good,
                                           state=dict(list(S3Net(TINY).state_dict().items())[1:])),
                           "1 missing"),
    }
    for name, (path, needle) in cases.items():
        with pytest.raises(InputError) as ei:
            load_model(path)
        msg = str(ei.value)
        assert needle in msg and str(path) in msg and "\n" not in msg, (name, msg)


@pytest.mark.slow
def test_a_pickle_renamed_safetensors_is_refused_and_never_unpickled(moving_video, tmp_path):
    marker = tmp_path / "unpickled"
    plain = tmp_path / "plain.safetensors"
    plain.write_bytes(pickle.dumps({"model": _Tripwire(marker)}))
    zipped = tmp_path / "torch.safetensors"
    torch.save({"model": _Tripwire(marker), "w": torch.zeros(3)}, zipped)   # torch's zip-of-pickle format
    for path in (plain, zipped):
        with pytest.raises(InputError, match="not a safetensors checkpoint"):
            load_model(path)
        _refused(_track(moving_video, tmp_path / "o.npz", "--tracker", "s3", "--checkpoint", str(path)),
                 "not a safetensors checkpoint")
    assert not marker.exists()


@functools.lru_cache(maxsize=1)
def _tiny_checkpoint_bytes() -> bytes:
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as d:
        return save_checkpoint(Path(d) / "t.safetensors", TINY, S3Net(TINY).state_dict()).read_bytes()


@FUZZ
@given(cut=st.integers(0, 10**6), flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=4))
def test_fuzz_damaged_checkpoint_files(cut, flips):
    data = bytearray(_tiny_checkpoint_bytes())
    data = data[: cut % (len(data) + 1)] if cut % 3 else data
    for pos, value in flips:
        if data:
            data[pos % min(len(data), 600)] = value         # most flips land in the JSON header
    d, p = _in_temp_file("x.safetensors", bytes(data))
    with d:
        try:
            load_model(p)
        except InputError:
            pass


_CFG_VALUE = st.one_of(st.none(), st.booleans(), st.integers(-2, 9), st.integers(), st.floats(), st.text(max_size=4),
                       st.lists(st.one_of(st.integers(-2, 40), st.text(max_size=2), st.floats()), max_size=4),
                       st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@FUZZ
@given(changes=st.dictionaries(st.sampled_from(list(TINY.to_dict()) + ["extra"]), _CFG_VALUE, max_size=3),
       drop=st.lists(st.sampled_from(list(TINY.to_dict())), max_size=2))
def test_fuzz_checkpoint_config(changes, drop):
    cfg = {**TINY.to_dict(), **changes}
    for k in drop:
        cfg.pop(k, None)
    d = tempfile.TemporaryDirectory()
    with d:
        p = _raw_checkpoint(Path(d.name) / "c.safetensors", cfg)
        try:
            load_model(p)
        except InputError:
            pass


# --------------------------------------------------------------------------------------
# 5. No network
# --------------------------------------------------------------------------------------

@pytest.fixture
def no_network(monkeypatch):
    """Every way of opening a connection (or resolving a name) raises and is recorded."""
    attempts: list[str] = []

    def refuse(what):
        def guard(*args, **kw):
            attempts.append(f"{what}{args[:2]}")
            raise OSError(errno.ENETUNREACH, f"network use in a test: {what}")
        return guard

    real_socket = socket.socket
    monkeypatch.setattr(real_socket, "connect", refuse("socket.connect"))
    monkeypatch.setattr(real_socket, "connect_ex", refuse("socket.connect_ex"))
    monkeypatch.setattr(socket, "socket", refuse("socket.socket"))
    monkeypatch.setattr(socket, "create_connection", refuse("socket.create_connection"))
    monkeypatch.setattr(socket, "getaddrinfo", refuse("socket.getaddrinfo"))
    monkeypatch.setattr(socket, "gethostbyname", refuse("socket.gethostbyname"))
    return attempts


def test_tracking_and_training_never_touch_the_network(no_network, moving_video, tiny_checkpoint, tmp_path,
                                                       capsys):
    with pytest.raises(OSError):                    # the guard works...
        socket.create_connection(("example.org", 80))
    assert no_network == ["socket.create_connection(('example.org', 80),)"]
    no_network.clear()                              # ...and from here on nothing may trip it
    q = _queries(tmp_path / "q.csv", "0,40,40\n2,20,30\n")
    for tracker in (["--tracker", "lk"], ["--tracker", "s3", "--checkpoint", str(tiny_checkpoint)]):
        out = tmp_path / f"{tracker[1]}.npz"
        assert main(["track", str(moving_video), "--queries", str(q), "--output", str(out), *tracker]) == 0, \
            capsys.readouterr().err
        with np.load(out) as z:
            assert z["tracks"].shape == (12, 2, 2)
    assert main(_train_args(moving_video, tmp_path / "run", 1)) == 0, capsys.readouterr().err
    assert load_model(tmp_path / "run" / "model.safetensors") is not None
    assert no_network == []


# --------------------------------------------------------------------------------------
# 6. Determinism
# --------------------------------------------------------------------------------------

@pytest.mark.slow
def test_tracks_are_bitwise_repeatable(moving_video, tiny_checkpoint, tmp_path):
    q = _queries(tmp_path / "q.csv", "0,40,40\n0,70.25,20.5\n4,30,60\n")
    runs = {}
    for name, extra in (("lk", ("--tracker", "lk")), ("s3", ("--tracker", "s3", "--checkpoint", str(tiny_checkpoint)))):
        procs = [subprocess.Popen([sys.executable, "-m", "s3tracker", "track", str(moving_video), "--queries", str(q),
                                   "--output", str(tmp_path / f"{name}{i}.npz"), *extra], env=ENV,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for i in range(2)]
        for p in procs:
            assert p.wait(timeout=HANG_S) == 0, p.stderr.read()
        a, b = (np.load(tmp_path / f"{name}{i}.npz") for i in range(2))
        for key in ("tracks", "visible", "queries"):
            assert a[key].tobytes() == b[key].tobytes(), (name, key)
        runs[name] = a["tracks"]
    assert not np.array_equal(runs["lk"], runs["s3"])       # two different trackers really ran


@pytest.mark.slow
def test_training_twice_with_one_seed_gives_identical_weights(moving_video, tmp_path):
    from s3tracker.train.trainer import TrainOptions, train

    for name in ("a", "b"):
        train(TrainOptions(data=[str(moving_video)], out=str(tmp_path / name), steps=2, batch_size=1,
                           size=(64, 80), warmup=1, checkpoint_every=2, val_every=0, progress=False, device="cpu"))
    a, b = (_tensors(tmp_path / name / "checkpoint.safetensors") for name in ("a", "b"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    torch.manual_seed(0)
    initial = S3Net(_small_80x64()).state_dict()
    assert not all(torch.equal(initial[k], a[f"model.{k}"]) for k in initial)    # training did change them
