"""Tracker `s3`: the S3-Tracker network behind the tracker interface, streaming.

Every frame is resized to the model's working size and encoded (CNN + positions) when a
point needs it. Each new frame forms a pair with the previous one, and each point moves by
the random-walk flow at its position (`model.matching.flow_at`): the coarse match. Then,
per point:

1. Fine stage (`fine`, the packaged `fine.safetensors`; `docs/fine_stage.md`): around the
   coarse match, learned local features of the full-resolution frame (2 px per sample at
   1280 wide; the frame low-passed first where samples are sparser than its pixels,
   `antialias`: the fine stage trained at one sample a pixel, and H.264's artefacts
   alias otherwise) are matched against references of the point: its query frame (direct, no
   drift) and its last visible frame (chained); the candidate with the smaller
   forward-backward error wins (the direct one within a sample), read once more in a
   window re-centred on it. The chained reference moves to the current frame only once the
   point stands `chain_step` (2) samples from it: compression artefacts stay on the image
   grid while the tissue moves, and re-reading a point on every frame of slow motion
   accumulates their pull toward zero motion (`docs/fine_stage.md`, "Compression").
   `references` = "direct" or "chain" keeps one kind. Optional
   (`milestone_every` K > 0, off by default): a third candidate beside the chained one,
   the chained reference as it stood at the last multiple of K frames, as MFT keeps
   references further back (it helped the synthetic validation clips and hurt the real
   round trip: `docs/fine_stage.md`). Positions are never rounded to nodes or samples.
   Optional classical polish (`refine`, off by default, on in `s3-lk`): a photometric
   (Lucas-Kanade) fit of the patch around the point from the previous frame, rejected
   when it moves the point by more than `max_refine` coarse nodes.
2. Visibility (`visibility`), two signals, both required:
   a. cycle check: with the fine stage, its forward-backward error must be at most
      `fine_threshold` samples (2: 4 px at 1280 wide); without it, the new position is
      tracked back to the previous frame by the reverse walk and must return within
      `cycle_threshold` pixels at the working resolution (6 px: 24 px at 1280 wide);
   b. the visibility classifier (when its checkpoint is available): the point's query-
      frame patch (its appearance when it was asked for) against the patch at its new
      position, both sampled from the working-size frame as in training. A visible point
      is lost below `classifier_threshold` (0.5); a hidden point is visible again only at
      `refind_threshold` (0.97), a hysteresis that keeps the edge of an occluder from
      passing for the point.
   c. Two decisions on that evidence: `found` (the one above) steers rollback and
      re-detection (4, 5); what is reported (`visible`, and `visible_prob`, the classifier's
      probability, 0 where the cycle check fails) adds what real video needs, and moves no
      position. Its classifier also compares the patch with a recent look of the point,
      K to 2K frames old (`appearance_lag` K, 8), and keeps the larger probability, so that
      a real change of look (lighting, deformation, the camera's view) does not pass for
      an occluder, while an occluder, which changes the look within a few frames, still
      does; and a hidden point is visible again after `refind_frames` (3) frames in a row
      consistent and at `classifier_threshold`, not only at `refind_threshold`, and a sure
      look outweighs a failed cycle check (`cycle_override`): a sticky false "hidden" was
      most of what a person judging real frames saw
      (`benchmarks/visibility_audit.py`, `docs/visibility_real.md`).
3. Neighbour support (`support`; `docs/fine_stage.md`): tissue moves smoothly, so the
   points tracked together support each other. A point's fine search is centred where the
   weighted median of its neighbours' motion carries it (weights exp(-d^2 / 2 sigma^2),
   sigma = `support_sigma` (0.2) x the frame width): with `guess` "coarse" (the default)
   their coarse matches on this frame; with "velocity" their moves on the previous frame,
   which spares the coarse network on frames where every point has neighbours (`Encoding`
   and `LazyPair` compute it only when a point needs it) but loses fast real motion that
   changes direction (`docs/fine_stage.md`). A median ignores the few points an instrument
   drags along; a point whose fine match leaves the motion of its neighbours by more than
   `slip_threshold` (3) samples has slipped onto a look-alike or an occluder and is put
   where they carry it, unless it is a direct match that their motion since the query
   frame carries it to as closely (chained tracks drift apart, and that match corrects
   the drift). A point that leaves the frame is carried by its neighbours and
   searched for there on every frame; it is matched again once its match lands inside.
   A point that does not move with the tissue (an instrument's tip that a user clicked) is
   dragged along by all this; with `own_after` M (0: off, the default) a point whose sure
   match was refused as a slip on M frames in a row, while those refused matches left its
   neighbours' motion, moves on its own: it keeps its matches (searched for where its own
   last move carries it) and carries no neighbour while they stay sure. It is off by default
   because on the validation clips it costs the tissue as much as it gains the instruments
   (`benchmarks/tune_visibility.py --sweep instruments --instrument-points`,
   `docs/visibility_real.md`).
   Visibility does not steer chaining: a point judged hidden is matched like a visible one
   (on every validation set, letting the decision also move hidden points onto their
   neighbours' motion lost accuracy: `docs/fine_stage.md`); only rollback and re-detection
   (4, 5) move hidden points elsewhere.
4. Rollback, for points judged hidden without support (a lone point, or all its neighbours
   hidden): an instrument can drag a lone point's chained match along. It keeps an anchor,
   its last visible frame (encoding, grey image) and its position there. On later frames it
   is matched from the anchor directly (anchor -> current frame by the coarse walk, then the
   fine stage from its query-frame reference, with the same cycle check and classifier),
   and it is re-found at that match when the match passes both checks at
   `refind_threshold`; chaining then resumes from the re-found position. Until then it is
   chained, and the reported position is that chained track. Re-finding is tried every
   `refind_every` (2) frames per anchor, which halves its cost (a pair transformer pass per
   anchor) at no loss on the validation clips; a point is re-found at most one frame late.
5. Re-detection from the query frame (`redetect_every` (2) frames, one query frame per
   try, in turn, so that its cost does not grow with the number of query frames; 0: off),
   for points that left their tissue whatever their support (a point lost for long, e.g.
   while a fast camera took its tissue away and back, or one chained onto a look-alike,
   stays lost by chaining, as the fine window around its guess is +-8 samples): the query
   frame's points are matched from it to the current frame directly by the coarse walk
   over the whole frame (MFT's delta = infinity, one transformer pass). One match alone is
   too ambiguous to trust at long gaps (look-alikes), so they are used only where most
   agree on one motion: a homography (`tracking.consensus`) that at least
   `consensus_share` (0.5) of them follow within `consensus_tolerance` (1) coarse node. A
   point judged hidden, or one standing more than the tolerance from where that homography
   carries it (`redetect_visible`), is searched for by the fine stage's direct reference
   there, and found there (visible, chaining on from it) when the match is consistent
   within `REDETECT_CYCLE` samples, stays within the tolerance, passes `refind_threshold`,
   and looks more like the point than its current position does, to the fine stage's
   descriptors and to the classifier.

At most `max_anchors` (2) anchor frames are kept (memory and time stay bounded, whatever
the video's length); when more are needed, the points of the oldest anchor give up
re-finding and stay on their chained tracks, hidden until these pass `refind_threshold`.
Likewise at most `max_query_frames` (8) query frames keep their encoding for
re-detection (a live session whose queries join on many frames); the oldest goes first,
and its points are chained only from then on.
The defaults were chosen on validation clips (seeds 900-905 at 1280x1024,
`benchmarks/tune_visibility.py`; the support settings also on `endonerf_pulling.mp4` in
`benchmarks/real_occlusion.py`; re-detection also on the round trip's validation warps,
seeds 11 and 12), never on the evaluation seeds or the held-out real clip.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import torch

from s3tracker.errors import InputError
from s3tracker.model.checkpoint import load_model, torch_device
from s3tracker.model.matching import flow_at
from s3tracker.model.network import S3Net
from s3tracker.tracking.base import OnlineSession, Tracker, inside
from s3tracker.tracking.classical import LKSettings, to_gray
from s3tracker.tracking.consensus import consensus_homography, project

DEFAULT_CHECKPOINT = "s3_small.safetensors"
DEFAULT_VISIBILITY = "visibility.safetensors"
DEFAULT_FINE = "fine.safetensors"
REFERENCES = ("both", "direct", "chain")
GUESSES = ("coarse", "velocity")


def _packaged(name: str) -> Path:
    return Path(str(resources.files("s3tracker") / "weights" / name))


def installed_weights(name: str, what: str, instead: str) -> Path:
    """The packaged weights `name`; `InputError` if the installation lacks them, saying what
    to do `instead` (a tracker without the stage is another tracker: it is asked for
    explicitly, e.g. "run without it with S3Options(fine=False)")."""
    path = _packaged(name)
    if not path.is_file():
        raise InputError(f"the packaged {what} is missing from the installation ({path}): reinstall, give its "
                         f"checkpoint, or {instead}")
    return path


def default_checkpoint() -> Path:
    """The tracker checkpoint shipped in the package (trained by the recipe in docs/training.md)."""
    path = _packaged(DEFAULT_CHECKPOINT)
    if not path.is_file():
        raise InputError(f"the default checkpoint is missing from the installation: {path}")
    return path


SUPPORT_WEIGHT = 1.0
"""A point has support when its neighbours' weights (`S3Session._support_weights`) sum to at
least this: about one neighbour within a sigma."""

REDETECT_MIN_POINTS = 8
"""Points a query frame needs for re-detection from it: a consensus among fewer means little."""

REDETECT_CYCLE = 1.0
"""A re-detected match's largest forward-backward error, in fine samples (half the cycle
check's: a point moved across the frame needs a sharper match than one that stays)."""

