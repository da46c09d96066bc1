"""The trainers' options, importable without torch (the CLI reads their defaults).

`RunOptions` holds what every run takes and checks it by one set of rules;
`VisibilityOptions` (here) and `train.trainer.TrainOptions` (coarse and fine stages) add
their own. All fields are keywords.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import ClassVar

from s3tracker.data.seeds import EVALUATION_START, VALIDATION
from s3tracker.errors import InputError

# The classifier validates on the upper half of the validation seeds (950-999; its shipped
# figures are on 950-959), clear of the clips the tracker's sweeps use (900..).
VAL_SEED = VALIDATION.start + 50
MAX_VAL_CLIPS = EVALUATION_START - VAL_SEED


@dataclass(kw_only=True)
class RunOptions:
    """data: videos, frame folders, STIR or SurgT folders; out: the run folder
    (`train.run.RunFolder`). `val_seeds`: the synthetic clips validation may draw from."""

    val_seeds: ClassVar[range] = VALIDATION

    data: list[str]
    out: str
    steps: int = 2000
    batch_size: int = 8
    lr: float = 4e-4
    weight_decay: float = 1e-4               # on parameters of 2 or more dimensions only
    warmup: int = 100
    grad_clip: float = 1.0
    seed: int = 0
    checkpoint_every: int = 100
    log_every: int = 10
    val_every: int = 250                     # 0: never
    val_clips: int = 2
    crop_bottom: int = 0                     # rows dropped at the bottom (a status bar)
    resume: bool = False
    progress: bool = True

    def check(self) -> None:
        """`InputError` for options that cannot make a run, before anything is written (the
        CLI's option types refuse the same values first)."""
        for name in ("steps", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name.replace('_', '-')} must be at least 1")
        for name in ("val_every", "val_clips", "crop_bottom", "seed", "warmup"):
            if getattr(self, name) < 0:
                raise InputError(f"--{name.replace('_', '-')} must be non-negative")
        if self.val_clips > len(self.val_seeds):
            raise InputError(f"--val-clips must be at most {len(self.val_seeds)} (the validation seeds "
                             f"{self.val_seeds.start}-{self.val_seeds.stop - 1})")
        for name in ("lr", "grad_clip"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"--{name.replace('_', '-')} must be a positive finite number")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise InputError("--weight-decay must be a non-negative finite number")

    def logged(self) -> dict:
        """The options as a checkpoint's and the log's metadata record them."""
        return {k: v for k, v in asdict(self).items() if k != "progress"}


@dataclass(kw_only=True)
class VisibilityOptions(RunOptions):
    """size: (H, W) working size frames are resized to (patches at scale 1 of it)."""

    val_seeds: ClassVar[range] = range(VAL_SEED, EVALUATION_START)

    steps: int = 3000
    batch_size: int = 64
    lr: float = 2e-3
    grad_clip: float = 5.0
    patch_size: int = 32
    size: tuple[int, int] = (256, 320)
    checkpoint_every: int = 200
    log_every: int = 20
    val_every: int = 500
    val_clips: int = 10
    val_frames: int = 24
    threads: int | None = None
    real_pairs: float = 0.0                  # share of samples from real correspondences (train.real_pairs)
    near: float = 0.0                        # share of wrong negatives beside the point (OcclusionMix.near)
    beside: float = 0.0                      # share of instrument negatives shown beside it in ref (.beside)
    on_instrument: float = 0.0               # share of clean samples on an instrument, label 1 (.on)
    init: str | None = None                  # weights to start from (a classifier of the same shape)

    def check(self) -> None:
        super().check()
        if self.batch_size < 2:
            raise InputError("--batch-size must be at least 2 (batch norm)")
        if self.patch_size < 8 or self.patch_size % 8:
            raise InputError("--patch-size must be a positive multiple of 8")
        if len(self.size) != 2 or min(self.size) < 2 * self.patch_size:
            raise InputError(f"--size must be at least twice the patch size ({2 * self.patch_size} px) each way")
        if self.val_frames < 2:
            raise InputError("--val-frames must be at least 2")
        if self.threads is not None and self.threads < 1:
            raise InputError("--threads must be at least 1")
        for name in ("real_pairs", "near", "beside", "on_instrument"):
            if not 0 <= getattr(self, name) <= 1:
                raise InputError(f"--{name.replace('_', '-')} must be a share in [0, 1]")
