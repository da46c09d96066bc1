"""Options of the visibility trainer, importable without torch (the CLI reads their defaults)."""

from __future__ import annotations

from dataclasses import dataclass

from s3tracker.data.seeds import EVALUATION_START, VALIDATION
from s3tracker.errors import InputError

# The classifier validates on the upper half of the validation seeds (950-999; its shipped
# figures are on 950-959), clear of the clips the tracker's sweeps use (900..).
VAL_SEED = VALIDATION.start + 50
MAX_VAL_CLIPS = EVALUATION_START - VAL_SEED


@dataclass
class VisibilityOptions:
    """size: (H, W) working size frames are resized to (patches at scale 1 of it)."""

    data: list[str]
    out: str
    steps: int = 3000
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    grad_clip: float = 5.0
    patch_size: int = 32
    size: tuple[int, int] = (256, 320)
    crop_bottom: int = 0
    seed: int = 0
    checkpoint_every: int = 200
    log_every: int = 20
    val_every: int = 500
    val_clips: int = 10
    val_frames: int = 24
    threads: int | None = None
    resume: bool = False
    progress: bool = True

    def check(self) -> None:
        """`InputError` for options that cannot make a run."""
        if self.steps < 1:
            raise InputError("--steps must be at least 1")
        if self.batch_size < 2:
            raise InputError("--batch-size must be at least 2 (batch norm)")
        if self.patch_size < 8 or self.patch_size % 8:
            raise InputError("--patch-size must be a positive multiple of 8")
        if len(self.size) != 2 or min(self.size) < 2 * self.patch_size:
            raise InputError(f"--size must be at least twice the patch size ({2 * self.patch_size} px) each way")
        if not 0 <= self.val_clips <= MAX_VAL_CLIPS:
            raise InputError(f"--val-clips must be between 0 and {MAX_VAL_CLIPS} (seeds {VAL_SEED}..{EVALUATION_START - 1})")
        if self.val_frames < 2:
            raise InputError("--val-frames must be at least 2")
        if self.lr <= 0 or self.checkpoint_every < 1 or self.log_every < 1 or self.val_every < 0:
            raise InputError("--lr and --checkpoint-every must be positive, --val-every non-negative")
        if self.crop_bottom < 0:
            raise InputError("--crop-bottom must be non-negative")
        if self.threads is not None and self.threads < 1:
            raise InputError("--threads must be at least 1")
