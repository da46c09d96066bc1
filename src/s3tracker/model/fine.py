"""The fine stage: dense local features and a local correlation readout, for sub-pixel tracks.

The coarse matcher (`S3Net`, one node per `stride` working pixels) finds where a point went
to within a node or so. The fine stage places it precisely: a small fully-convolutional
CNN (no positional encoding, so it cannot match by position, and no down-sampling: one
feature per sample) is run only on patches around the tracked points, sampled from the
full-resolution frame with `video width / FineConfig.width` video pixels between samples
(2 px at 1280 wide for the default width 640: about GMRW's node density).

A point's reference descriptor (`(C,)`, unit length) is the feature at its position in a
reference frame (its query frame, or the previous frame when chaining). It is correlated
with the feature map of a patch around the coarse match in the current frame; the readout
is the soft-argmax of the softmax of those cosine similarities times a learned scale,
over the whole window: the same readout the local cycle loss trains
(`s3tracker.train.local_cycle`). `FineMatcher.track` re-centres the window on its answer
and reads again, which removes most of the bias a window that is off-centre gives.

Units: positions are video pixels (x, y), pixel centres at integers; offsets inside a
window are samples.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from s3tracker.model.config import check_parameter_count, checked_config
from s3tracker.model.visibility import extract_patches

KIND = "fine"


@dataclass(frozen=True)
class FineConfig:
    """channels: widths of the convolutions (dilations 1, 1, 2, 4, 1: a 19-sample receptive
    field); dim: descriptor width; width: the fine working width (video pixels per sample =
    video width / width); radius: half-size, in samples, of the search window around a
    coarse match (the window is (2 radius + 1)^2 samples)."""

    name: str = "fine"
    channels: tuple[int, int, int, int, int] = (24, 32, 32, 32, 32)
    dim: int = 32
    width: int = 640
    radius: int = 8

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FineConfig":
        """Parse a checkpoint's config with the checks of `ModelConfig.from_dict` (types,
        ranges, parameter count: `s3tracker.model.config.checked_config`); `InputError` otherwise."""
        what = "fine checkpoint config"
        d = checked_config(cls, d, {"dim": (4, 512), "width": (32, 8192), "radius": (1, 64)},
                           {"channels": (5, 1, 512)}, what)
        cfg = cls(**d)
        check_parameter_count(cfg.approx_parameters(), what)
        return cfg

    def approx_parameters(self) -> int:
        """The network's parameter count: the five 3x3 convolutions, the 1x1 projection, the scale."""
        widths = (3, *self.channels)
        convs = sum(9 * a * b + b for a, b in zip(widths, widths[1:]))
        return convs + self.channels[-1] * self.dim + self.dim + 1

_DILATIONS = (1, 1, 2, 4, 1)
MARGIN = sum(_DILATIONS)
"""Samples at a patch's border whose features see the zero padding (the receptive field's
half-width): patches are sampled this much larger than the window they serve."""

_MEAN, _STD = 0.45, 0.25

WINDOWS_PER_CALL = 32
"""Windows a network call takes at most: the same features (bitwise on this CPU), and a
32-window batch's activations (about 5 MB a layer) stay in cache where a 30x30 grid's 900
windows at once (140 MB a layer) do not: 900 windows 800 -> 318 ms (2026-12-25)."""


class FineNet(nn.Module):
    """Patches (B, 3, H, W) float in [0, 1] -> unit descriptors (B, dim, H, W), one per sample."""

    def __init__(self, config: FineConfig | None = None):
        super().__init__()
        self.config = config = config or FineConfig()
        layers, cin = [], 3
        for c, dil in zip(config.channels, _DILATIONS):
            layers += [nn.Conv2d(cin, c, 3, 1, dil, dilation=dil), nn.ReLU(inplace=True)]
            cin = c
        self.body = nn.Sequential(*layers)
        self.proj = nn.Conv2d(cin, config.dim, 1)
        self.log_scale = nn.Parameter(torch.tensor(2.5))     # softmax scale of cosine similarities, e^2.5 = 12

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.proj(self.body((x - _MEAN) / _STD)), dim=1)

    @property
    def scale(self) -> torch.Tensor:
        return self.log_scale.exp()


