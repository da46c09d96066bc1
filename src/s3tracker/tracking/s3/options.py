"""The s3 tracker's settings, in groups: one per stage (docs/s3_tracker.md says what each
stage does and how its defaults were chosen).

    S3Options(refine=True, max_anchors=0)        # flat keywords, each sorted into its group
    S3Options().neighbours.slip_threshold        # 3.0: each stage reads its own group

Every group checks all of its fields; `S3Options` also refuses a setting that would do
nothing with the switches given (`idle_options`), e.g. `own_after` with `support` off.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from s3tracker.errors import InputError
from s3tracker.tracking.s3.groups import (CoarseOptions, FineOptions, RedetectOptions, RefineOptions,
                                          RollbackOptions, RuleOptions, SupportOptions, VisibilityOptions)

GROUPS = {"coarse": CoarseOptions, "fine_stage": FineOptions, "polish": RefineOptions,
          "check": VisibilityOptions, "neighbours": SupportOptions, "rollback": RollbackOptions,
          "redetection": RedetectOptions, "rule": RuleOptions}
FLAT = {f.name: group for group, cls in GROUPS.items() for f in fields(cls)}
"""Flat keyword -> the group that holds it."""
DEFAULTS = {f.name: f.default for cls in GROUPS.values() for f in fields(cls)}

IDLE = [  # (names, when they do nothing: a test of the flat settings, why)
    (("references", "fine_threshold", "recentre", "chain_step", "milestone_every", "antialias",
      "direct_tolerance", "anchor_cycle", "query_cycle", "query_beats_track"), lambda o: not o["fine"],
     "with fine off"),
    (("max_refine", "lk"), lambda o: not o["refine"], "with refine off"),
    (("cycle_threshold",), lambda o: o["fine"], "with the fine stage on (its forward-backward check replaces it)"),
    (("fine_threshold", "cycle_threshold", "classifier_threshold", "refind_threshold", "appearance_lag",
      "recent_threshold", "refind_frames", "cycle_override", "override_threshold", "refind_every", "max_anchors",
      "anchor_cycle", "query_cycle", "anchor_beats_track", "query_beats_track"),
     lambda o: not o["visibility"], "with visibility off"),
    (("support_sigma", "slip_threshold", "guess", "own_after", "motion_tau", "motion_memory", "colour_sigma",
      "own_track", "own_moves", "support_grid"), lambda o: not o["support"], "with support off"),
    (("motion_memory",), lambda o: o["motion_tau"] == 0, "with motion_tau 0"),
    (("guess",), lambda o: not o["fine"], "with fine off (the velocity guess needs the fine stage)"),
    (("own_after", "own_track", "own_moves"), lambda o: o["slip_threshold"] == 0, "with slip_threshold 0"),
    (("own_track", "own_moves"), lambda o: not (o["fine"] and o["visibility"]),
     "without both the fine stage and visibility"),
    (("own_cycle", "own_beats_track", "own_look", "own_similarity", "own_frames", "own_moves"),
     lambda o: not o["own_track"], "with own_track off"),
    (("override_threshold",), lambda o: not o["cycle_override"], "with cycle_override off"),
    (("recent_threshold",), lambda o: o["appearance_lag"] == 0, "with appearance_lag 0"),
    (("milestone_every", "direct_tolerance"), lambda o: o["references"] == "direct", "with references 'direct'"),
    (("redetect_every", "consensus_tolerance", "consensus_share", "redetect_visible", "max_query_frames"),
     lambda o: not (o["fine"] and o["visibility"]), "without both the fine stage and visibility"),
    (("consensus_tolerance", "consensus_share", "redetect_visible", "max_query_frames", "query_cycle",
      "query_beats_track"), lambda o: o["redetect_every"] == 0, "with redetect_every 0"),
]


def idle_options(flat: dict) -> dict[str, str]:
    """The settings of `flat` (flat keywords) given a value other than their default that
    would do nothing with the other settings -> {name: why ("with fine off", ...)}."""
    merged = {**DEFAULTS, **flat}
    out = {}
    for names, idle, why in IDLE:
        if idle(merged):
            out.update({n: why for n in names if n in flat and flat[n] != DEFAULTS[n] and n not in out})
    return out


@dataclass(frozen=True, init=False)
class S3Options:
    """The s3 tracker's settings: a group per stage (`GROUPS`), built from flat keywords
    (`S3Options(refine=True)`; every group field's name is a keyword) or from whole groups
    (`S3Options(neighbours=SupportOptions(support=False))`). `InputError` for an unknown
    keyword, a bad value, or a setting that would do nothing (`idle_options`)."""

    coarse: CoarseOptions
    fine_stage: FineOptions
    polish: RefineOptions
    check: VisibilityOptions
    neighbours: SupportOptions
    rollback: RollbackOptions
    redetection: RedetectOptions
    rule: RuleOptions

    def __init__(self, **given):
        unknown = sorted(set(given) - set(FLAT) - set(GROUPS))
        if unknown:
            raise InputError(f"the s3 trackers do not take these options: {unknown}")
        flat = {k: v for k, v in given.items() if k in FLAT}
        for name, cls in GROUPS.items():
            group = given.get(name, cls())
            if not isinstance(group, cls):
                raise InputError(f"{name} must be a {cls.__name__}, got {type(group).__name__}")
            mine = {k: v for k, v in flat.items() if FLAT[k] == name}
            object.__setattr__(self, name, cls(**{**group.__dict__, **mine}))
        idle = idle_options(self.flat())
        if idle:
            raise InputError("these s3 options would do nothing: " + ", ".join(f"{k} ({v})" for k, v in idle.items()))

    def flat(self) -> dict:
        """Every setting by its flat keyword."""
        return {k: getattr(getattr(self, group), k) for k, group in FLAT.items()}

