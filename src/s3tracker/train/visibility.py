"""Training of the visibility classifier on unlabelled video (`s3tracker train-visibility`).

Labels come by construction (`s3tracker.train.occlusions`): synthetic occluders pasted
onto patches of unlabelled frames. Validation uses held-out synthetic clips rendered with
exact ground truth (validation seeds VAL_SEED.. VAL_SEED + 9 by default, of the ranges in
`s3tracker.data.seeds`; never the evaluation seeds): each ground-truth point at each frame t >= 1 is classified from its frame-0 patch
and the patch at its true position, and scored against the exact visibility.

Run directory RUN/ and fault rules as for every trainer (`s3tracker.train.run`):
`checkpoint.safetensors`, `visibility.safetensors` (weights only, what the tracker loads),
`log.jsonl`, `tb/` and `training_curves.png`. Each step's batch is drawn from (seed, step)
only, so a resumed run repeats an uninterrupted one.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from s3tracker.errors import InputError
from s3tracker.model.visibility import KIND, VisibilityConfig, VisibilityNet, extract_patches
from s3tracker.train.curves import Panel, plot_log
from s3tracker.train.frames import FrameBank
from s3tracker.train.occlusions import OcclusionMix, make_visibility_batch
from s3tracker.train.options import MAX_VAL_CLIPS, VAL_SEED, VisibilityOptions
from s3tracker.train.run import Loop, RunFolder, RunLog, fit, load_init, make_optimizer, warmup_cosine

__all__ = ["MAX_VAL_CLIPS", "VAL_SEED", "VisibilityOptions", "VisibilityValidator", "binary_scores", "lr_at",
           "plot_visibility_curves", "train_visibility"]


def lr_at(step: int, opts: VisibilityOptions) -> float:
    """Linear warm-up, then cosine decay to 2% of the peak."""
    return warmup_cosine(step, opts.lr, opts.warmup, opts.steps, floor=0.02)


def binary_scores(logits: torch.Tensor, label: torch.Tensor) -> dict[str, float]:
    """Accuracy at logit 0, balanced accuracy (mean of the two recalls) and the recalls of
    visible (label 1) and occluded (label 0) samples; a recall is NaN when its class is absent."""
    pred = logits > 0
    vis = label > 0.5
    rec_v = float((pred & vis).sum() / vis.sum()) if vis.any() else float("nan")
    rec_o = float((~pred & ~vis).sum() / (~vis).sum()) if (~vis).any() else float("nan")
    recalls = [r for r in (rec_v, rec_o) if not math.isnan(r)]
    return {"accuracy": float((pred == vis).float().mean()), "balanced_accuracy": float(np.mean(recalls)),
            "visible_recall": rec_v, "occluded_recall": rec_o}


class VisibilityValidator:
    """Held-out synthetic clips rendered at twice the working size and resized to it (as
    the frame bank does); ground truth moved to the working size."""

    def __init__(self, size: tuple[int, int], clips: int, frames: int = 24, points: int = 48,
                 first_seed: int = VAL_SEED, progress: bool = False):
        from s3tracker.data.synthetic import render_clip

        h, w = size
        self.clips = []
        for i in tqdm(range(clips), desc="rendering validation clips", disable=not progress, leave=False):
            clip = render_clip(first_seed + i, frames, 2 * w, 2 * h, points=points)
            sx, sy = w / clip.frames.shape[2], h / clip.frames.shape[1]
            small = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in clip.frames])
            tracks = (clip.tracks + 0.5) * np.array([sx, sy], np.float32) - 0.5
            self.clips.append((small, tracks.astype(np.float32), clip.visible.copy()))

    @property
    def num_pairs(self) -> int:
        return sum(v[1:].size for _, _, v in self.clips)

    @torch.no_grad()
    def __call__(self, net: VisibilityNet) -> dict[str, float]:
        was_training = net.training
        net.eval()
        device = next(net.parameters()).device
        p = net.patch_size
        logits, labels = [], []
        for frames, tracks, visible in self.clips:
            tensor = lambda t: torch.from_numpy(frames[t]).permute(2, 0, 1).float().to(device) / 255.0
            ref = extract_patches(tensor(0), torch.from_numpy(tracks[0]), p)
            for t in range(1, len(frames)):
                cur = extract_patches(tensor(t), torch.from_numpy(tracks[t]), p)
                logits.append(net(ref, cur).cpu())
                labels.append(torch.from_numpy(visible[t]).float())
        logits, labels = torch.cat(logits), torch.cat(labels)
        scores = binary_scores(logits, labels)
        net.train(was_training)
        return {"val_accuracy": scores["accuracy"], "val_balanced_accuracy": scores["balanced_accuracy"],
                "val_visible_recall": scores["visible_recall"], "val_occluded_recall": scores["occluded_recall"],
                "val_loss": float(F.binary_cross_entropy_with_logits(logits, labels)),
                "val_occluded_share": float(1 - labels.mean())}


VISIBILITY_PANELS: list[Panel] = [
    ("BCE loss", [("loss", "train"), ("val_loss", "validation")], True),
    ("accuracy on synthetic occluders (train)", [("accuracy", "accuracy")], False),
    ("validation (held-out synthetic clips)", [("val_accuracy", "accuracy"),
     ("val_balanced_accuracy", "balanced accuracy"), ("val_occluded_recall", "occluded recall")], False),
]


def plot_visibility_curves(log_path: Path, png_path: Path) -> Path | None:
    """log.jsonl -> PNG of the loss, training accuracy and validation accuracies against steps."""
    return plot_log(log_path, png_path, VISIBILITY_PANELS)


def train_visibility(opts: VisibilityOptions) -> Path:
    """Train (or resume) the classifier; returns the path of RUN/visibility.safetensors."""
    opts.check()
    threads = torch.get_num_threads()
    if opts.threads:
        torch.set_num_threads(opts.threads)
    try:
        return _train(opts)
    finally:
        torch.set_num_threads(threads)


def mine_bank(bank: FrameBank, progress: bool = False) -> list[np.ndarray]:
    """Real correspondences (`train.real_pairs.mine_pairs`, by the packaged `s3-novis`
    tracker) for every clip of the bank, in its order."""
    from s3tracker.tracking import make_tracker
    from s3tracker.train.real_pairs import mine_pairs

    tracker = make_tracker("s3-novis")
    pairs = [mine_pairs(clip, tracker) for clip in tqdm(bank.clips, desc="mining real pairs", disable=not progress)]
    print(f"real pairs: {sum(len(p) for p in pairs)} from {len(pairs)} videos")
    return pairs


def _train(opts: VisibilityOptions) -> Path:
    cfg = VisibilityConfig(patch_size=opts.patch_size, image_size=tuple(int(v) for v in opts.size))
    run = RunFolder(opts.out, "visibility.safetensors")

    torch.manual_seed(opts.seed)
    net = VisibilityNet(cfg)
    optimizer = make_optimizer(net, opts.lr, opts.weight_decay)
    start = 0
    if opts.init and not opts.resume:                  # on --resume the checkpoint has the weights
        load_init(net, opts.init, KIND, cfg)
    if opts.resume:
        def same_run(saved: VisibilityConfig, meta: dict) -> None:
            if saved != cfg:
                raise InputError(f"{run.checkpoint} was trained with patch {saved.patch_size} at {saved.image_size}; "
                                 f"this run asks for patch {cfg.patch_size} at {cfg.image_size}")

        start = run.resume(net, optimizer, KIND, VisibilityConfig, same_run)

    bank = FrameBank.load(opts.data, size=cfg.image_size, crop_bottom=opts.crop_bottom, progress=opts.progress)
    validator = None
    if opts.val_every and opts.val_clips:
        validator = VisibilityValidator(cfg.image_size, opts.val_clips, opts.val_frames, progress=opts.progress)
    log = RunLog(run.out, plot_visibility_curves)
    print(f"training the visibility classifier on {bank.num_frames} frames from {len(bank.clips)} videos, "
          f"steps {start}..{opts.steps}, {torch.get_num_threads()} thread(s)")
    mix = OcclusionMix(real=opts.real_pairs, near=opts.near, beside=opts.beside, on=opts.on_instrument)
    pairs = mine_bank(bank, opts.progress) if opts.real_pairs else None
    options = opts.logged()
    sums = {"loss": 0.0, "correct": 0.0, "n": 0}

    def forward(step: int, logging: bool):
        batch = make_visibility_batch(bank, opts.batch_size, cfg.patch_size, np.random.default_rng([opts.seed, step]),
                                      mix, pairs=pairs)
        logits = net(batch.ref, batch.cur)
        return F.binary_cross_entropy_with_logits(logits, batch.label), (logits.detach(), batch.label)

    def metrics(loss: torch.Tensor, aux, logged: bool) -> dict:
        """Loss and accuracy over the samples of every step since the last record."""
        logits, label = aux
        sums["loss"] += float(loss.detach()) * len(logits)
        sums["correct"] += float(((logits > 0) == (label > 0.5)).sum())
        sums["n"] += len(logits)
        if not logged:
            return {}
        rec = {"loss": sums["loss"] / sums["n"], "accuracy": sums["correct"] / sums["n"]}
        sums.update(loss=0.0, correct=0.0, n=0)
        return rec

    def report(rec: dict, aux) -> None:
        if "val_accuracy" in rec:
            tqdm.write(f"step {rec['step']}: val_accuracy {rec['val_accuracy']:.4f}, "
                       f"balanced {rec['val_balanced_accuracy']:.4f}")

    loop = Loop(steps=opts.steps, lr_at=lambda step: lr_at(step, opts), grad_clip=opts.grad_clip, forward=forward,
                metrics=metrics, log_every=opts.log_every, checkpoint_every=opts.checkpoint_every,
                save=lambda step: run.save(step, cfg, net, KIND, optimizer, options), log=log,
                validate=None if validator is None else lambda: validator(net), val_every=opts.val_every,
                on_record=report, progress=opts.progress, desc="train-visibility",
                postfix={"loss": "loss", "acc": "accuracy"})
    net.train()
    fit(loop, net, optimizer, start)
    return run.weights
