"""Synthetic surgical benchmark with exact ground truth.

Each clip is endoscopic-looking tissue (bundled scikit-image pictures recoloured to tissue
tones, procedural branching vessels, multi-scale noise) under smooth camera motion
(homography) and breathing / pulsation deformation, with view-dependent specular
highlights, drifting smoke, vignetting, flicker, moving instruments that occlude and cast
soft shadows, sensor noise and (on disk) H.264 compression. Frames are rendered by sampling
the tissue at the analytic image->tissue map u = M_t(p); a query's trajectory is the exact
solution p_t of M_t(p_t) = M_0(q) (Newton steps, residual < 0.01 px). See
`s3tracker.data.synthetic_scene` for the model.

Seeds: clip i of `make_dataset` uses seed `seed + i`. The ranges are fixed in
`s3tracker.data.seeds`: training < 900, validation 900-999, evaluation >= 1000, so the
three never overlap; `make_dataset` warns when the seeds it writes cross a boundary.

On disk (`make_dataset`), each clip is a STIR-layout folder `synth_<seed:05d>/`:
`calib.json`, `left|right/seq00/frames/0ms-<end>ms-visible.mp4` (25 fps),
`left|right/seq00/segmentation/icgstartseg.png|icgendseg.png` (one white disc per point,
centred exactly on the integer start point / the rounded end point of the points visible
at the last frame), `left|right/seq00/<id>_icgstart.png|_icgend.png` ("infrared" frames)
and `left/seq00/groundtruth.npz` (`queries` (N, 3) float32 (t, x, y), `tracks` (T, N, 2)
float32 px, `visible` (T, N) bool, `end_points` (M, 2) int32 = the end blob centres).

With `stereo` (`make-data --stereo`, `s3tracker.data.synthetic_stereo`), the tissue has a
real depth and the right view is its geometric second view: `calib.json` is in STIR's
format (`leftcameramat`, `rightcameramat`, distortion, `rotation`, `translation` in metres;
see `s3tracker.data.stereo`), the right masks hold the right-view blobs of the points
visible there, and groundtruth.npz adds `points_3d` (T, N, 3) float32 mm in the left camera
frame, `tracks_right` (T, N, 2) float32 px, `visible_right` (T, N) bool, `start_points_3d`
(N, 3) and `end_points_3d` (M, 3) float32 mm (exact, of the left blob centres).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from s3tracker.data import seeds
from s3tracker.data.synthetic_scene import FPS, NUISANCES, Instrument, Scene
from s3tracker.data.video import VideoWriter, read_frames
from s3tracker.errors import InputError

__all__ = ["FPS", "NUISANCES", "SyntheticClip", "render_clip", "instrument_points", "make_dataset", "blob_radius", "clip_id", "disk_crf"]


def clip_id(seed: int) -> str:
    """Folder name of the clip with this seed, e.g. `synth_01000`."""
    return f"synth_{seed:05d}"


def blob_radius(width: int) -> int:
    """Radius (px) of the tattoo blobs in the segmentation images: 3 px at 1280 wide."""
    return max(1, int(round(3 * width / 1280)))


@dataclass
class SyntheticClip:
    """One rendered clip held in memory.

    frames, right_frames: (T, H, W, 3) uint8 RGB (left / right view, not compressed).
    queries: (N, 3) float32 (t, x, y), all at t = 0, integer pixel positions.
    tracks: (T, N, 2) float32 exact positions, px. visible: (T, N) bool (in the frame and
    not under an instrument, tested at the rounded position floor(p + 0.5)).
    instrument_mask: (T, H, W) bool left-view occluder mask (instrument alpha > 0.5).
    inversion_residual: max |p_t - M_t^-1(M_0(q))| over all points and frames, px.
    """

    seed: int
    frames: np.ndarray
    right_frames: np.ndarray
    queries: np.ndarray
    tracks: np.ndarray
    visible: np.ndarray
    instrument_mask: np.ndarray
    inversion_residual: float
    calib: dict
    scene: Scene = field(repr=False)
    fps: float = FPS

    def tissue_map(self, t: int, xy: np.ndarray) -> np.ndarray:
        """u = M_t(p): image points (N, 2) px at frame t -> tissue points (N, 2) float64 px."""
        return self.scene.tissue_map(t, xy)

    def tissue_jacobian(self, t: int, xy: np.ndarray) -> np.ndarray:
        """dM_t/dp at image points (N, 2) -> (N, 2, 2) float64."""
        return self.scene.tissue_jacobian(t, xy)


def _nuisance_set(nuisances: bool | Collection[str]) -> tuple[str, ...]:
    if nuisances is True:
        return NUISANCES
    if nuisances is False:
        return ()
    return tuple(nuisances)


def _sample_queries(scene: Scene, n: int) -> np.ndarray:
    """n well-separated integer points on tissue at frame 0, away from the border and from
    the instruments (rendered or not) -> (n, 2) float64 (x, y)."""
    W, H = scene.W, scene.H
    rng = np.random.default_rng(scene.query_seq)
    r = blob_radius(W)
    mx, my = max(r + 3, round(0.06 * W)), max(r + 3, round(0.06 * H))
    k = 2 * (r + 3) + 1
    forbid = cv2.dilate((scene.instrument_alpha(0, always=True) > 0).astype(np.uint8), np.ones((k, k), np.uint8))
    area = (W - 2 * mx) * (H - 2 * my)
    dmin, floor = 0.8 * np.sqrt(area / max(n, 1)), np.sqrt(2) * (2 * r + 3)
    while True:
        pts = np.empty((0, 2))
        cand = np.stack([rng.integers(mx, W - mx, 40 * n), rng.integers(my, H - my, 40 * n)], axis=1)
        for c in cand[forbid[cand[:, 1], cand[:, 0]] == 0]:
            if not len(pts) or np.min(np.hypot(*(pts - c).T)) >= dmin:
                pts = np.vstack([pts, c])
                if len(pts) == n:
                    return pts
        dmin *= 0.85
        if dmin < floor:
            raise InputError(f"cannot place {n} separated query points in a {W}x{H} frame; use fewer points")


def _ground_truth(scene: Scene, points: int):
    """Queries (N, 2), exact tracks (T, N, 2) float64 and the max inversion residual (px)."""
    q = _sample_queries(scene, points)
    tracks, res = scene.track(q)
    if res > 0.01:
        raise RuntimeError(f"map inversion did not converge (residual {res:.3g} px)")
    return q, tracks, res


def _rounded_inside(scene: Scene, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (..., 2) px -> (their rounded pixels floor(p + 0.5) (..., 2), inside the frame (...))."""
    r = np.floor(xy + 0.5)
    return r, (r[..., 0] >= 0) & (r[..., 0] <= scene.W - 1) & (r[..., 1] >= 0) & (r[..., 1] <= scene.H - 1)


