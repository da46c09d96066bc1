"""Trackers by name.

    tracker = make_tracker("lk", win_size=31)
    result = tracker.track(frames, queries)      # TrackResult: tracks (T, N, 2), visible (T, N)

`TRACKERS` maps a name to a factory taking keyword options. A factory may be a
`LazyFactory`, which imports its module only when the tracker is made (so heavy
dependencies such as torch load only for the trackers that need them).
"""

from __future__ import annotations

import importlib
import inspect
import json
from typing import Callable, Sequence

from s3tracker.errors import InputError
from s3tracker.tracking.base import OnlineSession, Tracker, TrackResult, inside
from s3tracker.tracking.classical import DISTracker, LKTracker, ZeroTracker


class LazyFactory:
    """A tracker factory imported on first use: `module.attr(**defaults, **options)`."""

    def __init__(self, module: str, attr: str, **defaults):
        self.module, self.attr, self.defaults = module, attr, defaults

    def resolve(self) -> Callable[..., Tracker]:
        return getattr(importlib.import_module(self.module), self.attr)

    def __call__(self, **options) -> Tracker:
        return self.resolve()(**{**self.defaults, **options})

    def __repr__(self) -> str:
        return f"LazyFactory({self.module!r}, {self.attr!r}, **{self.defaults!r})"


TRACKERS: dict[str, Callable[..., Tracker]] = {
    "zero": ZeroTracker,
    "lk": LKTracker,
    "dis": DISTracker,
    # the model: full (coarse + fine + refinement, visibility, rollback), and ablations:
    # s3-lk adds the optional Lucas-Kanade polish, s3-coarse is the global matcher alone
    # (s3.build: S3Tracker.load's keywords and S3Options' fields, flat)
    "s3": LazyFactory("s3tracker.tracking.s3", "build"),
    "s3-lk": LazyFactory("s3tracker.tracking.s3", "build", refine=True),
    "s3-novis": LazyFactory("s3tracker.tracking.s3", "build", visibility=False),
    "s3-coarse": LazyFactory("s3tracker.tracking.s3", "build", visibility=False, refine=False, fine=False),
}


PYTHON_WORDS = {"True": "true", "False": "false", "None": "null"}


def tracker_names() -> list[str]:
    """The registered tracker names, in registration order."""
    return list(TRACKERS)


def parse_options(items: Sequence[str]) -> dict:
    """["redetect_visible=false", "chain_step=4"] -> {"redetect_visible": False, "chain_step": 4}:
    tracker options as the command line gives them (`track --option`, the benchmarks'
    `--s3-options`); values in JSON (Python's True, False and None too), a bare word is a
    string. `InputError` for an item without "=" (whether the tracker takes the key and
    value, `make_tracker` says)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise InputError(f"tracker options are KEY=VALUE (e.g. appearance_lag=0), got {item!r}")
        try:
            out[key] = json.loads(PYTHON_WORDS.get(value, value))
        except json.JSONDecodeError:
            out[key] = value
    return out


def check_tracker(name: str) -> None:
    """`InputError` unless `name` is a registered tracker."""
    if name not in TRACKERS:
        raise InputError(f"unknown tracker '{name}' (choose from: {', '.join(TRACKERS)})")


def make_tracker(name: str, **options) -> Tracker:
    """Build the tracker registered as `name` with keyword `options`.

    Raises `InputError` for an unknown name or an option the tracker does not take."""
    check_tracker(name)
    factory = TRACKERS[name]
    target = factory.resolve() if isinstance(factory, LazyFactory) else factory
    try:
        inspect.signature(target).bind(**{**getattr(factory, "defaults", {}), **options})
    except TypeError as exc:
        raise InputError(f"tracker '{name}' does not take these options {sorted(options)}: {exc}") from None
    except ValueError:       # no signature to inspect (a builtin): let the call decide
        pass
    tracker = factory(**options)
    tracker.name = name
    return tracker


__all__ = ["TRACKERS", "LazyFactory", "check_tracker", "make_tracker", "parse_options", "tracker_names", "Tracker", "OnlineSession",
           "TrackResult", "inside", "ZeroTracker", "LKTracker", "DISTracker"]