REFINE_LK = LKSettings(win_size=21, max_level=1, max_iter=20, eps=0.03)
"""The refinement's Lucas-Kanade solve: one pyramid level (the coarse match is already within
a node), at most 20 iterations or 0.03 px, started from the coarse match."""


@dataclass(frozen=True)
class S3Options:
    """The s3 tracker's settings (the module docstring says what each part does).

    Parts: visibility (cycle check + classifier + rollback), fine (the fine stage, when its
    checkpoint exists), refine (the Lucas-Kanade polish, settings `lk`).
    Coarse read-out: radius (nodes of the soft-argmax window), logit_scale.
    Fine stage: references ("both", "direct", "chain"), milestone_every (frames between the
    updates of the milestone reference, a third candidate beside the chained one; 0: none),
    fine_threshold (forward-backward samples), recentre (read once more around the winner),
    chain_step (fine samples a point must move from its chained reference before that
    reference moves to its current frame; 0: on every frame), antialias (the frame's blur
    before the fine stage samples it, `S3Session._low_pass`; 0: none).
    Refinement: max_refine (coarse nodes a refined point may move from its coarse match), lk.
    Visibility: cycle_threshold (working-resolution px, without the fine stage),
    classifier_threshold (a visible point is lost below it), refind_threshold (a hidden point
    is visible again at it). The reported flag: appearance_lag (frames; the recent look the
    classifier also asks is K to 2K frames old; 0: the query patch only), refind_frames
    (frames in a row seen at classifier_threshold that bring a hidden point back; 0: only
    refind_threshold does), cycle_override (a probability of at least refind_threshold
    outweighs a failed cycle check). Neighbour support: support, support_sigma (x frame width),
    slip_threshold (fine samples; 0: no slip check), guess (where a visible point's fine
    search is centred: "coarse", its neighbours' coarse matches on this frame, or
    "velocity", their moves on the previous one), own_after (frames in a row a sure match is
    refused as a slip before the point moves on its own; 0: never). Rollback (points without support):
    refind_every (frames between re-finding tries per anchor, >= 1), max_anchors (anchor
    frames kept, >= 0). Re-detection from the query frame: redetect_every (frames between
    tries; 0: off), consensus_tolerance (coarse nodes), consensus_share (of a query frame's
    points), redetect_visible (visible points that left the consensus are re-detected too,
    not only hidden ones), max_query_frames (query frames whose encodings are kept for it,
    the newest, >= 1)."""

    visibility: bool = True
    fine: bool = True
    refine: bool = False
    radius: int = 1
    logit_scale: float = 0.25
    references: str = "both"
    fine_threshold: float = 2.0
    recentre: bool = True
    max_refine: float = 0.75
    lk: LKSettings = REFINE_LK
    cycle_threshold: float = 6.0
    classifier_threshold: float = 0.5
    refind_threshold: float = 0.97
    refind_every: int = 2
    max_anchors: int = 2
    support: bool = True
    support_sigma: float = 0.2
    slip_threshold: float = 3.0
    milestone_every: int = 0
    guess: str = "coarse"
    chain_step: float = 2.0
    antialias: float = 1.0
    redetect_every: int = 2
    consensus_tolerance: float = 1.0
    consensus_share: float = 0.5
    redetect_visible: bool = True
    appearance_lag: int = 8
    refind_frames: int = 3
    cycle_override: bool = True
    own_after: int = 0
    max_query_frames: int = 8

    def __post_init__(self):
        for f in fields(self):
            value, default = getattr(self, f.name), f.default
            kind = (int, float) if type(default) is float else type(default)
            if isinstance(value, bool) != isinstance(default, bool) or not isinstance(value, kind):
                raise InputError(f"{f.name} must be {type(default).__name__}, got {value!r}")
        if min(self.refind_every, self.max_query_frames) < 1 or min(
                self.max_anchors, self.milestone_every, self.redetect_every, self.appearance_lag, self.refind_frames,
                self.own_after) < 0:
            raise InputError("refind_every and max_query_frames must be at least 1, max_anchors, milestone_every, "
                             "redetect_every, appearance_lag, refind_frames and own_after at least 0")
        if not self.consensus_tolerance > 0 or not 0 < self.consensus_share <= 1:
            raise InputError("consensus_tolerance must be positive, consensus_share in (0, 1]")
        if not self.support_sigma > 0 or not min(self.slip_threshold, self.chain_step, self.antialias) >= 0:
            raise InputError("support_sigma must be positive, slip_threshold, chain_step and antialias at least 0")
        if self.guess not in GUESSES:
            raise InputError(f"guess must be one of {', '.join(GUESSES)}, got {self.guess!r}")
        if self.references not in REFERENCES:
            raise InputError(f"references must be one of {', '.join(REFERENCES)}, got {self.references!r}")