def _visibility(scene: Scene, tracks: np.ndarray) -> np.ndarray:
    _, inside = _rounded_inside(scene, tracks)
    occ = np.stack([scene.occluded(t, tracks[t]) for t in range(scene.T)])
    return inside & ~occ


def _calib(scene: Scene) -> dict:
    f, cx, cy = scene.focal, (scene.W - 1) / 2, (scene.H - 1) / 2
    k = [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]
    return {"K_left": k, "K_right": k, "baseline_mm": scene.baseline_mm, "width": scene.W, "height": scene.H,
            "fps": FPS, "rectified": True, "depth_mm": scene.depth_mm, "synthetic": True, "seed": scene.seed}


def _scene(seed: int, frames: int, width: int, height: int, nuisances: Collection[str] = NUISANCES,
           stereo: bool = False) -> Scene:
    if not stereo:
        return Scene(seed, frames, width, height, nuisances)
    from s3tracker.data.synthetic_stereo import StereoScene

    return StereoScene(seed, frames, width, height, nuisances)


def _stereo_calib(scene) -> dict:
    """STIR's calib.json for a `StereoScene` (translation in metres), plus the clip's facts."""
    from s3tracker.data.stereo import StereoCalibration

    k = np.array([[scene.focal, 0.0, scene.cx], [0.0, scene.focal, scene.cy], [0.0, 0.0, 1.0]])
    cal = StereoCalibration(k, k, np.zeros(5), np.zeros(5), np.eye(3), np.array([-scene.baseline_mm, 0.0, 0.0]),
                            scene.W, scene.H)
    return dict(cal.to_stir_json(), fps=FPS, synthetic=True, seed=scene.seed, baseline_mm=scene.baseline_mm)


