"""The SurgT challenge layout (Cartucho et al., MICCAI 2022): one case-sample folder.

Files in a case folder::

    video.mp4             both views in one frame, side by side (left | right) by default
    calibration.yaml      OpenCV FileStorage YAML: R (3x3), T (1x3), M1, M2 (3x3), D1, D2 (1x5)
    info.yaml             optional: video_stack ("horizontal" | "vertical"),
                          resolution {width, height} of ONE view, name_video,
                          name_ground_truth (list of keypoint files)
    gt_rectified_<k>.yaml optional, one per keypoint k: a list with one entry per frame,
                          [is_visible_in_both_stereo, is_difficult, bboxes], bboxes null
                          or [left box, right box], a box [u, v, width, height] in pixels
                          of the RECTIFIED views

Without info.yaml the video is `video.mp4`, stacked side by side, and the keypoint files
are `gt_rectified_*.yaml` in numeric order. A box's centre is (u + width / 2, v + height / 2).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
import yaml

from s3tracker.data.stereo import StereoCalibration, stir_calibration, surgt_calibration
from s3tracker.data.video import Video, VideoWriter, open_video
from s3tracker.errors import InputError

STACKS = ("horizontal", "vertical")

_CV_DTYPES = {"u": np.uint8, "c": np.int8, "w": np.uint16, "s": np.int16, "i": np.int32,
              "f": np.float32, "d": np.float64, "h": np.float16}


class _OpenCvLoader(yaml.SafeLoader):
    """SafeLoader that understands OpenCV's `!!opencv-matrix` / `!!opencv-nd-matrix`."""


def _construct_cv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> np.ndarray:
    m = loader.construct_mapping(node, deep=True)
    dt = str(m.get("dt", "d"))
    ch = re.fullmatch(r"(\d*)([ucwsifdh])", dt)
    if not ch:
        raise ValueError(f"unknown matrix element type {dt!r}")
    channels = int(ch.group(1) or 1)
    if "sizes" in m:
        shape = [int(s) for s in m["sizes"]]
    else:
        shape = [int(m["rows"]), int(m["cols"])]
    if channels > 1:
        shape.append(channels)
    data = m.get("data", [])
    if not isinstance(data, list):
        data = [data]
    values = np.asarray([float(v) for v in data], dtype=np.float64)
    if values.size != int(np.prod(shape)):
        raise ValueError(f"matrix of shape {tuple(shape)} holds {values.size} values")
    return values.reshape(shape)


_OpenCvLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _construct_cv_matrix)
_OpenCvLoader.add_constructor("tag:yaml.org,2002:opencv-nd-matrix", _construct_cv_matrix)


class _GtLoader(yaml.SafeLoader):
    """SafeLoader that also reads `!!python/tuple` (PyYAML's dump of a tuple) as a list."""


_GtLoader.add_constructor("tag:yaml.org,2002:python/tuple",
                          lambda loader, node: loader.construct_sequence(node, deep=True))


def _load_yaml(path: Path, loader: type, what: str) -> Any:
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except OSError as exc:
        raise InputError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise InputError(f"{what} is not UTF-8 text: {path}") from None
    # OpenCV writes "%YAML:1.0", which is not a valid YAML directive: drop any directive line.
    text = re.sub(r"\A(?:\s*%[^\n]*\n)+", "", text)
    try:
        return yaml.load(text, Loader=loader)  # noqa: S506 (Safe-based loaders only)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or exc.__class__.__name__
        raise InputError(f"{path}: {where}invalid YAML ({problem})") from None
    except (ValueError, TypeError, KeyError, RecursionError, OverflowError) as exc:   # e.g. rows: .inf
        raise InputError(f"{path}: malformed {what} ({exc})") from None


def read_calibration(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read an OpenCV FileStorage YAML -> {name: float64 array} with matrices in their
    stored shape (SurgT: R (3, 3), T (1, 3), M1/M2 (3, 3), D1/D2 (1, 5)) and scalars as
    0-d arrays. Non-numeric entries are kept as they are."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"missing calibration file: {path}")
    data = _load_yaml(path, _OpenCvLoader, "calibration file")
    if not isinstance(data, dict):
        raise InputError(f"{path}: calibration must be a mapping of named matrices")
    out: dict[str, np.ndarray] = {}
    for key, value in data.items():
        if isinstance(value, np.ndarray):
            out[str(key)] = value
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                out[str(key)] = np.asarray(float(value))
            except OverflowError:   # an integer too large for a float
                raise InputError(f"{path}: {key} is too large a number: {str(value)[:20]}...") from None
        else:
            out[str(key)] = value
    return out


def read_surgt_calibration(path: str | os.PathLike, width: int | None = None,
                           height: int | None = None) -> StereoCalibration:
    """Read a SurgT calibration.yaml -> `StereoCalibration` (`InputError` in one line)."""
    return surgt_calibration(read_calibration(path), str(path), width, height)


@dataclass
class SurgtKeypoint:
    """Ground truth of one keypoint over T frames (T = the gt file's length).

    visible (T,) bool (is_visible_in_both_stereo), difficult (T,) bool, left_boxes and
    right_boxes (T, 4) float64 u, v, width, height pixels in the rectified views (NaN where
    absent), centres and right_centres (T, 2) float64 x, y box centres (NaN where absent).
    """

    path: Path
    visible: np.ndarray
    difficult: np.ndarray
    left_boxes: np.ndarray
    right_boxes: np.ndarray
    centres: np.ndarray
    right_centres: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))


