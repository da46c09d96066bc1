"""The s3 tracker's option groups, one per stage; each checks all of its fields
(`options.S3Options` puts them together)."""


from __future__ import annotations

from dataclasses import dataclass, fields

from s3tracker.errors import InputError
from s3tracker.tracking.classical import LKSettings

REFERENCES = ("both", "direct", "chain")
GUESSES = ("coarse", "velocity")

REFINE_LK = LKSettings(win_size=21, max_level=1, max_iter=20, eps=0.03)
"""The refinement's Lucas-Kanade solve: one pyramid level (the coarse match is already within
a node), at most 20 iterations or 0.03 px, started from the coarse match."""


def _check_types(group) -> None:
    """Every field of a group has its default's type (an int passes for a float)."""
    for f in fields(group):
        value, default = getattr(group, f.name), f.default
        kind = (int, float) if type(default) is float else type(default)
        if isinstance(value, bool) != isinstance(default, bool) or not isinstance(value, kind):
            raise InputError(f"{f.name} must be {type(default).__name__}, got {value!r}")


RULES = {"at least 0": lambda v: v >= 0, "at least 1": lambda v: v >= 1, "positive": lambda v: v > 0,
         "in [0, 1]": lambda v: 0 <= v <= 1}


def _require(group, rule: str, *names: str) -> None:
    """`InputError` unless every field `names` of `group` follows `rule` (a key of RULES)."""
    for name in names:
        if not RULES[rule](getattr(group, name)):
            raise InputError(f"{name} must be {rule}, got {getattr(group, name)!r}")


@dataclass(frozen=True)
class CoarseOptions:
    """The coarse read-out: radius (nodes of the soft-argmax window), logit_scale."""

    radius: int = 1
    logit_scale: float = 0.25

    def __post_init__(self):
        _check_types(self)
        _require(self, "at least 0", "radius")
        _require(self, "positive", "logit_scale")


@dataclass(frozen=True)
class FineOptions:
    """The fine stage (when `fine`): references ("both", "direct", "chain"), fine_threshold
    (forward-backward samples), recentre (read once more around the winner), chain_step (fine
    samples a point must move from its chained reference before that reference moves to its
    current frame; 0: every frame), milestone_every (frames between updates of the milestone
    reference; 0: none), antialias (the frame's blur before sampling, x the sparsity; 0: none)."""

    fine: bool = True
    references: str = "both"
    fine_threshold: float = 2.0
    recentre: bool = True
    chain_step: float = 2.0
    milestone_every: int = 0
    antialias: float = 1.0

    def __post_init__(self):
        _check_types(self)
        if self.references not in REFERENCES:
            raise InputError(f"references must be one of {', '.join(REFERENCES)}, got {self.references!r}")
        _require(self, "positive", "fine_threshold")
        _require(self, "at least 0", "chain_step", "milestone_every", "antialias")


@dataclass(frozen=True)
class RefineOptions:
    """The Lucas-Kanade polish (when `refine`): max_refine (coarse nodes a refined point may
    move from its match), lk (the solve's settings)."""

    refine: bool = False
    max_refine: float = 0.75
    lk: LKSettings = REFINE_LK

    def __post_init__(self):
        _check_types(self)
        _require(self, "positive", "max_refine")


@dataclass(frozen=True)
class VisibilityOptions:
    """The cycle check and the classifier (when `visibility`): cycle_threshold (working px,
    without the fine stage), classifier_threshold (a visible point is lost below it),
    refind_threshold (a hidden point is visible again at it). The reported flag:
    appearance_lag (frames; the recent look is K to 2K frames old; 0: the query patch only),
    recent_threshold (a visible point's look is kept as its next recent look where it is seen
    at this probability), refind_frames (frames in a row at classifier_threshold that bring
    a hidden point back; 0: only refind_threshold does), cycle_override (a probability of at
    least override_threshold outweighs a failed cycle check)."""

    visibility: bool = True
    cycle_threshold: float = 6.0
    classifier_threshold: float = 0.5
    refind_threshold: float = 0.97
    appearance_lag: int = 8
    recent_threshold: float = 0.5
    refind_frames: int = 3
    cycle_override: bool = True
    override_threshold: float = 0.5

    def __post_init__(self):
        _check_types(self)
        _require(self, "positive", "cycle_threshold")
        _require(self, "in [0, 1]", "classifier_threshold", "refind_threshold", "override_threshold",
                 "recent_threshold")
        if self.refind_threshold < self.classifier_threshold:
            raise InputError("refind_threshold must be at least classifier_threshold")
        _require(self, "at least 0", "appearance_lag", "refind_frames")


