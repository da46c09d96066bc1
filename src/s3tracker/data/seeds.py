"""The seed ranges of the synthetic clips: the one source of truth, and the guard against
evaluation leakage. A synthetic clip is a function of its seed
(`s3tracker.data.synthetic.render_clip`), so keeping the ranges apart keeps the data apart:

- training: seeds < 900 (`TRAIN`), the unlabelled clips the trainers may see;
- validation: seeds 900-999 (`VALIDATION`), for choosing options and for the logs during
  training (ground truth used to score, never by a loss);
- evaluation: seeds >= 1000 (from `EVALUATION_START` on), only for the reported results.
"""

from __future__ import annotations

TRAIN_STOP = 900
EVALUATION_START = 1000
TRAIN = range(0, TRAIN_STOP)
VALIDATION = range(TRAIN_STOP, EVALUATION_START)
VALIDATION_START = VALIDATION.start

RANGES = f"training < {TRAIN_STOP}, validation {VALIDATION_START}-{EVALUATION_START - 1}, " \
         f"evaluation >= {EVALUATION_START}"
"""The convention in words, for messages and help texts."""


def split_of(seed: int) -> str:
    """'training', 'validation' or 'evaluation': the range `seed` belongs to."""
    if seed < 0:
        raise ValueError(f"seeds are non-negative, got {seed}")
    return "training" if seed < TRAIN_STOP else "validation" if seed < EVALUATION_START else "evaluation"


def crossing(first: int, count: int) -> str | None:
    """None when seeds first..first+count-1 lie in one range; otherwise a one-line warning
    naming the ranges they span."""
    last = first + count - 1
    a, b = split_of(first), split_of(last)
    if a == b:
        return None
    return (f"seeds {first}-{last} cross from the {a} into the {b} seeds ({RANGES}); "
            f"clips of one range must not be used as another's")