def _as_flag(path: Path, frame: int, name: str, v: Any) -> bool:
    if isinstance(v, bool):
        return v
    if isinstance(v, int) and v in (0, 1):
        return bool(v)
    if v is None:
        return False
    raise InputError(f"{path}: frame {frame}: {name} must be true or false, found {v!r}"[:200])


def _as_box(path: Path, frame: int, v: Any) -> np.ndarray:
    if v is None:
        return np.full(4, np.nan)
    if (not isinstance(v, list) or len(v) != 4
            or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)):
        raise InputError(f"{path}: frame {frame}: a box must be [u, v, width, height], found {v!r}"[:200])
    try:
        box = np.asarray(v, dtype=np.float64)
    except OverflowError:   # an integer too large for a float
        box = np.full(4, np.inf)
    if not np.all(np.isfinite(box)):
        raise InputError(f"{path}: frame {frame}: box values must be finite")
    return box


def _entry(path: Path, frame: int, e: Any) -> tuple[bool, bool, Any]:
    if isinstance(e, dict):
        vis = next((v for k, v in e.items() if "visible" in str(k)), None)
        dif = next((v for k, v in e.items() if "difficult" in str(k)), None)
        boxes = next((v for k, v in e.items() if "bb" in str(k) or "box" in str(k)), None)
        return vis, dif, boxes
    if isinstance(e, list) and len(e) == 3:
        return e[0], e[1], e[2]
    raise InputError(f"{path}: frame {frame}: expected [is_visible, is_difficult, bboxes], "
                     f"found {e!r}"[:200])