class S3Tracker(Tracker):
    """The model tracker. Everything after the checkpoint is keyword-only:

        S3Tracker.load(device="cuda", options=S3Options(refine=True))

    checkpoint: the coarse network (default: the packaged one); visibility_checkpoint,
    fine_checkpoint: the classifier and the fine stage (default: the packaged ones where
    installed); model, fine_net: networks already in memory instead of the checkpoints."""

    name = "s3"

    def __init__(self, checkpoint: str | Path | None = None, *, device: str = "cpu",
                 visibility_checkpoint: str | Path | None = None, fine_checkpoint: str | Path | None = None,
                 options: S3Options = S3Options(), model: S3Net | None = None,
                 fine_net: torch.nn.Module | None = None):
        if not isinstance(options, S3Options):
            raise InputError(f"options must be an S3Options, got {type(options).__name__}")
        self.options = options
        self.device = torch_device(device)
        self.model = model.eval() if model is not None else load_model(checkpoint or default_checkpoint(), self.device)
        self.fine = None
        if options.fine:
            from s3tracker.model.fine import FineMatcher, load_fine

            if fine_net is None:
                path = fine_checkpoint or installed_weights(DEFAULT_FINE, "fine stage",
                                                            "run without it with S3Options(fine=False)")
                fine_net = load_fine(path, self.device)
            self.fine = FineMatcher(fine_net, recentre=options.recentre)
        self.classifier = None
        if options.visibility:
            from s3tracker.model.visibility import load_visibility

            path = visibility_checkpoint or installed_weights(DEFAULT_VISIBILITY, "visibility classifier",
                                                              "run without it with S3Options(visibility=False)")
            self.classifier = load_visibility(path, self.device)

    @classmethod
    def load(cls, checkpoint: str | Path | None = None, *, device: str = "cpu",
             visibility_checkpoint: str | Path | None = None, fine_checkpoint: str | Path | None = None,
             options: S3Options = S3Options()) -> "S3Tracker":
        """From checkpoint files only (the packaged ones by default); the same keywords as
        `S3Tracker(...)`, less the in-memory networks."""
        return cls(checkpoint, device=device, visibility_checkpoint=visibility_checkpoint,
                   fine_checkpoint=fine_checkpoint, options=options)

    def online(self, queries: np.ndarray) -> "S3Session":
        return S3Session(self, queries)


def build(checkpoint: str | Path | None = None, *, device: str = "cpu",
          visibility_checkpoint: str | Path | None = None, fine_checkpoint: str | Path | None = None,
          **options) -> S3Tracker:
    """The registry's (and `make_tracker`'s) flat form: `S3Tracker.load`'s keywords plus any
    `S3Options` field as a keyword (`build(refine=True, max_anchors=0)`); `InputError` for a
    keyword that is neither."""
    unknown = sorted(set(options) - {f.name for f in fields(S3Options)})
    if unknown:
        raise InputError(f"the s3 trackers do not take these options: {unknown}")
    return S3Tracker.load(checkpoint, device=device, visibility_checkpoint=visibility_checkpoint,
                          fine_checkpoint=fine_checkpoint, options=S3Options(**options))


class Encoding:
    """A frame's coarse encoding (1, d, h, w), computed on first use from its working-size
    image (1, 3, h, w): with the velocity guess, a frame whose points all have neighbours
    needs none."""

    def __init__(self, model: S3Net, image: torch.Tensor, timer):
        self.model, self.image, self.timer, self._value = model, image, timer, None

    @torch.inference_mode()
    def get(self) -> torch.Tensor:
        if self._value is None:
            with self.timer("encoder"):
                self._value = self.model.encode(self.image)
        return self._value


