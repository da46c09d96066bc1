"""Diagnose an s3net checkpoint: what its affinity does on validation clips with exact ground truth.

    .venv/bin/python benchmarks/diagnose.py                                  # shipped s3_small
    .venv/bin/python benchmarks/diagnose.py --checkpoint runs/x/model.safetensors --out docs/diagnosis_tables.md

Clips are rendered in memory from the validation seeds 900.. (never the evaluation seeds
>= 1000) at 640x512, frames resized to the model's working size as the tracker does. All
positions are in feature-grid units ("nodes": one node = `stride` working-size pixels, 16 px
at 640 wide for the `small` config). Sections (printed as Markdown tables):

1. Direct matches frame 0 -> t (one pair, no chaining): argmax node of each query node's row
   against the node nearest the ground truth at t, beside zero motion; identity share.
2. Sharpness of the affinity (all rows): peak probability, entropy, mass near the argmax.
3. The sine positional encoding: the same matches without it; its size against the CNN
   features; the share of the logits that is a function of position only.
4. The read-out on consecutive frames (gap 1, rows taken at the ground-truth position):
   argmax vs windowed / global soft-argmax at several logit scales, per-frame error, the
   predicted vs true displacement, and the end-point error when chained over the clip.
5. The training objective: direct matches when the second frame is a translated crop
   (content displaced by whole nodes, as between the two views of a training cycle), and
   the cycle on training-style views of the validation clips (forward pair: one view for
   both frames; backward pair: another view).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from s3tracker.data.seeds import VALIDATION
from s3tracker.data.synthetic import render_clip
from s3tracker.errors import InputError
from s3tracker.model.checkpoint import load_model
from s3tracker.model.matching import affinity_logits, corner_nodes, node_grid
from s3tracker.model.network import S3Net
from s3tracker.model.position import sine_position
from s3tracker.train.views import apply_view, random_views, warp_labels

VAL_SEED = VALIDATION.start              # validation seeds only (900-999); evaluation seeds are never used
MAX_VAL_SEED = VALIDATION.stop - 1


def default_checkpoint() -> Path:
    """The packaged tracker checkpoint, src/s3tracker/weights/s3_small.safetensors."""
    import s3tracker

    return Path(s3tracker.__file__).resolve().parent / "weights" / "s3_small.safetensors"


# ---------------------------------------------------------------- geometry helpers

def grid_coords(xy: np.ndarray, width: int, height: int, gw: int, gh: int) -> np.ndarray:
    """xy (..., 2) x/y pixels of a width x height frame -> (..., 2) float feature-grid (x, y)
    coordinates, node centres at integers (the tracker's convention)."""
    xy = np.asarray(xy, np.float64)
    return np.stack([(xy[..., 0] + 0.5) * gw / width - 0.5, (xy[..., 1] + 0.5) * gh / height - 0.5], axis=-1)


def nearest_node(gxy: np.ndarray, gw: int, gh: int) -> np.ndarray:
    """gxy (..., 2) grid coordinates -> (...,) int64 row-major index of the nearest node (clipped to the grid)."""
    col = np.clip(np.floor(gxy[..., 0] + 0.5), 0, gw - 1).astype(np.int64)
    row = np.clip(np.floor(gxy[..., 1] + 0.5), 0, gh - 1).astype(np.int64)
    return row * gw + col


def node_xy(idx: np.ndarray, gw: int) -> np.ndarray:
    """idx (...,) node indices -> (..., 2) float (x, y) grid coordinates."""
    idx = np.asarray(idx)
    return np.stack([idx % gw, idx // gw], axis=-1).astype(np.float64)


def in_grid(gxy: np.ndarray, gw: int, gh: int) -> np.ndarray:
    """gxy (..., 2) -> (...,) bool: inside the area covered by the grid's nodes (cells of half-width 0.5)."""
    return (gxy[..., 0] >= -0.5) & (gxy[..., 0] < gw - 0.5) & (gxy[..., 1] >= -0.5) & (gxy[..., 1] < gh - 0.5)


def cheb(a: np.ndarray, b: np.ndarray, gw: int) -> np.ndarray:
    """Chebyshev distance (nodes) between node indices a and b (same shapes) -> (...,) int."""
    return np.abs(node_xy(a, gw) - node_xy(b, gw)).max(axis=-1)


# ---------------------------------------------------------------- clips

@dataclass
class Clip:
    """One validation clip prepared for the model.

    images: (T, 3, H, W) float [0, 1] at the model's working size; feats: (T, d, h, w) encoder
    output without positions; tracks: (T, N, 2) ground truth in grid units; visible: (T, N)
    bool; bank: (T, 1.25 H, 1.25 W, 3) uint8 frames as the trainer's frame bank holds them;
    tracks_px: (T, N, 2) px of the rendered width x height clip.
    """

    seed: int
    images: torch.Tensor
    feats: torch.Tensor
    tracks: np.ndarray
    visible: np.ndarray
    bank: np.ndarray
    tracks_px: np.ndarray
    width: int
    height: int


@torch.inference_mode()
def prepare_clip(model: S3Net, seed: int, frames: int, width: int, height: int, points: int) -> Clip:
    """Render validation clip `seed` (900-999 only), resize to the working size and encode every frame."""
    if not VAL_SEED <= seed <= MAX_VAL_SEED:
        raise ValueError(f"diagnosis uses validation seeds {VAL_SEED}-{MAX_VAL_SEED} only, got {seed}")
    clip = render_clip(seed, frames, width, height, points=points)
    h, w = model.config.image_size
    small = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in clip.frames])
    bank = np.stack([cv2.resize(f, (int(w * 1.25), int(h * 1.25)), interpolation=cv2.INTER_AREA)
                     for f in clip.frames])
    images = torch.from_numpy(small).permute(0, 3, 1, 2).float() / 255.0
    feats = torch.cat([model.encoder(chunk) for chunk in images.split(8)])
    gh, gw = feats.shape[-2:]
    return Clip(seed, images, feats, grid_coords(clip.tracks, width, height, gw, gh), clip.visible.copy(),
                bank, clip.tracks.copy(), width, height)


def positions(model: S3Net, h: int, w: int) -> torch.Tensor:
    """(1, d, h, w) the sine encoding the model adds to its encoder output."""
    return sine_position(model.config.dim, h, w)


# ---------------------------------------------------------------- affinity helpers

def rows_logits(g0: torch.Tensor, g1: torch.Tensor, rows: np.ndarray | None = None, scale: float = 1.0) -> torch.Tensor:
    """g0, g1 (d, h, w) pair outputs -> logits (n, h*w) = scale * g0[rows] g1^T / sqrt(d) (all rows if None)."""
    f0 = g0.flatten(1).T                                                   # (hw, d)
    if rows is not None:
        f0 = f0[torch.as_tensor(rows, dtype=torch.long)]
    return affinity_logits(f0[None], g1[None])[0] * scale


def row_stats(logits: torch.Tensor, h: int, w: int) -> dict[str, np.ndarray]:
    """logits (n, h*w) -> per row (n,): peak probability, entropy (nats), probability mass within
    1 node (Chebyshev) of the argmax, top-1 minus top-2 logit."""
    p = logits.float().softmax(dim=-1)
    logp = logits.float().log_softmax(dim=-1)
    grid = node_grid(h, w)
    best = grid[p.argmax(dim=-1)]
    near = ((grid[None] - best[:, None]).abs() <= 1).all(dim=-1)
    top2 = logits.topk(2, dim=-1).values
    return {"peak": p.max(dim=-1).values.numpy(), "entropy": -(p * logp).sum(-1).numpy(),
            "mass1": (p * near).sum(-1).numpy(), "margin": (top2[:, 0] - top2[:, 1]).numpy()}


def local_soft_argmax(logits: torch.Tensor, h: int, w: int, radius: int, scale: float = 1.0) -> torch.Tensor:
    """logits (n, h*w) -> (n, 2) expected (x, y) under softmax(scale * logits) restricted to the
    (2 radius + 1)^2 window around each row's argmax (clipped at the grid's border): the same
    as `windowed_soft_argmax`, computed on the window's (2 radius + 1)^2 logits only."""
    best = logits.argmax(dim=-1)
    bx, by = best % w, best // w
    r = torch.arange(-radius, radius + 1)
    oy, ox = torch.meshgrid(r, r, indexing="ij")
    nx, ny = bx[:, None] + ox.flatten()[None], by[:, None] + oy.flatten()[None]     # (n, (2r+1)^2)
    inside = (nx >= 0) & (nx < w) & (ny >= 0) & (ny < h)
    idx = (ny.clamp(0, h - 1) * w + nx.clamp(0, w - 1))
    p = (logits.gather(1, idx) * scale).masked_fill(~inside, float("-inf")).softmax(dim=-1)
    return torch.stack([(p * nx).sum(-1), (p * ny).sum(-1)], dim=-1).float()


def readout(logits: torch.Tensor, h: int, w: int, mode: str, radius: int | None = None, scale: float = 1.0
            ) -> torch.Tensor:
    """logits (n, h*w) -> read positions (n, 2) grid (x, y). mode "argmax" (node of the row's
    maximum) or "soft": expected position under softmax(scale * logits), over the whole grid
    (radius None) or a (2 radius + 1)^2 window around the argmax (`local_soft_argmax`)."""
    if mode == "argmax":
        return node_grid(h, w)[logits.argmax(dim=-1)]
    if radius is None:
        return (logits * scale).softmax(dim=-1) @ node_grid(h, w)
    return local_soft_argmax(logits, h, w, radius, scale)


def node_flows(logits: torch.Tensor, nodes: np.ndarray, h: int, w: int, mode: str, radius: int | None = None,
               scale: float = 1.0) -> np.ndarray:
    """Rows logits (n, h*w) of the nodes `nodes` (n,) -> their read-out flow (n, 2), grid units."""
    return readout(logits, h, w, mode, radius, scale).numpy() - node_xy(nodes, w)


@torch.inference_mode()
def point_flow(g0: torch.Tensor, g1: torch.Tensor, gxy: np.ndarray, mode: str, radius: int | None = None,
               scale: float = 1.0) -> np.ndarray:
    """Displacement (n, 2) grid units of points gxy (n, 2) (grid coordinates in frame 0) from
    the pair outputs g0 -> g1 (d, h, w): the read-out flow of the 4 nodes around each point,
    bilinearly interpolated (as `s3tracker.model.matching.flow_at` does it)."""
    _, h, w = g0.shape
    nodes, weights = corner_nodes(gxy, h, w)
    flow = node_flows(rows_logits(g0, g1, nodes.ravel()), nodes.ravel(), h, w, mode, radius, scale)
    return (flow.reshape(4, -1, 2) * weights[:, :, None]).sum(0)


# ---------------------------------------------------------------- 1-3: direct pairs

@torch.inference_mode()
def direct_eval(model: S3Net, clip: Clip, gaps: list[int], with_pos: bool = True) -> dict[int, dict[str, np.ndarray]]:
    """Direct pairs (0, t) for t in gaps -> per gap: per-point arrays (over points visible at 0
    and t) `correct`, `within1`, `zero_correct`, `zero_within1`, `moved` (GT node != source
    node), `identity` (argmax == source node), `disp` (|GT_t - q|, nodes), `dmax` (its
    Chebyshev norm |GT_t - q|_inf: >= 0.5 means the source node's own content has moved to
    another node, so its own index is the wrong answer for its row), `epe` (windowed
    soft-argmax r=2 of the source node's row plus the point's sub-node offset, vs GT, nodes),
    and per-row arrays over all h*w rows (`row_stats`) plus `row_identity` (argmax == own index)."""
    _, _, h, w = clip.feats.shape
    pos = positions(model, h, w) if with_pos else 0
    out = {}
    q = clip.tracks[0]
    src = nearest_node(q, w, h)
    for t in gaps:
        e0, e1 = clip.feats[0:1] + pos, clip.feats[t:t + 1] + pos
        g0, g1 = (x[0] for x in model.pair(e0, e1))
        ok = clip.visible[0] & clip.visible[t] & in_grid(clip.tracks[t], w, h)
        gt_xy = clip.tracks[t][ok]
        gt = nearest_node(gt_xy, w, h)
        s = src[ok]
        logits = rows_logits(g0, g1, s)
        best = logits.argmax(dim=-1).numpy()
        soft = readout(logits, h, w, "soft", 2).numpy() + (q[ok] - node_xy(s, w))
        all_logits = rows_logits(g0, g1)
        stats = row_stats(all_logits, h, w)
        stats.update({
            "correct": best == gt, "within1": cheb(best, gt, w) <= 1,
            "zero_correct": s == gt, "zero_within1": cheb(s, gt, w) <= 1,
            "moved": s != gt, "identity": best == s, "dmax": np.abs(gt_xy - q[ok]).max(axis=1),
            "disp": np.linalg.norm(gt_xy - q[ok], axis=1), "epe": np.linalg.norm(soft - gt_xy, axis=1),
            "row_identity": (all_logits.argmax(dim=-1).numpy() == np.arange(h * w)),
        })
        out[t] = stats
    return out


@torch.inference_mode()
def position_share(model: S3Net, clips: list[Clip], gaps: list[int]) -> dict[str, float]:
    """How much of the features and logits is a function of node position alone.

    - `feat_norm`, `pos_norm`: mean per-node L2 norm of the encoder output and of the sine encoding.
    - `input_pp_r2`: over rows of the pre-transformer logits (f0+p)(f1+p)^T/sqrt(d) of pairs
      (0, t), the mean squared correlation with the position-only term p p^T/sqrt(d).
    - `output_loc_var`: share of the variance of the pair outputs (over nodes, channels and
      frames) explained by a per-location mean estimated on the *other* clips (leave one clip out).
    - `output_pos_r2`: mean over rows of the squared correlation between the output logits and
      the position-only logits mu0 mu1^T/sqrt(d) built from those leave-one-out means.
    - `output_pos_argmax`: share of rows whose argmax equals that of the position-only logits.
    - `posonly_identity`: share of rows whose argmax is their own node when the transformer
      sees the sine encoding alone (zero features) in both frames.
    Shapes: pair outputs (d, h, w); logits (h*w, h*w).
    """
    _, d, h, w = clips[0].feats.shape
    pos = positions(model, h, w)
    outs = []                                       # per clip: list over gaps of (g0, g1)
    r2_in = []
    for clip in clips:
        pairs = []
        for t in gaps:
            f0, f1 = clip.feats[0:1], clip.feats[t:t + 1]
            pairs.append(tuple(x[0] for x in model.pair(f0 + pos, f1 + pos)))
            li = rows_logits((f0 + pos)[0], (f1 + pos)[0])
            lp = rows_logits(pos[0], pos[0])
            r2_in.append(_row_r2(li, lp))
        outs.append(pairs)
    mean0 = torch.stack([torch.stack([p[0] for p in pairs]).mean(0) for pairs in outs])    # (C, d, h, w)
    mean1 = torch.stack([torch.stack([p[1] for p in pairs]).mean(0) for pairs in outs])
    r2_out, agree, var_loc, var_all = [], [], 0.0, 0.0
    for c, pairs in enumerate(outs):
        others = [i for i in range(len(outs)) if i != c] or [c]
        mu0, mu1 = mean0[others].mean(0), mean1[others].mean(0)
        lp = rows_logits(mu0, mu1)
        for g0, g1 in pairs:
            lo = rows_logits(g0, g1)
            r2_out.append(_row_r2(lo, lp))
            agree.append(float((lo.argmax(-1) == lp.argmax(-1)).float().mean()))
            for g, mu in ((g0, mu0), (g1, mu1)):
                centred = g - g.mean(dim=(1, 2), keepdim=True)
                resid = g - mu - (g - mu).mean(dim=(1, 2), keepdim=True)
                var_all += float((centred ** 2).sum())
                var_loc += float((centred ** 2).sum() - (resid ** 2).sum())
    z = torch.zeros_like(pos)
    gp0, gp1 = (x[0] for x in model.pair(z + pos, z + pos))
    ident = float((rows_logits(gp0, gp1).argmax(-1) == torch.arange(h * w)).float().mean())
    feat_norm = float(torch.cat([c.feats for c in clips]).norm(dim=1).mean())
    return {"feat_norm": feat_norm, "pos_norm": float(pos.norm(dim=1).mean()),
            "input_pp_r2": float(np.mean(r2_in)), "output_loc_var": var_loc / max(var_all, 1e-12),
            "output_pos_r2": float(np.mean(r2_out)), "output_pos_argmax": float(np.mean(agree)),
            "posonly_identity": ident}


def _row_r2(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean over rows of the squared Pearson correlation of a (n, m) and b (n, m)."""
    a = a - a.mean(-1, keepdim=True)
    b = b - b.mean(-1, keepdim=True)
    r = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp_min(1e-12)
    return float((r ** 2).mean())


# ---------------------------------------------------------------- 4: read-out on consecutive frames

READOUTS: list[tuple[str, str, int | None, float]] = [("argmax", "argmax", None, 1.0)] + [
    (f"soft r={r if r is not None else 'global'} x{s:g}", "soft", r, s)
    for r in (1, 2, 3, None) for s in (0.25, 0.5, 1.0, 2.0, 4.0)]


@torch.inference_mode()
def consecutive_eval(model: S3Net, clip: Clip, readouts: list[tuple[str, str, int | None, float]] = READOUTS
                     ) -> dict[str, dict[str, np.ndarray]]:
    """Every consecutive pair (t, t+1) of the clip -> per read-out name: `err` (|pred - GT|
    per-frame displacement, nodes), `pred` (|pred|), `gt` (|GT|), `dot` (pred . GT), `gt2`
    (|GT|^2), over points visible at t and t+1, rows taken at the GT position at t; and `end`:
    the end-point error (nodes) of chaining that read-out from frame 0 to the last frame, over
    points visible at the last frame (a coarse track, no refinement); "zero" holds zero motion."""
    _, _, h, w = clip.feats.shape
    pos = positions(model, h, w)
    n_t = clip.feats.shape[0]
    acc = {name: {k: [] for k in ("err", "pred", "gt", "dot", "gt2")} for name, *_ in readouts}
    chain = {name: clip.tracks[0].copy() for name, *_ in readouts}
    for t in range(n_t - 1):
        g0, g1 = (x[0] for x in model.pair(clip.feats[t:t + 1] + pos, clip.feats[t + 1:t + 2] + pos))
        ok = clip.visible[t] & clip.visible[t + 1]
        start = clip.tracks[t][ok]
        gt = clip.tracks[t + 1][ok] - start
        corners = {"gt": corner_nodes(start, h, w)} | {name: corner_nodes(chain[name], h, w) for name, *_ in readouts}
        used = np.unique(np.concatenate([c[0].ravel() for c in corners.values()]))   # rows needed at this pair
        logits = rows_logits(g0, g1, used)
        for name, mode, radius, scale in readouts:
            flow = node_flows(logits, used, h, w, mode, radius, scale)                # (len(used), 2)

            def interp(key: str) -> np.ndarray:
                nodes, weights = corners[key]
                return (flow[np.searchsorted(used, nodes)] * weights[:, :, None]).sum(0)

            pred = interp("gt")
            a = acc[name]
            a["err"].append(np.linalg.norm(pred - gt, axis=1))
            a["pred"].append(np.linalg.norm(pred, axis=1))
            a["gt"].append(np.linalg.norm(gt, axis=1))
            a["dot"].append((pred * gt).sum(1))
            a["gt2"].append((gt ** 2).sum(1))
            c = chain[name]
            c += interp(name)
            c[:, 0] = np.clip(c[:, 0], 0, w - 1)
            c[:, 1] = np.clip(c[:, 1], 0, h - 1)
    end_vis = clip.visible[-1]
    out = {}
    for name, *_ in readouts:
        out[name] = {k: np.concatenate(v) for k, v in acc[name].items()}
        out[name]["end"] = np.linalg.norm(chain[name][end_vis] - clip.tracks[-1][end_vis], axis=1)
    out["zero"] = {"end": np.linalg.norm(clip.tracks[0][end_vis] - clip.tracks[-1][end_vis], axis=1)}
    return out


# ---------------------------------------------------------------- 5: what the objective rewards

@torch.inference_mode()
def offset_eval(model: S3Net, clip: Clip, gaps: list[int], offset: int = 4) -> dict[tuple[int, str], dict[str, np.ndarray]]:
    """Direct pairs (0, t) on crops of (H - offset*stride, W - offset*stride) working pixels:
    "aligned" takes both crops at the top left; "offset" takes frame t's crop `offset` nodes
    right and down, so content is displaced by (-offset, -offset) nodes besides its motion.
    -> per (gap, mode): per-point `correct`, `within1`, `identity` (argmax == source node
    index, i.e. the same grid place), `moved`, `epe` (soft r=2 + sub-node offset, nodes) and
    `base` (error of the best motion-blind guess: source position minus the known offset)."""
    stride = model.config.stride
    _, _, hh, ww = clip.images.shape
    px = offset * stride
    ch, cw = hh - px, ww - px
    h, w = ch // stride, cw // stride
    pos = positions(model, h, w)
    out = {}
    q = clip.tracks[0]
    for t in gaps:
        for mode, o in (("aligned", 0), ("offset", offset)):
            x0 = clip.images[0:1, :, :ch, :cw]
            x1 = clip.images[t:t + 1, :, o * stride:o * stride + ch, o * stride:o * stride + cw]
            e0, e1 = model.encoder(x0) + pos, model.encoder(x1) + pos
            g0, g1 = (x[0] for x in model.pair(e0, e1))
            gt_xy = clip.tracks[t] - o
            ok = (clip.visible[0] & clip.visible[t] & in_grid(q, w, h) & in_grid(gt_xy, w, h))
            s = nearest_node(q[ok], w, h)
            gt = nearest_node(gt_xy[ok], w, h)
            logits = rows_logits(g0, g1, s)
            best = logits.argmax(-1).numpy()
            soft = readout(logits, h, w, "soft", 2).numpy() + (q[ok] - node_xy(s, w))
            out[(t, mode)] = {"correct": best == gt, "within1": cheb(best, gt, w) <= 1, "identity": best == s,
                              "moved": s != gt, "epe": np.linalg.norm(soft - gt_xy[ok], axis=1),
                              "base": np.linalg.norm((q[ok] - o) - gt_xy[ok], axis=1)}
    return out


def view_coords(xy_px: np.ndarray, theta: torch.Tensor, width: int, height: int, gw: int, gh: int) -> np.ndarray:
    """Points xy_px (N, 2) px of the source frame -> (N, 2) grid coordinates in the view
    `theta` (2, 3) (view -> source, normalised, align_corners=False) of a gh x gw grid."""
    s = np.stack([(2 * xy_px[:, 0] + 1) / width - 1, (2 * xy_px[:, 1] + 1) / height - 1], axis=1)
    a, b = theta[:, :2].double().numpy(), theta[:, 2].double().numpy()
    v = np.linalg.solve(a, (s - b).T).T
    return np.stack([(v[:, 0] + 1) / 2 * gw - 0.5, (v[:, 1] + 1) / 2 * gh - 0.5], axis=1)


def _jitter(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """The trainer's photometric jitter of (B, 3, H, W) where it exists; identity otherwise."""
    try:
        from s3tracker.train.trainer import _photometric
    except ImportError:
        return x
    return _photometric(x, g)


@torch.inference_mode()
def training_views_eval(model: S3Net, clips: list[Clip], batches: int = 4, batch: int = 4, gap: int = 2,
                        seed: int = 0) -> dict[str, float]:
    """The cycle T_f(I_a) -> T_f(I_b) -> T_b(I_a) on validation frames, drawn as the trainer
    draws them (frame bank at 1.25x working size, |a - b| uniform in 1..gap, random resized
    crops, photometric jitter), plus what ground truth says about its forward pair.

    -> `cycle_acc` (share of valid nodes whose cycle argmax is the warped target: the training
    metric), `backward_acc` (the backward pair's argmax alone hits the target, i.e. the cycle
    accuracy a forward identity would give), `forward_identity` (share of all forward rows
    whose argmax is their own node), and over tracked points in the forward view
    (`fwd_points`): `fwd_zero_acc` (GT node at b == node at a), `fwd_model_acc`,
    `fwd_identity_moved` (argmax == own node among points whose GT node changed), `fwd_disp`
    (mean GT displacement in view nodes)."""
    h, w = model.config.image_size
    stride = model.config.stride
    gh, gw = h // stride, w // stride
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    cyc, bwd, fid, zero_ok, model_ok, ident_moved, moved_n, disp = [], [], [], [], [], [], [], []
    for _ in range(batches):
        img_a, img_b, pts = [], [], []
        for _ in range(batch):
            clip = clips[int(rng.integers(len(clips)))]
            k = int(rng.integers(1, min(gap, len(clip.bank) - 1) + 1))
            t = int(rng.integers(0, len(clip.bank) - k))
            a, b = (t, t + k) if rng.random() < 0.5 else (t + k, t)
            img_a.append(clip.bank[a])
            img_b.append(clip.bank[b])
            pts.append((clip, a, b))
        to = lambda x: torch.from_numpy(np.stack(x)).permute(0, 3, 1, 2).float() / 255.0
        ia, ib = to(img_a), to(img_b)
        theta_f, theta_b = random_views(batch, g), random_views(batch, g)
        vf_a = _jitter(apply_view(ia, theta_f, (h, w)), g)
        vf_b = _jitter(apply_view(ib, theta_f, (h, w)), g)
        vb_a = _jitter(apply_view(ia, theta_b, (h, w)), g)
        target, valid = warp_labels(theta_f, theta_b, gh, gw)
        e = model.encode(torch.cat([vf_a, vf_b, vb_a]))
        f_a, f_b = model.pair(e[:batch], e[batch:2 * batch])
        f_b2, b_a = model.pair(e[batch:2 * batch], e[2 * batch:])
        a_fwd = affinity_logits(f_a, f_b).softmax(-1)
        a_bwd = affinity_logits(f_b2, b_a).softmax(-1)
        cycle = torch.bmm(a_fwd, a_bwd).argmax(-1)
        n = valid.sum().item()
        cyc.append(((cycle == target) & valid).sum().item() / n)
        bwd.append(((a_bwd.argmax(-1) == target) & valid).sum().item() / n)
        fwd_best = a_fwd.argmax(-1)
        fid.append(float((fwd_best == torch.arange(gh * gw)).float().mean()))
        for i, (clip, a, b) in enumerate(pts):
            va = view_coords(clip.tracks_px[a], theta_f[i], clip.width, clip.height, gw, gh)
            vb = view_coords(clip.tracks_px[b], theta_f[i], clip.width, clip.height, gw, gh)
            ok = clip.visible[a] & clip.visible[b] & in_grid(va, gw, gh) & in_grid(vb, gw, gh)
            s, gt = nearest_node(va[ok], gw, gh), nearest_node(vb[ok], gw, gh)
            best = fwd_best[i].numpy()[s]
            zero_ok.append(s == gt)
            model_ok.append(best == gt)
            ident_moved.append((best == s)[s != gt])
            moved_n.append(s != gt)
            disp.append(np.linalg.norm(vb[ok] - va[ok], axis=1))
    cat = np.concatenate
    return {"samples": batches * batch, "cycle_acc": float(np.mean(cyc)), "backward_acc": float(np.mean(bwd)),
            "forward_identity": float(np.mean(fid)), "fwd_points": int(len(cat(zero_ok))),
            "fwd_zero_acc": float(cat(zero_ok).mean()), "fwd_model_acc": float(cat(model_ok).mean()),
            "fwd_moved_share": float(cat(moved_n).mean()),
            "fwd_identity_moved": float(cat(ident_moved).mean()) if len(cat(ident_moved)) else float("nan"),
            "fwd_disp": float(cat(disp).mean())}


# ---------------------------------------------------------------- reporting

def pool(per_clip: list[dict], key) -> dict[str, np.ndarray]:
    """Concatenate the per-point arrays of `key` over clips."""
    items = [d[key] for d in per_clip]
    return {k: np.concatenate([np.atleast_1d(i[k]) for i in items]) for k in items[0]}


def md_table(headers: list[str], rows: list[list]) -> str:
    """A Markdown table; floats with 3 decimals, NaN (no samples) as a dash."""
    fmt = lambda v: ("–" if math.isnan(v) else f"{v:.3f}") if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def _masked_mean(values: np.ndarray, mask: np.ndarray) -> float:
    return float(values[mask].mean()) if mask.any() else float("nan")


def report(model: S3Net, clips: list[Clip], gaps: list[int], offset_gaps: list[int], train_batches: int) -> str:
    """Run every measurement on the prepared clips -> Markdown (sections 1-5)."""
    _, d, h, w = clips[0].feats.shape
    out = []
    tic = time.perf_counter()
    with_pos = [direct_eval(model, c, gaps, True) for c in clips]
    no_pos = [direct_eval(model, c, gaps, False) for c in clips]
    rows1, rows2, rows3 = [], [], []
    for t in gaps:
        a, b = pool(with_pos, t), pool(no_pos, t)
        rows1.append([t, len(a["correct"]), float(a["disp"].mean()), float(a["correct"].mean()),
                      float(a["zero_correct"].mean()), float(a["within1"].mean()), float(a["zero_within1"].mean()),
                      float((a["dmax"] >= 0.5).mean()), _masked_mean(a["identity"], a["dmax"] >= 0.5),
                      float(a["epe"].mean()), float(a["disp"].mean()), float(np.median(a["epe"])),
                      float(np.median(a["disp"]))])
        rows2.append([t, float(a["peak"].mean()), float(np.median(a["peak"])), float(a["entropy"].mean()),
                      float(math.log(h * w)), float(np.exp(a["entropy"]).mean()), float(a["mass1"].mean()),
                      float(np.median(a["margin"])), float(a["row_identity"].mean())])
        far = a["dmax"] >= 1
        rows3.append([t, float(a["correct"].mean()), float(b["correct"].mean()), float(a["zero_correct"].mean()),
                      int(far.sum()), _masked_mean(a["identity"], far), _masked_mean(b["identity"], far),
                      float(a["row_identity"].mean()), float(b["row_identity"].mean()),
                      float(a["peak"].mean()), float(b["peak"].mean()), float(a["epe"].mean()), float(b["epe"].mean())])
    out.append(f"## 1. Direct matches, frame 0 -> t (no chaining)\n\n{len(clips)} validation clips (seeds "
               f"{clips[0].seed}-{clips[-1].seed}), points visible at 0 and t. Grid {w}x{h} nodes. "
               "'exact' = argmax node is the node nearest the GT; '<=1' = within 1 node (Chebyshev); "
               "'moved' = share of points with |GT_t - q|_inf >= 0.5 node (the source node's own content is now "
               "nearest another node); 'identity given moved' = their argmax is still the source node; EPE: windowed "
               "soft-argmax (r=2) of the source node's row plus the point's sub-node offset, in nodes.\n")
    out.append(md_table(["gap", "points", "GT disp (nodes)", "model exact", "zero exact", "model <=1", "zero <=1",
                         "moved", "identity given moved", "model EPE mean", "zero EPE mean",
                         "model EPE median", "zero EPE median"], rows1))
    out.append(f"\n## 2. Affinity sharpness, direct pairs (all {h * w} rows per pair)\n\n"
               "peak = max row probability; entropy in nats (uniform = log(hw)); exp(H) = effective number of "
               "candidates; mass<=1 = probability within 1 node of the argmax; margin = top-1 minus top-2 "
               "logit (median); row identity = share of rows whose argmax is their own node.\n")
    out.append(md_table(["gap", "peak mean", "peak median", "entropy", "log(hw)", "exp(H) mean", "mass<=1",
                         "margin", "row identity"], rows2))
    out.append("\n## 3. The sine positional encoding\n\n(a, b) The same direct pairs with the encoding left out "
               "of the transformer's input (encoder output alone; the model was trained with it, so this is a "
               "perturbation, not a retrained model).\n")
    out.append(md_table(["gap", "exact (pos)", "exact (no pos)", "zero exact", "n with |d|inf>=1", "identity given |d|inf>=1 (pos)",
                         "same (no pos)", "row identity (pos)", "row identity (no pos)",
                         "peak (pos)", "peak (no pos)", "EPE (pos)", "EPE (no pos)"], rows3))
    ps = position_share(model, clips, gaps)
    out.append("\n(c) How much is position alone (per-location means from the other clips, leave one clip out):\n")
    out.append(md_table(["quantity", "value"], [
        ["mean per-node norm, encoder output", ps["feat_norm"]],
        ["mean per-node norm, sine encoding", ps["pos_norm"]],
        ["input logits: mean row R^2 of the pos.pos^T/sqrt(d) term", ps["input_pp_r2"]],
        ["output features: variance share explained by location", ps["output_loc_var"]],
        ["output logits: mean row R^2 of the position-only logits", ps["output_pos_r2"]],
        ["output logits: argmax equals the position-only argmax", ps["output_pos_argmax"]],
        ["sine encoding alone through the transformer: row identity", ps["posonly_identity"]]]))
    t1 = time.perf_counter()

    per_clip = [consecutive_eval(model, c) for c in clips]
    rows4 = []
    zero_end = np.concatenate([p["zero"]["end"] for p in per_clip])
    for name, *_ in READOUTS:
        r = {k: np.concatenate([p[name][k] for p in per_clip]) for k in per_clip[0][name]}
        rows4.append([name, float(r["err"].mean()), float(r["pred"].mean()), float(r["gt"].mean()), float(r["dot"].sum() / max(r["gt2"].sum(), 1e-12)),
                      float(r["end"].mean()), float(zero_end.mean())])
    out.append("\n## 4. Read-out on consecutive frames (gap 1)\n\nRows at the GT position at t (4 nodes, "
               "bilinear, as the tracker reads flow); logits multiplied by the scale before the softmax. "
               "'gain' = sum(pred.GT)/sum(|GT|^2) (1 = right size, 0 = no motion). 'chained end' = end-point "
               "error after chaining that read-out over the whole clip (coarse only, no refinement), nodes.\n")
    out.append(md_table(["read-out", "mean error (nodes)", "mean |pred|", "mean |GT| (= zero-motion error)", "gain",
                         "chained end error", "zero-motion end error"], rows4))
    t2 = time.perf_counter()

    offs = [offset_eval(model, c, offset_gaps) for c in clips]
    rows5 = []
    for t in offset_gaps:
        for mode in ("aligned", "offset"):
            a = pool(offs, (t, mode))
            rows5.append([t, mode, len(a["correct"]), float(a["correct"].mean()), float(a["within1"].mean()),
                          float(a["identity"].mean()), float(a["epe"].mean()), float(a["base"].mean())])
    out.append("\n## 5. What the objective rewards\n\n(a) Direct pairs on crops: 'offset' shifts frame t's crop "
               "by 4 nodes right and down, so content is displaced by whole nodes as between a cycle's two "
               "views; 'identity' = argmax at the source node's own grid place (wrong by 4 nodes when offset). "
               "'motion-blind EPE' = error of the source position (minus the known offset): zero motion.\n")
    out.append(md_table(["gap", "crop", "points", "exact", "<=1", "identity", "model EPE", "motion-blind EPE"], rows5))
    tv = training_views_eval(model, clips, batches=train_batches)
    out.append(f"\n(b) Training-style cycles on validation frames ({tv['samples']} samples, gap 1-2, random "
               "resized crops T_f, T_b, jitter): forward pair = one view for both frames.\n")
    out.append(md_table(["quantity", "value"], [
        ["cycle accuracy (the training metric)", tv["cycle_acc"]],
        ["backward pair alone hits the target (= cycle acc. with an identity forward)", tv["backward_acc"]],
        ["forward pair: rows whose argmax is their own node", tv["forward_identity"]],
        [f"forward pair, {tv['fwd_points']} tracked points: GT displacement (view nodes)", tv["fwd_disp"]],
        ["forward pair: zero motion lands on the GT node", tv["fwd_zero_acc"]],
        ["forward pair: model argmax lands on the GT node", tv["fwd_model_acc"]],
        ["forward pair: share of points whose GT node changed", tv["fwd_moved_share"]],
        ["forward pair: identity argmax given the GT node changed", tv["fwd_identity_moved"]]]))
    t3 = time.perf_counter()
    out.append(f"\n_Timing: sections 1-3 {t1 - tic:.0f} s, 4 {t2 - t1:.0f} s, 5 {t3 - t2:.0f} s._\n")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None, help="s3net checkpoint (default: the packaged s3_small)")
    p.add_argument("--clips", type=int, default=6, help="validation clips, seeds 900.. (6, at most 100)")
    p.add_argument("--frames", type=int, default=32, help="frames per clip (32)")
    p.add_argument("--points", type=int, default=64, help="query points per clip (64)")
    p.add_argument("--size", default="640x512", help="rendered clip size WxH (640x512)")
    p.add_argument("--gaps", default="1,2,4,8,16,24,31", help="frame gaps of the direct pairs")
    p.add_argument("--offset-gaps", default="0,1,8,24", help="frame gaps of the translated-crop test")
    p.add_argument("--train-batches", type=int, default=4, help="batches of 4 training-style cycles (4)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: another job may share the CPU)")
    p.add_argument("--out", default=None, help="also write the tables to this Markdown file")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not 1 <= args.clips <= MAX_VAL_SEED - VAL_SEED + 1:
        p.error(f"--clips must be in 1..{MAX_VAL_SEED - VAL_SEED + 1} (validation seeds only)")
    width, height = (int(v) for v in args.size.lower().split("x"))
    gaps = [g for g in (int(v) for v in args.gaps.split(",")) if 1 <= g < args.frames]
    offset_gaps = [g for g in (int(v) for v in args.offset_gaps.split(",")) if 0 <= g < args.frames]
    if not gaps:
        p.error("no gap in --gaps is in 1..frames-1")
    ckpt = Path(args.checkpoint) if args.checkpoint else default_checkpoint()
    try:
        model = load_model(ckpt)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    tic = time.perf_counter()
    clips = [prepare_clip(model, VAL_SEED + i, args.frames, width, height, args.points) for i in range(args.clips)]
    prep = time.perf_counter() - tic
    cfg = model.config
    header = (f"# Diagnosis of `{ckpt.name}`\n\nConfig `{cfg.name}`: stride {cfg.stride}, d={cfg.dim}, "
              f"{cfg.blocks} blocks, working size {cfg.image_size[1]}x{cfg.image_size[0]}; clips {width}x{height}, "
              f"{args.frames} frames, {args.points} points, seeds {VAL_SEED}-{VAL_SEED + args.clips - 1}. "
              f"Command: `.venv/bin/python benchmarks/diagnose.py {' '.join(argv if argv is not None else sys.argv[1:])}`"
              f"\n\n_Rendering and encoding: {prep:.0f} s._\n")
    text = header + "\n" + report(model, clips, gaps, offset_gaps, args.train_batches)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
