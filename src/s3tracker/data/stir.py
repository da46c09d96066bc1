"""The STIR dataset layout (Schmidt et al. 2024) and its point-label variant.

Layout::

    <root>/<id>/calib.json
    <root>/<id>/left/seqNN/frames/<start>ms-<end>ms-visible.mp4   # one mp4 per sequence
    <root>/<id>/left/seqNN/segmentation/icgstartseg.png           # tattoo masks, white on black
    <root>/<id>/left/seqNN/segmentation/icgendseg.png
    <root>/<id>/left/seqNN/*_icgstart.png, *_icgend.png          # infrared frames
    <root>/<id>/right/seqNN/...                                   # the same for the right view

Optional per left sequence:

* ``segmentation/labels.json`` (VL-SurgPT style point labels):
  ``{"<frame>": [[x, y] or null, ...], ...}``, null = occluded, the same number K of
  entries in every frame, entry k always the same physical point.
* ``groundtruth.npz`` (written by this project's synthetic generator): ``queries``
  (N, 3) float32 (t, x, y), ``tracks`` (T, N, 2) float32 pixels, ``visible`` (T, N) bool.

A point of a mask is the bounding-box centre (x + w // 2, y + h // 2) of each external
contour of its white blobs (pixels at or above half the image's full scale), in pixels.
STIRMetrics takes every contour (`RETR_TREE`), so a blob with a hole counts twice there
and once here. Start and end points are not in correspondence; their counts may differ.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import cv2
import numpy as np

from s3tracker.errors import InputError, atomic_output

START_MASK = Path("segmentation") / "icgstartseg.png"
END_MASK = Path("segmentation") / "icgendseg.png"
LABELS = Path("segmentation") / "labels.json"
DENSE_GT = "groundtruth.npz"


@dataclass
class StirClip:
    """One STIR sequence (a left `seqNN` folder and what belongs to it).

    `start_points` (N, 2) and `end_points` (M, 2) are float64 x, y pixels from the start
    and end masks (N >= 1; M may be 0 when the end mask is empty, e.g. every tattoo left
    the view). `labels` is (tracks (F, K, 2) float64 with NaN where a label is null,
    visible (F, K) bool) with one row per frame present in labels.json, rows in ascending
    frame order; `label_frames` (F,) int64 holds the video frame index of each row.
    `dense_gt` holds groundtruth.npz's arrays. `name` is the sequence's path relative to
    the dataset root, e.g. ``"3/left/seq01"`` (the positions file's key).
    """

    seq_dir: Path
    video: Path
    start_points: np.ndarray
    end_points: np.ndarray
    calib: dict | None
    right_video: Path | None
    labels: tuple[np.ndarray, np.ndarray] | None
    dense_gt: dict | None
    name: str
    label_frames: np.ndarray | None = None
    start_ir: Path | None = None
    end_ir: Path | None = None
    right_seq_dir: Path | None = field(default=None, repr=False)

    def dense_gt_tracks_start_points(self) -> bool:
        """Whether the dense ground truth's queries are the start points (in any order), as in
        generated clips: its last frame is then where a perfect tracker puts them."""
        if self.dense_gt is None or "queries" not in self.dense_gt:
            return False
        q, s = (np.asarray(a, np.float64) for a in (self.dense_gt["queries"][:, 1:], self.start_points))
        return q.shape == s.shape and np.array_equal(q[np.lexsort(q.T)], s[np.lexsort(s.T)])


def mask_centres(png: str | os.PathLike) -> np.ndarray:
    """Blob centres of a segmentation mask -> (N, 2) float64 x, y pixels (N may be 0).

    Each external contour of the pixels at or above half full scale (128 for 8-bit, 32768
    for 16-bit; colour masks are converted to gray first) gives its bounding box's centre
    x + w // 2, y + h // 2, in the order OpenCV finds them.
    """
    png = Path(png)
    if not png.is_file():
        raise InputError(f"missing segmentation mask: {png}")
    img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot decode segmentation mask: {png}")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
    full = np.iinfo(img.dtype).max if np.issubdtype(img.dtype, np.integer) else 1.0
    binary = (img >= full / 2).astype(np.uint8)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    centres = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        centres.append((x + w // 2, y + h // 2))
    return np.asarray(centres, dtype=np.float64).reshape(-1, 2)


def _frame_key(path: Path, key: str) -> int:
    m = re.fullmatch(r"\s*(?:frame[_-]?)?0*(\d+)(?:\.\w+)?\s*", key, flags=re.IGNORECASE)
    if not m or len(m.group(1)) > 9:
        raise InputError(f"{path}: frame key {key!r} is not a frame number")
    return int(m.group(1))


def read_labels_json(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a VL-SurgPT-style labels.json -> (frames (F,) int64, tracks (F, K, 2) float64,
    visible (F, K) bool).

    Keys are frame numbers ("12", "000012", "frame_12" or "12.png" all mean frame 12);
    rows are sorted by frame number. A null entry is an occluded point: NaN in `tracks`,
    False in `visible`. Every frame must list the same number K of points.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"missing labels file: {path}")
    try:
        obj = json.loads(path.read_bytes().decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise InputError(f"{path}: labels file is not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: line {exc.lineno}: invalid JSON ({exc.msg})") from None
    except (ValueError, RecursionError) as exc:
        raise InputError(f"{path}: invalid JSON ({exc.__class__.__name__})") from None
    if not isinstance(obj, dict):
        raise InputError(f"{path}: expected an object {{\"<frame>\": [[x, y] or null, ...]}}, "
                         f"found a JSON {type(obj).__name__}")
    if not obj:
        raise InputError(f"{path}: no labelled frames")
    rows: dict[int, list] = {}
    for key, points in obj.items():
        frame = _frame_key(path, key)
        if frame in rows:
            raise InputError(f"{path}: frame {frame} is labelled twice")
        if not isinstance(points, list):
            raise InputError(f"{path}: frame {key!r}: expected a list of [x, y] or null")
        rows[frame] = points
    counts = {len(p) for p in rows.values()}
    if len(counts) != 1:
        raise InputError(f"{path}: frames list different numbers of points ({sorted(counts)}); "
                         "every frame must list the same points, null where occluded")
    frames = np.asarray(sorted(rows), dtype=np.int64)
    k_count = counts.pop()
    tracks = np.full((len(frames), k_count, 2), np.nan, dtype=np.float64)
    for i, frame in enumerate(frames):
        for k, p in enumerate(rows[int(frame)]):
            if p is None:
                continue
            if (not isinstance(p, list) or len(p) != 2
                    or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in p)):
                raise InputError(f"{path}: frame {frame}, point {k}: expected [x, y] or null, "
                                 f"found {json.dumps(p)[:40]}")
            try:
                xy = (float(p[0]), float(p[1]))
            except OverflowError:
                xy = (math.inf, math.inf)
            if not all(math.isfinite(v) for v in xy):
                raise InputError(f"{path}: frame {frame}, point {k}: coordinates must be finite")
            tracks[i, k] = xy
    visible = ~np.isnan(tracks[..., 0])
    return frames, tracks, visible


def read_dense_gt(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a groundtruth.npz -> {"queries": (N, 3) float32 (t, x, y), "tracks": (T, N, 2)
    float32 pixels, "visible": (T, N) bool} (and any further arrays it holds)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"missing ground truth file: {path}")
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise InputError(f"ground truth is not an .npz archive: {path}")
        with z:
            gt = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error) as exc:
        raise InputError(f"cannot read ground truth {path}: {exc.__class__.__name__}") from None
    for key in ("queries", "tracks", "visible"):
        if key not in gt:
            raise InputError(f"{path}: ground truth lacks the array '{key}'")
    q, tr, vis = gt["queries"], gt["tracks"], gt["visible"]
    if q.ndim != 2 or q.shape[1] != 3:
        raise InputError(f"{path}: 'queries' must be (N, 3), found {q.shape}")
    n = q.shape[0]
    if tr.ndim != 3 or tr.shape[1:] != (n, 2):
        raise InputError(f"{path}: 'tracks' must be (T, {n}, 2), found {tr.shape}")
    if vis.shape != tr.shape[:2]:
        raise InputError(f"{path}: 'visible' must be {tr.shape[:2]}, found {vis.shape}")
    gt["visible"] = vis.astype(bool)
    return gt


def _natural_key(p: Path) -> tuple:
    return tuple(int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.as_posix()))


def _is_seq_dir(p: Path) -> bool:
    return p.is_dir() and p.name.startswith("seq") and p.parent.name.startswith("left")


def _find_seq_dirs(root: Path) -> list[Path]:
    """Left sequence folders under root (root itself if it is one), naturally sorted."""
    if _is_seq_dir(root) or (root.is_dir() and root.name.startswith("seq") and (root / "frames").is_dir()):
        return [root]
    found = []
    seen: set[str] = set()
    for dirpath, dirnames, _ in os.walk(root, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen:  # a symlink cycle
            dirnames[:] = []
            continue
        seen.add(real)
        d = Path(dirpath)
        if d.name.startswith("left"):
            found.extend(d / n for n in dirnames if n.startswith("seq"))
            dirnames[:] = []  # seq folders hold no further sequences
        else:
            dirnames[:] = [n for n in dirnames if not n.startswith(("right", "."))]
    return sorted(found, key=_natural_key)


def _right_seq_dir(seq: Path) -> Path:
    return seq.parent.parent / seq.parent.name.replace("left", "right", 1) / seq.name


def _single_mp4(seq: Path) -> Path | None:
    vids = sorted((seq / "frames").glob("*.mp4")) if (seq / "frames").is_dir() else []
    if len(vids) > 1:
        raise InputError(f"{seq / 'frames'}: expected one .mp4, found {len(vids)}")
    return vids[0] if vids else None


def _read_calib(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        calib = json.loads(path.read_bytes().decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise InputError(f"cannot parse calibration file (invalid JSON): {path}") from None
    if not isinstance(calib, dict):
        raise InputError(f"{path}: calibration must be a JSON object")
    return calib


def _first(seq: Path, pattern: str) -> Path | None:
    hits = sorted(seq.glob(pattern))
    return hits[0] if hits else None


def read_stir_clip(seq_dir: str | os.PathLike, base: str | os.PathLike | None = None) -> StirClip:
    """Read one left sequence folder -> `StirClip`. `base` is the dataset root that
    `name` is relative to (default: three levels up, the folder holding `<id>/`)."""
    seq = Path(seq_dir)
    if not seq.is_dir():
        raise InputError(f"no such STIR sequence folder: {seq}")
    video = _single_mp4(seq)
    if video is None:
        raise InputError(f"STIR sequence has no video: no .mp4 in {seq / 'frames'}")
    start = mask_centres(seq / START_MASK)
    if len(start) == 0:
        raise InputError(f"start mask has no blobs (no points to track): {seq / START_MASK}")
    end = mask_centres(seq / END_MASK)
    calib = _read_calib(seq.parent.parent / "calib.json")
    right_seq = _right_seq_dir(seq)
    right_video = _single_mp4(right_seq) if right_seq.is_dir() else None
    labels = label_frames = None
    if (seq / LABELS).exists():
        label_frames, tracks, visible = read_labels_json(seq / LABELS)
        labels = (tracks, visible)
    dense_gt = read_dense_gt(seq / DENSE_GT) if (seq / DENSE_GT).exists() else None
    base_dir = Path(base) if base is not None else seq.parent.parent.parent
    try:
        name = Path(os.path.relpath(seq, base_dir)).as_posix()
    except ValueError:  # different drives
        name = seq.as_posix()
    return StirClip(seq_dir=seq, video=video, start_points=start, end_points=end, calib=calib,
                    right_video=right_video, labels=labels, dense_gt=dense_gt, name=name,
                    label_frames=label_frames, start_ir=_first(seq, "*_icgstart.png"),
                    end_ir=_first(seq, "*_icgend.png"),
                    right_seq_dir=right_seq if right_seq.is_dir() else None)


def find_stir_clips(root: str | os.PathLike, strict: bool = True) -> list[StirClip]:
    """All STIR clips under `root` -> list of `StirClip`, sorted by path (numbers in
    natural order: seq2 before seq10).

    Clips are the `seq*` folders inside `left*` folders anywhere under root; root may
    also be a single `<id>` folder or a single sequence folder. Names are relative to
    root, or, when root is an `<id>` or sequence folder, to the folder holding `<id>`, so
    they always read `<id>/left/seqNN`. With `strict`, any broken clip raises
    `InputError`; otherwise broken clips are skipped with a warning. `InputError` if no
    clip is found.
    """
    root = Path(root)
    if not root.exists():
        raise InputError(f"no such dataset folder: {root}")
    if not root.is_dir():
        raise InputError(f"STIR dataset must be a folder: {root}")
    seqs = _find_seq_dirs(root)
    if not seqs:
        raise InputError(f"no STIR sequences (*/left*/seq* folders) under: {root}")
    if seqs == [root]:
        base = root.parent.parent.parent if root.parent.name.startswith("left") else root.parent
    elif root.name.startswith("left") and all(s.parent == root for s in seqs):
        base = root.parent.parent  # root is a left folder
    elif all(s.parent.parent == root for s in seqs):
        base = root.parent  # root is an <id> folder
    else:
        base = root
    clips = []
    for seq in seqs:
        try:
            clips.append(read_stir_clip(seq, base))
        except InputError as exc:
            if strict:
                raise
            warnings.warn(f"skipping STIR clip {seq}: {exc}")
    if not clips:
        raise InputError(f"no readable STIR sequences under: {root}")
    return clips


def write_positions_json(path: str | os.PathLike, positions: Mapping[str, np.ndarray]) -> None:
    """Write a STIRMetrics-compatible positions file, atomically:
    ``{"<left seq path>": [[x, y], ...], ...}`` from {seq path: (N, 2) x, y pixels}."""
    out = {}
    for key, pts in positions.items():
        arr = np.asarray(pts, dtype=np.float64)
        if arr.size == 0:
            arr = arr.reshape(0, 2)
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ValueError(f"positions for {key!r} must be (N, 2), got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"positions for {key!r} hold NaN or inf")
        out[str(key)] = arr.tolist()
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(out), encoding="utf-8")