class LazyPair:
    """The pair transformer's output for two `Encoding`s, computed on first call."""

    def __init__(self, model: S3Net, e0: Encoding, e1: Encoding, timer, section: str):
        self.model, self.e0, self.e1, self.timer, self.section, self._value = model, e0, e1, timer, section, None

    @torch.inference_mode()
    def __call__(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._value is None:
            g0, g1 = self.e0.get(), self.e1.get()
            with self.timer(self.section):
                self._value = self.model.pair(g0, g1)
        return self._value


class S3Session(OnlineSession):
    def __init__(self, tracker: S3Tracker, queries: np.ndarray):
        super().__init__(queries)
        self.tk, self.opt = tracker, tracker.options
        n = len(self.queries)
        self.prev: Encoding | None = None              # the previous frame's coarse encoding
        self.velocity = np.zeros((n, 2), np.float32)    # (N, 2) px, each point's last move on the frame
        self.prev_gray: np.ndarray | None = None       # (H, W) uint8, for refinement
        self.tracked = np.zeros(n, bool)                # (N,) on the frame: matched (else carried)
        self.anchor_t = np.full(n, -1, dtype=np.int64)  # (N,) anchor frame of hidden points, -1 = chaining
        self.anchor_xy = np.zeros((n, 2), np.float32)   # (N, 2) position at the anchor frame
        self.anchors: dict[int, tuple[Encoding, np.ndarray]] = {}   # frame -> (encoding, grey)
        self.query_enc: dict[int, Encoding] = {}      # query frame -> its encoding (re-detection)
        self.ref: torch.Tensor | None = None            # (N, 3, P, P) patches at the query frames
        self.recent: torch.Tensor | None = None         # (N, 3, P, P) a recent sure look, >= appearance_lag frames old
        self.pending: torch.Tensor | None = None        # (N, 3, P, P) the next one, taken at pending_t
        self.pending_t = np.zeros(n, np.int64)          # (N,) frame of each pending look
        self.prob = np.zeros(n, np.float32) if self.opt.visibility else None    # (N,) `visible_prob`
        self.found = np.zeros(n, bool)                  # (N,) trusted by the query patch (steers recovery)
        self.streak = np.zeros(n, np.int64)             # (N,) frames in a row consistent and >= classifier_threshold
        self.slips = np.zeros(n, np.int64)              # (N,) frames in a row a sure match was refused as a slip
        self.slip_off = np.zeros((n, 2), np.float32)    # (N, 2) px, the first refused match's offset from the carry
        self.own = np.zeros(n, bool)                    # (N,) moves on its own (`own_after`): keeps its matches
        self.image: torch.Tensor | None = None          # (1, 3, h, w) current frame at working size, [0, 1]
        self.frame: torch.Tensor | None = None          # (1, 3, H, W) current frame, [0, 1], low-passed (fine stage)
        self.qref = None                                # fine references at the query frames (N points)
        self.cref = None                                # fine references at the last visible frame (N points)
        self.mref = None                                # ... at the last milestone frame (with milestone_every)

    # ---- per-frame pieces ------------------------------------------------------------
    @torch.inference_mode()
    def _encode(self, frame: np.ndarray) -> "Encoding":
        self.height, self.width = frame.shape[:2]
        h, w = self.tk.model.config.image_size
        with self.timer("resize"):
            small = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
            x = torch.from_numpy(small).to(self.tk.device).permute(2, 0, 1)[None].float() / 255.0
            self.image = x
            if self.tk.fine is not None:
                full = torch.from_numpy(self._low_pass(frame)).to(self.tk.device)
                self.frame = full.permute(2, 0, 1)[None].float() / 255.0
        return Encoding(self.tk.model, x, self.timer)

    def _low_pass(self, frame: np.ndarray) -> np.ndarray:
        """The frame (H, W, 3) uint8 the fine stage samples: Gaussian-blurred with sigma =
        `antialias` x sqrt(step^2 - 1) video px where it samples every step > 1 px, so that
        detail (and compression artefacts) finer than its samples does not alias into them;
        unchanged at step <= 1 (videos at most the fine width wide, as in training)."""
        step = self._sample_px()
        if self.opt.antialias <= 0 or step <= 1:
            return frame
        return cv2.GaussianBlur(frame, (0, 0), self.opt.antialias * float(np.sqrt(step * step - 1)))

    def _work_scale(self) -> float:
        """Working-resolution pixels per video pixel (at most 1: a video smaller than the
        working size is measured in its own pixels)."""
        return min(1.0, self.tk.model.config.image_size[1] / self.width)

    def _flow(self, g0: torch.Tensor, g1: torch.Tensor, xy: np.ndarray) -> np.ndarray:
        """Coarse displacement (n, 2) px of points xy (n, 2) px over the pair g0 -> g1."""
        return flow_at(g0, g1, xy, self.width, self.height, self.opt.logit_scale, self.opt.radius)

    def _refine(self, gray0: np.ndarray, gray1: np.ndarray, xy0: np.ndarray, coarse: np.ndarray) -> np.ndarray:
        """Photometric refinement of coarse matches (n, 2) of points xy0 (n, 2) from gray0 to
        gray1 -> positions (n, 2); where the fit fails or moves more than `max_refine` nodes
        from the coarse match, the coarse match is kept."""
        if not self.opt.refine or len(xy0) == 0:
            return coarse
        p0 = np.ascontiguousarray(xy0, np.float32).reshape(-1, 1, 2)
        p1 = np.ascontiguousarray(coarse, np.float32).reshape(-1, 1, 2).copy()
        with self.timer("refinement"):
            p1, status, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, p0, p1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                     **self.opt.lk.cv_kwargs())
        p1 = p1.reshape(-1, 2)
        limit = self.opt.max_refine * self.tk.model.config.stride / self._work_scale()
        ok = (status.reshape(-1) == 1) & np.isfinite(p1).all(1) & (np.linalg.norm(p1 - coarse, axis=1) <= limit)
        return np.where(ok[:, None], p1, coarse).astype(np.float32)

    def _fine(self, idx: np.ndarray, guess: np.ndarray, chained: bool) -> tuple[np.ndarray, np.ndarray]:
        """The fine stage for points idx around guesses (n, 2) px -> (positions (n, 2), forward-
        backward error (n,) px). Candidates: the direct match from each point's query frame
        and (when `chained`) the matches from its last visible frame and from its milestone
        frame; the per-point choice is the fine matcher's (`self.direct` (n,): the direct
        match won). Chained, the references of points found visible move on to this frame
        (`_move_references`), from `self.new_ref`."""
        t = torch.from_numpy(idx).to(self.tk.device)
        refs = []
        direct = self.opt.references in ("both", "direct") or not chained
        if direct:
            refs.append(self.qref.select(t))
        if chained and self.opt.references in ("both", "chain"):
            refs.append(self.cref.select(t))
            if self.opt.milestone_every:
                refs.append(self.mref.select(t))
        with self.timer("fine"):
            guess_t = torch.from_numpy(guess).to(self.tk.device)
            xy, fb, _, chosen, self.new_ref = self.tk.fine.match(refs, self.frame, guess_t)
        self.direct = (chosen.cpu().numpy() == 0) & direct
        return xy.cpu().numpy().astype(np.float32), fb.cpu().numpy()

    def _match(self, pair: LazyPair, gray0: np.ndarray, gray1: np.ndarray, start: np.ndarray, idx: np.ndarray,
               chained: bool = True, guess: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Track points idx from `start` (n, 2) in frame 0 of a pair (the previous frame when
        `chained`, else an anchor; `pair` gives its transformed features when the coarse
        match is needed) to frame 1 -> (positions (n, 2), consistent (n,) bool,
        probabilities (n, 2) float: `_classify`'s). `guess` (n, 2) px, NaN rows allowed:
        where the fine stage searches instead of the coarse match. Consistent: inside the frame and (with
        visibility on) the fine stage's forward-backward error is at most `fine_threshold`
        samples, or, without a fine stage, the reverse coarse track returns within
        `cycle_threshold` working-resolution pixels of `start`. Probabilities: the
        classifier's that the point is visible at its new position (1 without a classifier or
        with visibility off)."""
        coarse = guess
        if coarse is None or not np.isfinite(coarse).all():
            g0, g1 = pair()
            with self.timer("matching"):
                flow = start + self._flow(g0, g1, start)
            coarse = flow if coarse is None else np.where(np.isfinite(coarse), coarse, flow).astype(np.float32)
        fb, self.direct = None, np.zeros(len(idx), bool)
        if self.tk.fine is not None and len(idx):
            coarse, fb = self._fine(idx, coarse, chained)
        new = self._refine(gray0, gray1, start, coarse)
        ok = inside(new, self.width, self.height)
        prob = np.ones((len(new), 2), np.float32)
        if not self.opt.visibility:
            return new, ok, prob
        with self.timer("visibility"):
            if fb is not None:
                ok &= fb <= self.opt.fine_threshold * self.tk.fine.step(self.width)
            else:
                g0, g1 = pair()
                back = self._refine(gray1, gray0, new, new + self._flow(g1, g0, new))
                ok &= np.linalg.norm(back - start, axis=1) * self._work_scale() <= self.opt.cycle_threshold
            if self.tk.classifier is not None and len(idx):
                prob = self._classify(idx, new)
        return new, ok, prob

    @torch.inference_mode()
    def _patches(self, xy: np.ndarray) -> torch.Tensor:
        """(n, 3, P, P) classifier patches around xy (n, 2) video pixels, sampled from the
        working-size frame (as in training: frames resized with area averaging)."""
        from s3tracker.model.visibility import extract_patches

        c, w = self.tk.classifier, self.image.shape[-1]
        work = (np.asarray(xy, np.float32) + 0.5) * (w / self.width) - 0.5
        return extract_patches(self.image, torch.from_numpy(work).to(self.image.device),
                               c.patch_size, scale=w / c.config.image_size[1])

    @torch.inference_mode()
    def _classify(self, idx: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """(n, 2) probabilities that points idx are visible at xy: [:, 0] from their
        query-frame patch (it steers rollback and re-detection, `found`); [:, 1] what is
        reported (`visible`): with `appearance_lag` K > 0, the larger of that and the
        probability from a recent look of theirs, at least K frames old
        (`_remember_appearance`), so that a slow real change of a point's look (lighting,
        deformation, viewpoint) does not pass for an occluder, while an occluder, which
        changes the look within a few frames, still does not pass for the point; the query
        one with K = 0."""
        t = torch.from_numpy(idx).to(self.ref.device)
        cur = self._patches(xy)
        query = self.tk.classifier.probability(self.ref[t], cur)
        seen = torch.maximum(query, self.tk.classifier.probability(self.recent[t], cur)) \
            if self.opt.appearance_lag and len(idx) else query
        return torch.stack([query, seen], 1).float().cpu().numpy()

    @torch.inference_mode()
    def _remember_appearance(self, idx: np.ndarray, xy: np.ndarray, sure: np.ndarray) -> None:
        """Points idx[sure] (sure (n,) bool: visible at a probability of at least
        `refind_threshold`) whose pending look is at least `appearance_lag` frames old make
        it their recent look, and their patch at xy (n, 2) px the pending one: the recent
        look is K to 2K frames old."""
        if not self.opt.appearance_lag or self.tk.classifier is None:
            return
        due = sure & (self.t - self.pending_t[idx] >= self.opt.appearance_lag)
        if due.any():
            at = torch.from_numpy(idx[due]).to(self.recent.device)
            self.recent[at] = self.pending[at]
            self.pending[at] = self._patches(xy[due])
            self.pending_t[idx[due]] = self.t

    # ---- OnlineSession hooks ---------------------------------------------------------
    def _observe(self, frame: np.ndarray) -> None:
        self.prev = self._encode(frame)
        self.prev_gray = to_gray(frame)

    def _join(self, frame: np.ndarray, joining: np.ndarray) -> None:
        self.anchor_t[joining] = -1
        self.found[joining] = True
        self.streak[joining] = self.slips[joining] = 0
        self.own[joining] = False
        self.tracked[joining] = True
        self.velocity[joining] = 0.0
        if self.tk.fine is not None:
            at = torch.from_numpy(np.flatnonzero(joining)).to(self.tk.device)
            ref = self.tk.fine.reference(self.frame, torch.from_numpy(self.xy[joining]).to(self.tk.device))
            if self.qref is None:
                n = len(self.queries)
                self.qref, self.cref = ref.empty(n), ref.empty(n)
                self.mref = ref.empty(n) if self.opt.milestone_every else None
            for store in filter(None, (self.qref, self.cref, self.mref)):
                store.update(at, ref)
        if self.tk.classifier is not None:
            patches = self._patches(self.xy[joining])
            if self.ref is None:
                self.ref = torch.zeros((len(self.queries),) + tuple(patches.shape[1:]), device=patches.device)
            at = torch.from_numpy(np.flatnonzero(joining)).to(patches.device)
            self.ref[at] = patches
            if self.recent is None:
                self.recent, self.pending = self.ref.clone(), self.ref.clone()
            self.recent[at] = self.pending[at] = patches
            self.pending_t[joining] = self.t
        if self.opt.redetect_every and joining.sum() >= REDETECT_MIN_POINTS:
            self.query_enc[self.t] = self.prev
            while len(self.query_enc) > self.opt.max_query_frames:       # memory stays bounded
                del self.query_enc[min(self.query_enc)]

    @torch.inference_mode()
    def _advance(self, frame: np.ndarray) -> None:
        cur, gray = self._encode(frame), to_gray(frame)
        idx, old, was_found, found = self._chain(cur, gray)
        if self.opt.visibility:
            self._anchor_lost(idx, old, was_found, found)
        for a in self._due_anchors():
            self._refind(a, cur, gray)
        if self.opt.visibility and self.tk.fine is not None and self.query_enc and self.opt.redetect_every \
                and self.t % self.opt.redetect_every == 0:               # one query frame per try, in turn
            frames = sorted(self.query_enc)
            self._redetect(frames[self.t // self.opt.redetect_every % len(frames)], cur)
        self._prune_anchors()
        self.prev, self.prev_gray = cur, gray

    # ---- the steps of _advance -------------------------------------------------------
    def _chain(self, cur: Encoding, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Chaining: every started point from the previous frame to this one (encoding cur,
        grey image gray); positions, `tracked`, `found` (`_hysteresis`) and `visible`
        (`_reported`) updated in place, from `_classify`'s two probabilities -> (idx (n,) the
        points, old (n, 2) their previous positions, was_found (n,), found (n,)). Points on
        the frame go first (`_chain_tracked`), those that left it after them (`_chain_off_frame`). Visibility does not steer positions: a point judged
        hidden is matched like any other (`docs/fine_stage.md`)."""
        pair = LazyPair(self.tk.model, self.prev, cur, self.timer, "transformer")
        idx = np.flatnonzero(self.started)
        old = self.xy[idx].copy()
        tracked, was_found, was_visible = self.tracked[idx], self.found[idx], self.visible[idx]
        n = len(idx)
        new, on, ok, prob = old.copy(), np.zeros(n, bool), np.zeros(n, bool), np.ones((n, 2), np.float32)
        v, h = np.flatnonzero(tracked), np.flatnonzero(~tracked)
        if len(v):
            new[v], on[v], ok[v], prob[v] = self._chain_tracked(pair, gray, idx[v], old[v])
        if len(h):
            new[h], on[h], ok[h], prob[h] = self._chain_off_frame(pair, gray, idx[h], old[h], old[v], new[v], on[v])
        found = self._hysteresis(ok, prob[:, 0], was_found)             # ok: on the frame and consistent
        visible = self._reported(idx, new, on, ok, prob[:, 1], was_visible)
        moved = tracked & on
        self.velocity[idx[moved]] = new[moved] - old[moved]
        self.xy[idx], self.tracked[idx], self.found[idx], self.visible[idx] = new, on, found, visible
        return idx, old, was_found, found

    def _chain_tracked(self, pair: LazyPair, gray: np.ndarray, idx: np.ndarray, old: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Points idx at old (n, 2) on the frame -> (positions (n, 2), still on the frame (n,),
        consistent (n,), classifier probability (n,); `_match`). With `support`, the fine
        stage searches around where the points' neighbours' coarse matches carry them (a
        weighted median: an instrument dragging some coarse matches does not drag the rest),
        and a point whose match leaves its neighbours' motion by more than `slip_threshold`
        samples has slipped onto a look-alike (or an occluder): it is put where they carry
        it instead, and its chained reference stays where it was. With `own_after` M, a
        point whose match was consistent, at `classifier_threshold`, and refused as a slip on
        M frames in a row moves on its own (an instrument's tip, which its tissue neighbours
        would drag along): it keeps its matches, searched for where its own last move carries
        it, and carries no neighbour, for as long as they stay consistent and at that
        threshold."""
        guess, own = None, self.own[idx]
        if self.opt.support:
            if self.opt.guess == "velocity" and self.tk.fine is not None:     # without it, the coarse
                moved = old + self.velocity[idx]                             # matches are the motion
            else:
                g0, g1 = pair()                                              # timed as its own sections
                with self.timer("matching"):
                    moved = old + self._flow(g0, g1, old)
            guess = self._carried(old, moved, ~own, old)
            guess[own] = old[own] + self.velocity[idx[own]]
        new, ok, prob = self._match(pair, self.prev_gray, gray, old, idx, guess=guess)
        on = inside(new, self.width, self.height)
        keep = on
        if self.opt.support and self.opt.slip_threshold > 0:
            slip, pred = self._slipped(idx, old, new, on & ~own, self.direct)
            if self.opt.own_after:
                sure = ok & (prob[:, 0] >= self.opt.classifier_threshold)
                slip &= ~self._moves_on_its_own(idx, new - pred, slip & sure, sure)
            new[slip], keep = pred[slip], on & ~slip
        self._move_references(idx, keep)
        return new, on, ok, prob

    def _moves_on_its_own(self, idx: np.ndarray, off: np.ndarray, refused: np.ndarray, sure: np.ndarray
                          ) -> np.ndarray:
        """Points idx (n,) whose match (sure (n,): consistent and at `classifier_threshold`)
        stands off (n, 2) px from where their neighbours carry them, refused as a slip where
        `refused` (n,) -> (n,) bool, moving on their own (`self.own` updated): one already so,
        while sure; or one refused on `own_after` frames in a row whose refused matches have
        moved more than the slip threshold against its neighbours since the first of them (a
        look-alike on the tissue stays put against its neighbours; an instrument leaves them)."""
        first = refused & (self.slips[idx] == 0)
        self.slip_off[idx[first]] = off[first]
        self.slips[idx] = np.where(refused, self.slips[idx] + 1, 0)
        away = np.linalg.norm(off - self.slip_off[idx], axis=1) > self.opt.slip_threshold * self._sample_px()
        own = sure & (self.own[idx] | ((self.slips[idx] >= self.opt.own_after) & away))
        self.own[idx] = own
        return own

    def _chain_off_frame(self, pair: LazyPair, gray: np.ndarray, idx: np.ndarray, old: np.ndarray,
                         t_old: np.ndarray, t_new: np.ndarray, t_on: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Points idx at old (n, 2) that had left the frame, given the on-frame points' move
        t_old -> t_new (k, 2) (t_on (k,): still on it) -> as `_chain_tracked`. With support,
        each is carried by its neighbours and searched for there (the match counts once it
        lands on the frame); without support nearby it is chained by its coarse match."""
        guess = self._carried(t_old, t_new, t_on, old) if self.opt.support else None
        new, ok, prob = self._match(pair, self.prev_gray, gray, old, idx, guess=guess)
        on = inside(new, self.width, self.height)
        self._move_references(idx, on)
        if guess is not None:
            carried = np.isfinite(guess[:, 0]) & ~on
            new[carried] = guess[carried]
        return new, on, ok, prob

    def _slipped(self, idx: np.ndarray, old: np.ndarray, new: np.ndarray, on: np.ndarray, direct: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Points idx moved old -> new (n, 2) px (on (n,): still on the frame; direct (n,): the
        position is the direct match) -> (slipped (n,), where their neighbours' moves carry
        them (n, 2) px). A point slips when its move leaves its neighbours' by more than
        `slip_threshold` samples, unless its position is a direct match that agrees as closely
        with its neighbours' motion since their query frame (the same frame as its own): chained tracks
        drift apart, and the direct match that brings one back leaves its neighbours' move on
        that frame without leaving the tissue (`docs/fine_stage.md`)."""
        limit = self.opt.slip_threshold * self._sample_px()
        pred = self._carried(old, new, on, old, exclude_self=True)
        slip = on & (np.linalg.norm(new - pred, axis=1) > limit)
        if (slip & direct).any():
            start, qt = self.queries[idx, 1:3].astype(np.float32), self.query_t[idx]
            field = self._carried(start, new, on, start, exclude_self=True, same=qt[:, None] == qt[None])
            slip &= ~(direct & (np.linalg.norm(new - field, axis=1) <= limit))
        return slip, pred

    def _sample_px(self) -> float:
        """Video pixels between the fine stage's samples (a coarse node's without it)."""
        if self.tk.fine is not None:
            return self.tk.fine.step(self.width)
        return self.tk.model.config.stride / self._work_scale()

    def _support_weights(self, at: np.ndarray, src: np.ndarray) -> np.ndarray:
        """(m, k) weights exp(-d^2 / 2 sigma^2) of points src (k, 2) px for points at (m, 2) px,
        d their distance, sigma = `support_sigma` x the frame width."""
        sigma = self.opt.support_sigma * self.width
        return np.exp(-((at[:, None] - src[None]) ** 2).sum(-1) / (2 * sigma * sigma))

    def _carried(self, old: np.ndarray, new: np.ndarray, moved_ok: np.ndarray, at: np.ndarray,
                 exclude_self: bool = False, same: np.ndarray | None = None) -> np.ndarray:
        """Where points at `at` (m, 2) px are carried by the move old -> new (k, 2) px of the
        points with moved_ok (k,): at + the weighted median (per axis; `_support_weights`) of
        their displacements -> (m, 2) px; NaN rows where the weights sum to less than
        SUPPORT_WEIGHT (no neighbours nearby). `exclude_self`: at is old, and each point is
        carried by the others only; `same` (m, k) bool: the pairs allowed to carry (all by
        default)."""
        out = np.full_like(at, np.nan)
        if not moved_ok.any():
            return out
        src, disp = old[moved_ok], new[moved_ok] - old[moved_ok]
        w = self._support_weights(at, src)
        if exclude_self:
            w[np.flatnonzero(moved_ok), np.arange(len(src))] = 0.0
        if same is not None:
            w = w * same[:, moved_ok]
        for c in range(2):
            order = np.argsort(disp[:, c])
            cw = np.cumsum(w[:, order], axis=1)
            med = np.minimum((cw < cw[:, -1:] / 2).sum(1), len(order) - 1)
            out[:, c] = at[:, c] + disp[order, c][med]
        out[w.sum(1) < SUPPORT_WEIGHT] = np.nan
        return out

    def _reported(self, idx: np.ndarray, xy: np.ndarray, on: np.ndarray, ok: np.ndarray, seen: np.ndarray,
                  was_visible: np.ndarray) -> np.ndarray:
        """The reported flag (n,) of points idx at xy (n, 2) px (on: on the frame; ok: and
        consistent; seen: `_classify`'s reported probability, (n,)); `visible_prob` and the
        recent looks updated. With `cycle_override`, a sure look (>= `refind_threshold`)
        outweighs a failed cycle check; with `refind_frames` M, M frames in a row consistent
        and at `classifier_threshold` bring a hidden point back, beside `_hysteresis`."""
        if self.opt.cycle_override:
            ok = ok | (on & (seen >= self.opt.refind_threshold))
        self.streak[idx] = np.where(ok & (seen >= self.opt.classifier_threshold), self.streak[idx] + 1, 0)
        visible = self._hysteresis(ok, seen, was_visible)
        if self.opt.refind_frames:
            visible |= self.streak[idx] >= self.opt.refind_frames
        if self.prob is not None:
            self.prob[idx] = np.where(ok, seen, 0.0)
        self._remember_appearance(idx, xy, visible & (seen >= self.opt.refind_threshold))
        return visible

    def _hysteresis(self, ok: np.ndarray, prob: np.ndarray, was_visible: np.ndarray) -> np.ndarray:
        """(n,) visible: consistent and a classifier probability of at least
        `classifier_threshold` for a point that was visible, `refind_threshold` for one that
        was hidden (so an occluder's edge does not pass for the point)."""
        return ok & (prob >= np.where(was_visible, self.opt.classifier_threshold, self.opt.refind_threshold))

    def _move_references(self, idx: np.ndarray, found: np.ndarray) -> None:
        """The fine stage's chained references of points idx[found] move to this frame (from
        the last `_fine` call, whose points were idx) where the points stand at least
        `chain_step` samples from them, and their milestone references do on every
        `milestone_every`-th frame."""
        if self.tk.fine is not None and found.any():
            keep = torch.from_numpy(np.flatnonzero(found)).to(self.tk.device)
            at, ref = torch.from_numpy(idx).to(self.tk.device)[keep], self.new_ref.select(keep)
            if self.opt.milestone_every and self.t % self.opt.milestone_every == 0:
                self.mref.update(at, ref)
            limit = self.opt.chain_step * self._sample_px()
            far = torch.nonzero((ref.xy - self.cref.xy[at]).norm(dim=1) >= limit).flatten()
            self.cref.update(at[far], ref.select(far))

    def _anchor_lost(self, idx: np.ndarray, old: np.ndarray, was_visible: np.ndarray, visible: np.ndarray) -> None:
        """Points idx lost on this frame get the previous frame as their anchor (kept with its
        encoding and grey image) and their position there, old; points visible again on their
        chained track drop theirs. With `support`, a lost point with visible neighbours gets
        none: its search stays centred where they carry it (`_chain_tracked`)."""
        lost = was_visible & ~visible
        if self.opt.support and lost.any() and visible.any():
            w = self._support_weights(self.xy[idx[lost]], self.xy[idx[visible]])
            lost[np.flatnonzero(lost)[w.sum(1) >= SUPPORT_WEIGHT]] = False
        if lost.any():
            self.anchors[self.t - 1] = (self.prev, self.prev_gray)
            self.anchor_t[idx[lost]], self.anchor_xy[idx[lost]] = self.t - 1, old[lost]
        self.anchor_t[idx[~was_visible & visible]] = -1

    def _due_anchors(self) -> list[int]:
        """Anchor frames, oldest first, whose points try re-finding on this frame: older than
        the previous frame, every `refind_every` frames after the anchor."""
        a = self.anchor_t
        return np.unique(a[(a >= 0) & (a < self.t - 1) & ((self.t - a) % self.opt.refind_every == 0)]).tolist()

    def _refind(self, a: int, cur: Encoding, gray: np.ndarray) -> None:
        """Re-finding: the hidden points of anchor frame a, matched from it directly to this
        frame, become visible there (and chain on from it) where the match passes the cycle
        check and `refind_threshold`."""
        hid = np.flatnonzero(self.anchor_t == a)
        enc, a_gray = self.anchors[a]
        pair = LazyPair(self.tk.model, enc, cur, self.timer, "rollback transformer")
        a_new, a_ok, a_prob = self._match(pair, a_gray, gray, self.anchor_xy[hid], hid, chained=False)
        self._found(hid, a_ok & (a_prob[:, 0] >= self.opt.refind_threshold), a_new, a_prob[:, 1])

    def _found(self, idx: np.ndarray, sure: np.ndarray, xy: np.ndarray, prob: np.ndarray) -> None:
        """Points idx[sure] (sure (n,) bool) are found at xy[sure] (xy (n, 2) px) with
        visibility probability prob[sure]: visible there, off their anchors, chaining on from
        there (idx: the last `_fine` call's points, whose references `_move_references` takes)."""
        self.xy[idx[sure]], self.anchor_t[idx[sure]], self.prob[idx[sure]] = xy[sure], -1, prob[sure]
        self.found[idx[sure]] = self.visible[idx[sure]] = self.tracked[idx[sure]] = True
        self._move_references(idx, sure)

    def _redetect(self, q: int, cur: Encoding) -> None:
        """Re-detection: the points of query frame q, matched from it directly over the whole
        frame (the coarse walk q -> this frame, encoding cur), where that frame's points'
        matches agree on one motion: a homography (`consensus_homography`) that at least
        `consensus_share` of them follow within `consensus_tolerance` coarse nodes. A point
        that has left it (hidden, or, with `redetect_visible`, standing more than the tolerance
        from where it carries the point) moves to the fine stage's direct match around there,
        and is visible there, when the match stays within the tolerance, is consistent within
        `REDETECT_CYCLE` samples, stands more than `chain_step` samples from the point's
        position, and looks more like the point than that position does, to the fine stage
        (`_query_similarity`) and to the classifier, which it must pass at
        `refind_threshold`; chaining then goes on from it."""
        pts = np.flatnonzero(self.query_t == q)
        if self.found[pts].all() and not self.opt.redetect_visible:
            return
        g0, g1 = LazyPair(self.tk.model, self.query_enc[q], cur, self.timer, "re-detection transformer")()
        start = self.queries[pts, 1:3].astype(np.float32)
        with self.timer("matching"):
            match = start + self._flow(g0, g1, start)
        tol = self.opt.consensus_tolerance * self.tk.model.config.stride / self._work_scale()
        model, follow = consensus_homography(start, match, tol, seed=self.t)
        if model is None or follow.mean() < self.opt.consensus_share:
            return
        carried = project(model, start)
        left = ~self.found[pts]
        if self.opt.redetect_visible:
            left |= np.linalg.norm(carried - self.xy[pts], axis=1) > tol
        left &= inside(carried, self.width, self.height)
        idx, carried = pts[left], carried[left]
        if not len(idx):
            return
        xy, fb = self._fine(idx, carried, chained=False)
        step = self._sample_px()
        sure = (fb <= REDETECT_CYCLE * step) & inside(xy, self.width, self.height) \
            & (np.linalg.norm(xy - carried, axis=1) <= tol) \
            & (np.linalg.norm(xy - self.xy[idx], axis=1) > self.opt.chain_step * step)
        if sure.any():
            with self.timer("fine"):
                here = self.tk.fine.reference(self.frame, torch.from_numpy(self.xy[idx]).to(self.tk.device))
            sure &= self._query_similarity(idx, self.new_ref.desc) > self._query_similarity(idx, here.desc)
        prob = np.ones(len(idx), np.float32)
        if self.tk.classifier is not None and sure.any():
            with self.timer("visibility"):
                prob = self._classify(idx, xy)[:, 0]
                sure &= (prob >= self.opt.refind_threshold) & (prob > self._classify(idx, self.xy[idx])[:, 0])
        self.velocity[idx[sure]] = 0.0
        self._found(idx, sure, xy, prob)

    def _query_similarity(self, idx: np.ndarray, desc: torch.Tensor) -> np.ndarray:
        """(n,) cosine similarity of fine descriptors desc (n, C) to points idx's (n,) own,
        read at their query frames."""
        query = self.qref.select(torch.from_numpy(idx).to(self.tk.device)).desc
        return (query * desc).sum(1).float().cpu().numpy()

    def _prune_anchors(self) -> None:
        """Anchors no point uses are dropped; beyond `max_anchors`, the oldest goes and its
        points stay on their chained tracks, hidden."""
        used = set(np.unique(self.anchor_t[self.anchor_t >= 0]).tolist())
        for a in list(self.anchors):
            if a not in used:
                del self.anchors[a]
        while len(self.anchors) > self.opt.max_anchors:
            oldest = min(self.anchors)
            self.anchor_t[self.anchor_t == oldest] = -1       # chained only, still hidden
            del self.anchors[oldest]