def _stereo_truth(scene, tracks: np.ndarray, end: np.ndarray, start: np.ndarray) -> dict:
    """Exact stereo ground truth of a `StereoScene` for tracks (T, N, 2) and the blob centres."""
    T = len(tracks)
    pts = np.stack([scene.points_3d(t, tracks[t]) for t in range(T)])
    right = np.stack([scene.right_of(t, tracks[t]) for t in range(T)])
    _, inside = _rounded_inside(scene, right)
    occ = np.stack([scene.occluded_right(t, right[t]) for t in range(T)])
    return {"points_3d": pts.astype(np.float32), "tracks_right": right.astype(np.float32),
            "visible_right": inside & ~occ,
            "start_points_3d": scene.points_3d(0, start).astype(np.float32).reshape(-1, 3),
            "end_points_3d": scene.points_3d(T - 1, end).astype(np.float32).reshape(-1, 3)}


def disk_crf(seed: int) -> int:
    """The H.264 quality (CRF 23-28) `make_dataset` writes clip `seed` at: validation that
    renders in memory passes it to `render_clip` to see the frames the evaluation sees."""
    return int(np.random.default_rng([seed, 7]).integers(23, 29))


def render_clip(seed: int, frames: int, width: int, height: int, points: int = 48,
                nuisances: bool | Collection[str] = True, crf: int | None = None,
                stereo: bool = False) -> SyntheticClip:
    """Render a clip in memory. `nuisances`: True (all), False (none: plain albedo under the
    exact motion), or the names to switch on, from `NUISANCES` ("lighting", "specular",
    "smoke", "vignetting", "flicker", "instruments", "shadows", "noise"). `crf`: if given
    (and the size is even), both views go through H.264 at that quality, as on disk.
    Geometry, texture and queries depend on the seed only. `stereo`: the scene with depth
    (`StereoScene`; `clip.scene.points_3d`, `right_of`, `occluded_right` give its truth)."""
    scene = _scene(seed, frames, width, height, _nuisance_set(nuisances), stereo)
    q, tracks, res = _ground_truth(scene, points)
    left = np.empty((frames, height, width, 3), np.uint8)
    right = np.empty_like(left)
    masks = np.empty((frames, height, width), bool)
    for t in range(frames):
        left[t], right[t], alpha = scene.render(t)
        masks[t] = alpha > 0.5
    if crf is not None:
        left, right = _h264(left, crf), _h264(right, crf)
    queries = np.concatenate([np.zeros((len(q), 1)), q], axis=1).astype(np.float32)
    return SyntheticClip(seed, left, right, queries, tracks.astype(np.float32), _visibility(scene, tracks),
                         masks, res, _stereo_calib(scene) if stereo else _calib(scene), scene)


INSTRUMENT_OFFSETS = tuple((s, b) for s in (0.3, 0.5, 0.8) for b in (-0.5, 0.0, 0.5))
"""Points on an instrument, (s, b) x its shaft radius: s behind the tip along the shaft, b
across it: around the dark ring at s = 0.5, where the shaft has something to match."""