def read_keypoint_gt(path: str | os.PathLike) -> SurgtKeypoint:
    """Read one gt_rectified_<k>.yaml -> `SurgtKeypoint`. The file is a list (entry i =
    frame i) or a mapping {frame index: entry}; frames a mapping leaves out count as
    invisible with no box."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"missing keypoint ground truth file: {path}")
    data = _load_yaml(path, _GtLoader, "keypoint ground truth")
    if isinstance(data, dict):
        try:
            items = {int(k): v for k, v in data.items()}
        except (TypeError, ValueError, OverflowError):   # OverflowError: a key .inf
            raise InputError(f"{path}: frame keys must be frame numbers") from None
        if any(k < 0 or k > 10_000_000 for k in items):
            raise InputError(f"{path}: frame numbers must be in [0, 10000000]")
        n = max(items) + 1 if items else 0
        entries: list[Any] = [items.get(i) for i in range(n)]
    elif isinstance(data, list):
        entries = data
    else:
        raise InputError(f"{path}: expected a list with one entry per frame")
    if not entries:
        raise InputError(f"{path}: no frames")
    t = len(entries)
    visible = np.zeros(t, dtype=bool)
    difficult = np.zeros(t, dtype=bool)
    left = np.full((t, 4), np.nan)
    right = np.full((t, 4), np.nan)
    for i, e in enumerate(entries):
        if e is None:
            continue
        vis, dif, boxes = _entry(path, i, e)
        visible[i] = _as_flag(path, i, "is_visible_in_both_stereo", vis)
        difficult[i] = _as_flag(path, i, "is_difficult", dif)
        if boxes is None:
            continue
        if not isinstance(boxes, list) or len(boxes) != 2:
            raise InputError(f"{path}: frame {i}: bboxes must be null or [left box, right box]")
        left[i], right[i] = _as_box(path, i, boxes[0]), _as_box(path, i, boxes[1])
    centres = left[:, :2] + left[:, 2:] / 2
    right_centres = right[:, :2] + right[:, 2:] / 2
    return SurgtKeypoint(path=path, visible=visible, difficult=difficult, left_boxes=left,
                         right_boxes=right, centres=centres, right_centres=right_centres)


def split_stereo(frame: np.ndarray, stack: str = "horizontal") -> tuple[np.ndarray, np.ndarray]:
    """Split a stacked stereo frame -> (left, right) views (views of the input, no copy).
    horizontal: (H, 2W, ...) -> two (H, W, ...); vertical: (2H, W, ...) -> two (H, W, ...)."""
    if stack not in STACKS:
        raise ValueError(f"stack must be one of {STACKS}, got {stack!r}")
    axis = 1 if stack == "horizontal" else 0
    size = frame.shape[axis]
    if size % 2:
        side = "width" if axis == 1 else "height"
        raise InputError(f"a {stack}ly stacked stereo frame needs an even {side}, got {size}")
    half = size // 2
    if axis == 1:
        return frame[:, :half], frame[:, half:]
    return frame[:half], frame[half:]


def rectification_maps(calibration: dict[str, np.ndarray], width: int, height: int
                       ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Stereo rectification maps for views of `width` x `height` pixels, as SurgT's
    benchmark builds them (zero disparity at infinity, alpha 0) -> ((map1x, map1y),
    (map2x, map2y)), each (height, width) float32 for cv2.remap."""
    try:
        m1, m2 = (np.asarray(calibration[k], np.float64).reshape(3, 3) for k in ("M1", "M2"))
        d1, d2 = (np.asarray(calibration[k], np.float64).ravel() for k in ("D1", "D2"))
        r = np.asarray(calibration["R"], np.float64).reshape(3, 3)
        t = np.asarray(calibration["T"], np.float64).reshape(3, 1)
    except (KeyError, ValueError) as exc:
        raise InputError(f"calibration lacks or has a malformed matrix: {exc}") from None
    try:
        r1, r2, p1, p2, *_ = cv2.stereoRectify(m1, d1, m2, d2, (width, height), r, t,
                                               flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
        maps1 = cv2.initUndistortRectifyMap(m1, d1, r1, p1, (width, height), cv2.CV_32FC1)
        maps2 = cv2.initUndistortRectifyMap(m2, d2, r2, p2, (width, height), cv2.CV_32FC1)
    except cv2.error:
        raise InputError("calibration cannot rectify the views (OpenCV rejected its matrices)") from None
    return (maps1[0], maps1[1]), (maps2[0], maps2[1])


@dataclass
class SurgtCase:
    """One SurgT case sample.

    `calibration` is None when calibration.yaml is absent, `info` {} when info.yaml is.
    `keypoints` is empty when there are no gt files. `view_width`, `view_height`: one
    view's size in pixels; `num_frames`, `fps`: the video's.
    """

    case_dir: Path
    video: Path
    calibration: dict[str, np.ndarray] | None
    info: dict
    keypoints: list[SurgtKeypoint]
    stack: str
    view_width: int
    view_height: int
    num_frames: int
    fps: float

    def stereo_frames(self, rectify: bool = False) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield (left, right) views, each (view_height, view_width, 3) uint8 RGB, one frame
        at a time. `rectify` remaps them with the calibration (the gt boxes' frame)."""
        maps = None
        if rectify:
            if self.calibration is None:
                raise InputError(f"cannot rectify: no calibration.yaml in {self.case_dir}")
            maps = rectification_maps(self.calibration, self.view_width, self.view_height)
        for frame in open_video(self.video):
            left, right = split_stereo(frame, self.stack)
            if maps is not None:
                left = cv2.remap(left, *maps[0], cv2.INTER_LINEAR)
                right = cv2.remap(right, *maps[1], cv2.INTER_LINEAR)
            yield left, right

    def left_frames(self, rectify: bool = False) -> Iterator[np.ndarray]:
        """Yield the left view of each frame, (view_height, view_width, 3) uint8 RGB."""
        for left, _ in self.stereo_frames(rectify):
            yield left


def iter_left_frames(case: SurgtCase, rectify: bool = False) -> Iterator[np.ndarray]:
    """The left view of each frame of `case` (see `SurgtCase.left_frames`)."""
    return case.left_frames(rectify)


def _gt_files(case_dir: Path, info: dict) -> list[Path]:
    names = info.get("name_ground_truth")
    if names is None:
        files = list(case_dir.glob("gt_rectified_*.yaml"))
        return sorted(files, key=lambda p: (int(m.group(1)) if (m := re.search(r"(\d+)", p.stem[13:]))
                                            else -1, p.name))
    if isinstance(names, str):
        names = [names]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputError(f"{case_dir / 'info.yaml'}: name_ground_truth must be a list of file names")
    return [case_dir / n for n in names]


def read_surgt(case_dir: str | os.PathLike) -> SurgtCase:
    """Read a SurgT case folder -> `SurgtCase`. Only the video is required; `InputError`
    for a missing or undecodable video and for any malformed file present."""
    case_dir = Path(case_dir)
    if not case_dir.is_dir():
        raise InputError(f"no such SurgT case folder: {case_dir}")
    info: dict = {}
    info_path = case_dir / "info.yaml"
    if info_path.is_file():
        loaded = _load_yaml(info_path, yaml.SafeLoader, "info file")
        if loaded is not None and not isinstance(loaded, dict):
            raise InputError(f"{info_path}: expected a mapping")
        info = loaded or {}
    name_video = info.get("name_video", "video.mp4")
    if not isinstance(name_video, str):
        raise InputError(f"{info_path}: name_video must be a file name")
    stack = info.get("video_stack", "horizontal")
    if stack not in STACKS:
        raise InputError(f"{info_path}: video_stack must be 'horizontal' or 'vertical', found {stack!r}")
    video_path = case_dir / name_video
    if not video_path.is_file():
        raise InputError(f"SurgT case has no video: missing {video_path}")
    video: Video = open_video(video_path)
    axis_w = 2 if stack == "horizontal" else 1
    axis_h = 1 if stack == "horizontal" else 2
    if video.width % axis_w or video.height % axis_h:
        raise InputError(f"{video_path}: a {stack}ly stacked stereo video needs an even "
                         f"{'width' if stack == 'horizontal' else 'height'}, got {video.width}x{video.height}")
    view_w, view_h = video.width // axis_w, video.height // axis_h
    res = info.get("resolution")
    if res is not None:
        try:
            iw, ih = int(res["width"]), int(res["height"])
        except (TypeError, KeyError, ValueError, OverflowError):
            raise InputError(f"{info_path}: resolution must hold integer width and height") from None
        if (iw, ih) != (view_w, view_h):
            raise InputError(f"{info_path}: resolution {iw}x{ih} does not match the video "
                             f"({video.width}x{video.height}, {stack}ly stacked: views {view_w}x{view_h})")
    calib_path = case_dir / "calibration.yaml"
    calibration = read_calibration(calib_path) if calib_path.is_file() else None
    keypoints = [read_keypoint_gt(p) for p in _gt_files(case_dir, info)]
    return SurgtCase(case_dir=case_dir, video=video_path, calibration=calibration, info=info,
                     keypoints=keypoints, stack=stack, view_width=view_w, view_height=view_h,
                     num_frames=video.num_frames, fps=video.fps)


def write_case_from_stereo_clip(left_seq: str | os.PathLike, out: str | os.PathLike, box: int = 16) -> Path:
    """Write a generated stereo clip (`make-data --stereo`: a STIR-layout left sequence
    whose groundtruth.npz has `tracks_right` and `visible_right`) as a SurgT case folder
    `out`: `video.mp4` (left | right, losslessly re-encoded), `calibration.yaml` (M1, M2,
    D1, D2, R, T in mm), `info.yaml` and one `gt_rectified_<k>.yaml` per query point, a
    `box` px square around its exact position in each view (the generator's views are
    rectified already), visible where it is visible in both views; no frame is difficult.
    Returns `out`."""
    from s3tracker.data.stir import read_stir_clip

    clip = read_stir_clip(left_seq)
    gt = clip.dense_gt
    if clip.right_video is None or clip.calib is None or gt is None or "tracks_right" not in gt:
        raise InputError(f"{left_seq}: not a generated stereo clip (make-data --stereo): needs right/, calib.json "
                         "and groundtruth.npz with tracks_right")
    left, right = open_video(clip.video), open_video(clip.right_video)
    w, h = left.width, left.height
    cal = stir_calibration(clip.calib, str(clip.seq_dir.parent.parent / "calib.json"))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with VideoWriter(out / "video.mp4", left.fps, 2 * w, h, crf=0) as wr:
        for a, b in zip(left, right):
            wr.write(np.hstack([a, b]))
    fs = cv2.FileStorage(str(out / "calibration.yaml"), cv2.FILE_STORAGE_WRITE)
    for name, value in (("M1", cal.K1), ("M2", cal.K2), ("D1", cal.D1.reshape(1, -1)), ("D2", cal.D2.reshape(1, -1)),
                        ("R", cal.R), ("T", cal.T.reshape(1, 3))):
        fs.write(name, np.asarray(value, np.float64))
    fs.release()
    both = np.asarray(gt["visible"], bool) & np.asarray(gt["visible_right"], bool)
    names = []
    for k in range(both.shape[1]):
        entries = []
        for t in range(both.shape[0]):
            boxes = [[float(x - box / 2), float(y - box / 2), float(box), float(box)]
                     for x, y in (gt["tracks"][t, k], gt["tracks_right"][t, k])]
            entries.append([bool(both[t, k]), False, boxes if both[t, k] else None])
        names.append(f"gt_rectified_{k}.yaml")
        (out / names[-1]).write_text(yaml.safe_dump(entries))
    (out / "info.yaml").write_text(yaml.safe_dump({"video_stack": "horizontal", "resolution": {"width": w, "height": h},
                                                   "name_video": "video.mp4", "name_ground_truth": names}))
    return out