def window_readout(desc: torch.Tensor, fmap: torch.Tensor, scale: torch.Tensor, around_peak: int | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """desc (n, C) unit; fmap (n, C, S, S) -> (offset (n, 2) x/y samples of the soft-argmax
    from the window's centre sample, peak (n,) the largest probability in the window).
    `around_peak` = r restricts the soft-argmax to the (2r + 1)^2 samples around the
    argmax (renormalised), which keeps far, asymmetric similarities from biasing it."""
    n, _, s, _ = fmap.shape
    logits = (torch.einsum("nc,nchw->nhw", desc, fmap) * scale).flatten(1)             # (n, S*S)
    r = torch.arange(s, dtype=logits.dtype, device=logits.device) - s // 2
    gy, gx = torch.meshgrid(r, r, indexing="ij")
    grid = torch.stack([gx.flatten(), gy.flatten()], -1)                                # (S*S, 2)
    peak = logits.softmax(-1).max(-1).values
    if around_peak is not None:
        best = grid[logits.argmax(-1)]                                                  # (n, 2)
        near = ((grid[None] - best[:, None]).abs() <= around_peak).all(-1)
        logits = logits.masked_fill(~near, float("-inf"))
    return logits.softmax(-1) @ grid, peak


def sample_descriptors(fmap: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """fmap (n, C, S, S); offset (n, 2) x/y samples from the centre -> (n, C) unit descriptors
    at those sub-sample positions (bilinear)."""
    s = fmap.shape[-1]
    g = (2 * (offset + s // 2) + 1) / s - 1                                             # normalised
    d = F.grid_sample(fmap, g.view(-1, 1, 1, 2).to(fmap.dtype), mode="bilinear", align_corners=False)
    return F.normalize(d.view(fmap.shape[0], -1), dim=1)


@dataclass
class Reference:
    """Points as seen in a reference frame: desc (n, C) their descriptors; fmap (n, C, S, S)
    the features of a window centred on `centre` (n, 2) px (S = 2 * back_radius + 1, for the
    backward check); xy (n, 2) px, the points' positions (within a sample of the centre)."""

    desc: torch.Tensor
    fmap: torch.Tensor
    centre: torch.Tensor
    xy: torch.Tensor

    def select(self, idx: torch.Tensor) -> "Reference":
        return Reference(self.desc[idx], self.fmap[idx], self.centre[idx], self.xy[idx])

    def empty(self, n: int) -> "Reference":
        """A zero-filled store for n points, shaped like this one (filled by `update`)."""
        parts = (self.desc, self.fmap, self.centre, self.xy)
        return Reference(*(t.new_zeros((n,) + tuple(t.shape[1:])) for t in parts))

    def update(self, idx: torch.Tensor, other: "Reference") -> None:
        """Overwrite the entries idx (m,) with `other` (m entries), in place."""
        for name in ("desc", "fmap", "centre", "xy"):
            getattr(self, name)[idx] = getattr(other, name)


class FineMatcher:
    """Inference with a `FineNet`: references at known positions, matches around guesses.

    `match` compares several references of the same points (e.g. the query frame and the
    previous frame) on one window around a guess, keeps per point the candidate with the
    smallest forward-backward error (the first candidate, e.g. the direct match from the
    query frame, wins ties within `tolerance` samples, so that it is not left for a chain
    that drifts), then (with `recentre`) reads once more in a small window re-centred on it,
    which costs a second, smaller CNN pass and removes the bias of an off-centre window;
    that read's soft-argmax keeps the samples within `final_radius` of its peak (None: all)."""

    def __init__(self, net: FineNet, back_radius: int = 4, tolerance: float = 1.0, recentre: bool = True,
                 final_radius: int | None = 1):
        self.net = net.eval()
        self.recentre, self.final_radius = recentre, final_radius
        self.radius = net.config.radius
        self.back_radius = back_radius
        self.tolerance = tolerance

    def step(self, video_width: int) -> float:
        """Video pixels between samples."""
        return video_width / self.net.config.width

    @torch.inference_mode()
    def features(self, frame: torch.Tensor, centres: torch.Tensor, radius: int, step: float | None = None
                 ) -> torch.Tensor:
        """frame (1, 3, H, W) in [0, 1]; centres (n, 2) px -> (n, C, 2 radius + 1, 2 radius + 1)
        features of the windows centred on them, sampled every `step` video px (default
        `self.step`, the training scale)."""
        s = 2 * radius + 1
        patches = extract_patches(frame, centres, s + 2 * MARGIN, step or self.step(frame.shape[-1]))
        return torch.cat([self.net(p.contiguous(memory_format=torch.channels_last))    # ~1.8x faster on CPU
                          [..., MARGIN:MARGIN + s, MARGIN:MARGIN + s] for p in patches.split(WINDOWS_PER_CALL)]
                         ).contiguous()     # cat keeps channels_last; the readouts read the default layout

    def reference(self, frame: torch.Tensor, xy: torch.Tensor) -> Reference:
        """References for points at xy (n, 2) px of `frame` (1, 3, H, W)."""
        fmap = self.features(frame, xy, self.back_radius)
        b = self.back_radius
        return Reference(fmap[:, :, b, b].clone(), fmap, xy.clone(), xy.clone())

    def backward_error(self, desc: torch.Tensor, ref: Reference, step: float) -> torch.Tensor:
        """How far (n,) px descriptors desc (n, C), matched back into ref's windows, land from
        ref's points."""
        off, _ = window_readout(desc, ref.fmap, self.net.scale)
        return (ref.centre + off * step - ref.xy).norm(dim=1)

    @torch.inference_mode()
    def match(self, refs: list[Reference], frame: torch.Tensor, guess: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, Reference]:
        """Find the points of `refs` (each n points) in `frame` (1, 3, H, W) near guess (n, 2) px.

        -> (xy (n, 2) px; forward-backward error (n,) px of the chosen candidate: its match
        tracked back into its reference frame lands that far from the reference position;
        peak (n,) the readout's peak probability; chosen (n,) long, the index of the reference
        used; the reference at xy in this frame, to chain from on the next one)."""
        step = self.step(frame.shape[-1])
        fmap = self.features(frame, guess, self.radius)
        xys, fbs, peaks = [], [], []
        for ref in refs:
            off, peak = window_readout(ref.desc, fmap, self.net.scale)
            xys.append(guess + off * step)
            fbs.append(self.backward_error(sample_descriptors(fmap, off), ref, step))
            peaks.append(peak)
        fb = torch.stack(fbs)                                          # (R, n)
        fb[0] = torch.where(fb[0] <= self.tolerance * step, torch.zeros_like(fb[0]), fb[0])
        chosen = fb.argmin(0)
        ar = torch.arange(len(guess))
        xy = torch.stack(xys)[chosen, ar]
        desc = torch.stack([r.desc for r in refs])[chosen, ar]
        if self.recentre:                                                # read again, window centred on xy
            centre = xy
            fmap = self.features(frame, centre, self.back_radius)
            off, peak = window_readout(desc, fmap, self.net.scale, self.final_radius)
        else:                                                            # the window of the first read, cut
            shift = torch.stack(xys)[chosen, ar] - guess                  # around the nearest sample
            cell = torch.round(shift / step).clamp(-self.radius + self.back_radius, self.radius - self.back_radius)
            centre = guess + cell * step
            fmap = _crop(fmap, cell.long() + self.radius, self.back_radius)
            off = (xy - centre) / step
            peak = torch.stack(peaks)[chosen, ar]
        new_desc = sample_descriptors(fmap, off)
        final = centre + off * step
        ref_fb = torch.stack([self.backward_error(new_desc, r, step) for r in refs])[chosen, ar]
        return final, ref_fb, peak, chosen, Reference(new_desc, fmap, centre, final)


def _crop(fmap: torch.Tensor, at: torch.Tensor, radius: int) -> torch.Tensor:
    """fmap (n, C, S, S), at (n, 2) x/y sample indices -> (n, C, 2 radius + 1, 2 radius + 1)
    windows of each map centred on its `at`."""
    r = torch.arange(-radius, radius + 1, device=fmap.device)
    ys = (at[:, 1, None] + r)[:, None, :, None].expand(-1, fmap.shape[1], -1, fmap.shape[-1])
    rows = fmap.gather(2, ys)                                                  # (n, C, k, S)
    xs = (at[:, 0, None] + r)[:, None, None, :].expand(-1, fmap.shape[1], rows.shape[2], -1)
    return rows.gather(3, xs)


def load_fine(path: str | os.PathLike, device: str | torch.device = "cpu") -> FineNet:
    """Build the fine network a checkpoint describes and load its weights (eval mode).
    `InputError` for a missing, corrupt or foreign checkpoint."""
    from s3tracker.model.checkpoint import load_state_checked, read_checkpoint

    config, state, _, _ = read_checkpoint(path, kind=KIND, config_type=FineConfig)
    net = FineNet(config)
    load_state_checked(net, state, str(path))
    return net.to(device).eval()