def instrument_points(clip: SyntheticClip, margin: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on the clip's instruments, with exact truth: for each instrument, the
    `INSTRUMENT_OFFSETS` points that lie on it and at least `margin` x width inside the frame
    at frame 0 -> (queries (M, 3) float32 (0, x, y); tracks (T, M, 2) float32 px: a point rides
    its shaft, e + (length_t - s r) d_t + b r n_t, n the shaft's normal; visible (T, M) bool:
    inside the frame and covered by no instrument drawn over its own). (0, 3), (T, 0, 2) and
    (T, 0) when the clip has no instrument there (or instruments are switched off)."""
    scene, T = clip.scene, len(clip.frames)
    poses = [scene.instrument_poses(t) for t in range(T)]
    tracks, visible = [], []
    m = margin * scene.W
    for k in range(len(poses[0])):
        for s, b in INSTRUMENT_OFFSETS:
            xy = np.empty((T, 2))
            for t in range(T):
                p = poses[t][k]
                along, across = p.length - s * p.radius, b * p.radius
                xy[t] = (p.ex + along * p.dx - across * p.dy, p.ey + along * p.dy + across * p.dx)
            if not (m <= xy[0, 0] <= scene.W - 1 - m and m <= xy[0, 1] <= scene.H - 1 - m):
                continue
            r, inside = _rounded_inside(scene, xy)
            r = r.astype(np.float32)
            covered = np.array([any(Instrument.alpha(q, r[t, 0], r[t, 1]) > 0.5 for q in poses[t][k + 1:])
                                for t in range(T)], bool)
            tracks.append(xy)
            visible.append(inside & ~covered)
    if not tracks:
        return np.zeros((0, 3), np.float32), np.zeros((T, 0, 2), np.float32), np.zeros((T, 0), bool)
    tracks_a = np.stack(tracks, 1).astype(np.float32)
    queries = np.concatenate([np.zeros((tracks_a.shape[1], 1)), tracks_a[0]], 1).astype(np.float32)
    return queries, tracks_a, np.stack(visible, 1)


def _h264(frames: np.ndarray, crf: int) -> np.ndarray:
    """Round-trip (T, H, W, 3) uint8 frames through H.264 at `crf`."""
    if frames.shape[1] % 2 or frames.shape[2] % 2:
        raise InputError(f"H.264 needs an even frame size, got {frames.shape[2]}x{frames.shape[1]}")
    with tempfile.TemporaryDirectory() as d:
        with VideoWriter(Path(d) / "clip.mp4", FPS, frames.shape[2], frames.shape[1], crf) as w:
            for f in frames:
                w.write(f)
        return read_frames(Path(d) / "clip.mp4")


def _separated(points: np.ndarray, width: int, height: int, r: int) -> np.ndarray:
    """Indices of integer points whose blobs lie inside the frame and touch no kept blob."""
    keep: list[int] = []
    for i, (x, y) in enumerate(points):
        if not (r + 1 <= x <= width - 2 - r and r + 1 <= y <= height - 2 - r):
            continue
        if all(max(abs(x - points[j, 0]), abs(y - points[j, 1])) >= 2 * r + 3 for j in keep):
            keep.append(i)
    return np.asarray(keep, int)


def _blobs(points: np.ndarray, width: int, height: int, r: int) -> np.ndarray:
    img = np.zeros((height, width), np.uint8)
    for x, y in points:
        cv2.circle(img, (int(x), int(y)), r, 255, -1, cv2.LINE_8)
    return img


def _infrared(frame: np.ndarray, seg: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) // 2
    glow = cv2.GaussianBlur(seg, (0, 0), 1.5)
    return np.maximum(gray, np.maximum(seg, glow))


def _write_view(seq: Path, cid: str, start: np.ndarray, end: np.ndarray, first: np.ndarray, last: np.ndarray,
                r: int) -> None:
    H, W = first.shape[:2]
    (seq / "segmentation").mkdir(parents=True, exist_ok=True)
    for name, pts, frame in (("start", start, first), ("end", end, last)):
        seg = _blobs(pts, W, H, r)
        cv2.imwrite(str(seq / "segmentation" / f"icg{name}seg.png"), seg)
        cv2.imwrite(str(seq / f"{cid}_icg{name}.png"), _infrared(frame, seg))


def _write_clip(out: Path, seed: int, frames: int, width: int, height: int, points: int, crf: int, bar,
                stereo: bool = False) -> Path:
    cid = clip_id(seed)
    final, tmp = out / cid, out / f".tmp_{cid}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        scene = _scene(seed, frames, width, height, stereo=stereo)
        q, tracks, _ = _ground_truth(scene, points)
        name = f"0ms-{round(1000 * (frames - 1) / FPS)}ms-visible.mp4"
        seqs = {v: tmp / v / "seq00" for v in ("left", "right")}
        for s in seqs.values():
            (s / "frames").mkdir(parents=True)
        ends = {}
        with VideoWriter(seqs["left"] / "frames" / name, FPS, width, height, crf) as wl, \
                VideoWriter(seqs["right"] / "frames" / name, FPS, width, height, crf) as wr:
            for t in range(frames):
                left, right, _ = scene.render(t)
                wl.write(left)
                wr.write(right)
                if t == 0:
                    ends["first"] = (left, right)
                if t == frames - 1:
                    ends["last"] = (left, right)
                if bar is not None:
                    bar.update(1)
        visible = _visibility(scene, tracks)
        r = blob_radius(width)
        start = q.astype(np.int64)
        end_all = np.floor(tracks[-1][visible[-1]] + 0.5).astype(np.int64)
        end = end_all[_separated(end_all, width, height, r)]
        _write_view(seqs["left"], cid, start, end, ends["first"][0], ends["last"][0], r)
        extra = {}
        if stereo:
            extra = _stereo_truth(scene, tracks, end, start)
            seen_s = ~scene.occluded_right(0, scene.right_of(0, start))
            seen_e = ~scene.occluded_right(frames - 1, scene.right_of(frames - 1, end)) if len(end) else np.zeros(0, bool)
            rs = np.floor(scene.right_of(0, start[seen_s]) + 0.5).astype(np.int64)
            re = (np.floor(scene.right_of(frames - 1, end[seen_e]) + 0.5).astype(np.int64) if seen_e.any()
                  else np.zeros((0, 2), np.int64))
        else:
            rs = np.floor(scene.left_to_right(0, start) + 0.5).astype(np.int64)
            re = np.floor(scene.left_to_right(frames - 1, end) + 0.5).astype(np.int64) if len(end) else end
        _write_view(seqs["right"], cid, rs[_separated(rs, width, height, r)], re[_separated(re, width, height, r)],
                    ends["first"][1], ends["last"][1], r)
        queries = np.concatenate([np.zeros((len(q), 1)), q], axis=1).astype(np.float32)
        np.savez(seqs["left"] / "groundtruth.npz", queries=queries, tracks=tracks.astype(np.float32),
                 visible=visible, end_points=end.astype(np.int32), **extra)
        calib = _stereo_calib(scene) if stereo else _calib(scene)
        (tmp / "calib.json").write_text(json.dumps(dict(calib, crf=crf), indent=1))
        if final.exists():
            old = out / f".old_{cid}_{os.getpid()}"
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final / "left" / "seq00"


def make_dataset(out: str | Path, clips: int, frames: int, width: int, height: int, seed: int,
                 points: int = 48, progress: bool = True, stereo: bool = False) -> list[Path]:
    """Write `clips` synthetic STIR-layout clips under `out` (clip i uses seed `seed + i`;
    the ranges of `s3tracker.data.seeds`: training < 900, validation 900-999, evaluation
    >= 1000, and a warning when the clips cross from one into another) and return their left
    sequence folders `out/synth_<seed:05d>/left/seq00`. Each clip is built in a hidden
    temporary folder and renamed into place when complete. Sizes in pixels; 25 fps.
    `stereo`: tissue with depth, a geometric right view, STIR's calib.json and 3-D truth."""
    if clips < 1 or frames < 2:
        raise InputError(f"need at least 1 clip of at least 2 frames, got {clips} clips of {frames} frames")
    if width < 64 or height < 64 or width % 2 or height % 2:
        raise InputError(f"frame size must be even and at least 64x64, got {width}x{height}")
    if points < 1:
        raise InputError(f"need at least 1 query point, got {points}")
    if seed < 0:
        raise InputError(f"seeds are non-negative, got {seed}")
    if (crossed := seeds.crossing(seed, clips)) is not None:
        warnings.warn(crossed, stacklevel=2)
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {out}: {exc.strerror}") from None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=clips * frames, unit="frame", desc="make-data")
    try:
        paths = []
        for i in range(clips):
            paths.append(_write_clip(out, seed + i, frames, width, height, points, disk_crf(seed + i), bar, stereo))
        return paths
    finally:
        if bar is not None:
            bar.close()