@dataclass(frozen=True)
class SupportOptions:
    """Neighbour support (when `support`): support_sigma (x frame width), slip_threshold (fine
    samples; 0: no slip check), guess ("coarse": the neighbours' coarse matches on this
    frame, "velocity": their moves on the previous one), own_after (frames in a row a sure
    match is refused as a slip before the point moves on its own; 0: never), motion_tau
    (fine samples: a neighbour whose matched moves have differed from the point's by that
    much, root-mean-square over the last `motion_memory` frames, carries it at weight
    exp(-1/2); 0: by distance only), colour_sigma (CIELAB a*b* units: a neighbour whose
    chroma at its query differs from the point's by that much carries it at weight
    exp(-1/2), `support.query_chroma`; 0: colour not weighed), own_track (a point whose
    match is refused as a slip keeps following that match on its own, beside its
    supported track: a candidate for the rule, `references`, source "own"), own_moves (a
    point whose own track won moves on its own from there, its matches kept without
    support or slip check, while they stay consistent and at `classifier_threshold`),
    support_grid (G > 0: for fewer than `SPARSE_QUERIES` queries, a G-wide grid of support
    points added at the first frame, tracked beside them and not reported,
    `support_grid.py`; 0: never)."""

    support: bool = True
    support_sigma: float = 0.2
    slip_threshold: float = 3.0
    guess: str = "coarse"
    own_after: int = 0
    motion_tau: float = 0.0
    motion_memory: int = 8
    colour_sigma: float = 0.0
    own_track: bool = True
    own_moves: bool = True
    support_grid: int = 8

    def __post_init__(self):
        _check_types(self)
        if self.guess not in GUESSES:
            raise InputError(f"guess must be one of {', '.join(GUESSES)}, got {self.guess!r}")
        _require(self, "positive", "support_sigma")
        _require(self, "at least 0", "slip_threshold", "own_after", "motion_tau", "colour_sigma", "support_grid")
        _require(self, "at least 1", "motion_memory")


@dataclass(frozen=True)
class RollbackOptions:
    """Rollback of points hidden without support: refind_every (frames between re-finding
    tries per anchor), max_anchors (anchor frames kept)."""

    refind_every: int = 2
    max_anchors: int = 2

    def __post_init__(self):
        _check_types(self)
        _require(self, "at least 1", "refind_every")
        _require(self, "at least 0", "max_anchors")


@dataclass(frozen=True)
class RedetectOptions:
    """Re-detection from the query frames: redetect_every (frames between tries; 0: off),
    consensus_tolerance (coarse nodes), consensus_share (of a query frame's points),
    redetect_visible (visible points that left the consensus too), max_query_frames (query
    frames whose encodings are kept, the newest)."""

    redetect_every: int = 2
    consensus_tolerance: float = 1.0
    consensus_share: float = 0.5
    redetect_visible: bool = True
    max_query_frames: int = 8

    def __post_init__(self):
        _check_types(self)
        _require(self, "at least 0", "redetect_every")
        _require(self, "at least 1", "max_query_frames")
        _require(self, "positive", "consensus_tolerance", "consensus_share")
        _require(self, "in [0, 1]", "consensus_share")


@dataclass(frozen=True)
class RuleOptions:
    """The rule among the reference sources' candidates (`references`): direct_tolerance
    (fine samples: the query frame's match wins the fine stage's window while its forward-
    backward error is within it); for each source from another frame, rollback's anchor and
    re-detection's query frame and the point's own track (`own_track`), its largest
    forward-backward error (anchor_cycle, query_cycle, own_cycle, fine samples) and whether
    a jump must look better than the track it replaces (anchor_beats_track,
    query_beats_track, own_beats_track); an own-track candidate needs a query look of
    own_look (the others `refind_threshold`), after own_frames frames in a row consistent,
    at `classifier_threshold` and at a cosine similarity of its fine descriptor to the
    query's of own_similarity."""

    direct_tolerance: float = 1.0
    anchor_cycle: float = 2.0
    query_cycle: float = 1.0
    own_cycle: float = 2.0
    anchor_beats_track: bool = False
    query_beats_track: bool = True
    own_beats_track: bool = True
    own_look: float = 0.5
    own_similarity: float = 0.8
    own_frames: int = 3

    def __post_init__(self):
        _check_types(self)
        _require(self, "at least 0", "direct_tolerance")
        _require(self, "positive", "anchor_cycle", "query_cycle", "own_cycle")
        _require(self, "in [0, 1]", "own_look")
        _require(self, "at least 1", "own_frames")
        if not -1 <= self.own_similarity <= 1:
            raise InputError(f"own_similarity must be in [-1, 1], got {self.own_similarity!r}")
