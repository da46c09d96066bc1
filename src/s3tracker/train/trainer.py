"""`s3tracker train`: the coarse and fine stages, resume and DDP, through `train.run.fit`.

Run directory RUN/ (`s3tracker.train.run`): `checkpoint.safetensors` (weights, optimiser
moments, step; written atomically every `checkpoint_every` steps and on Ctrl-C),
`model.safetensors` (weights only, the file `s3tracker track --checkpoint` takes),
`log.jsonl` (one JSON line per logged step), `tb/` (TensorBoard) and `training_curves.png`.

Randomness is derived from (seed, rank, step) at every step, so a resumed run repeats an
uninterrupted one step for step, and DDP ranks draw different batches.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from s3tracker.errors import InputError
from s3tracker.model.checkpoint import torch_device
from s3tracker.model.config import get_config
from s3tracker.model.network import S3Net
from s3tracker.train.frames import FrameBank
from s3tracker.train.objective import CycleObjective
from s3tracker.train.options import RunOptions
from s3tracker.train.run import MAX_BAD_STEPS, Loop, RunFolder, RunLog, fit, load_init, make_optimizer, warmup_cosine
from s3tracker.train.views import apply_view, photometric, random_views, warp_labels

__all__ = ["MAX_BAD_STEPS", "Stage", "TrainOptions", "build_stage", "lr_at", "make_batch", "train", "warmup_cosine"]


@dataclass(kw_only=True)
class TrainOptions(RunOptions):
    """The coarse and the fine stage's options (`RunOptions` and these)."""

    config: str = "small"
    stage: str = "coarse"                    # "coarse": the global matcher S3Net; "fine": FineNet
    size: tuple[int, int] | None = None      # (H, W); coarse: the config's image_size; fine: the frames' size
    view: int = 64                           # fine: side of the square views, samples
    highlights: float = 0.0                  # fine: probability of pasted highlights per view (`fine_batch`)
    instruments: float = 0.0                 # fine: probability of an instrument moving on its own per view triple
    init: str | None = None                  # weights to start from (a model or checkpoint file of this stage)
    gap: int = 2
    smooth_weight: float = 0.5
    smooth_start: int = 500                  # steps before the smoothness term ramps in
    smooth_ramp: int = 500
    device: str = "auto"
    extra: dict = field(default_factory=dict)

    def check(self) -> None:
        super().check()
        if self.gap < 1:
            raise InputError("--gap must be at least 1")
        for name in ("highlights", "instruments"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(f"--{name} must be a probability in [0, 1]")
            if getattr(self, name) and self.stage != "fine":
                raise InputError(f"--{name} applies to --stage fine only")


def lr_at(step: int, opts: TrainOptions) -> float:
    """Linear warm-up, then cosine decay to 5% of the peak."""
    return warmup_cosine(step, opts.lr, opts.warmup, opts.steps, floor=0.05)


def make_batch(bank: FrameBank, opts: TrainOptions, size: tuple[int, int], step: int, rank: int, grid: tuple[int, int]):
    """The views, targets and masks of one step, drawn from (seed, rank, step) only."""
    rng = np.random.default_rng([opts.seed, rank, step])
    g = torch.Generator().manual_seed(int(rng.integers(2**62)))
    img_t, img_k = bank.sample(opts.batch_size, opts.gap, rng)
    theta_f = random_views(opts.batch_size, g)
    theta_b = random_views(opts.batch_size, g)
    vf_t = photometric(apply_view(img_t, theta_f, size), g)
    vf_k = photometric(apply_view(img_k, theta_f, size), g)
    vb_t = photometric(apply_view(img_t, theta_b, size), g)
    target, valid = warp_labels(theta_f, theta_b, *grid)
    return vf_t, vf_k, vb_t, target, valid


@dataclass
class Stage:
    """What differs between training the coarse matcher and the fine stage: the config and
    network, the objective (called as objective(*batch, smooth_weight, with_accuracy) ->
    (loss, stats, flow or None)), the size (H, W) frames are held at, and one step's batch
    drawn from (bank, step, rank) only."""

    config: object
    kind: str
    net: torch.nn.Module
    objective: torch.nn.Module
    bank_size: tuple[int, int]
    batch: object
    validator: object


def build_stage(opts: TrainOptions) -> Stage:
    if opts.stage == "fine":
        from s3tracker.model.fine import KIND, FineConfig, FineNet
        from s3tracker.train.local_cycle import LocalCycleObjective, fine_batch

        cfg = FineConfig()
        size = tuple(opts.size) if opts.size is not None else (cfg.width * 4 // 5, cfg.width)
        if opts.view < 2 * 16 + 8 or min(size) < opts.view * 2:
            raise InputError(f"--view {opts.view} must be at least 40 samples and at most half the frame size {size}")
        radius = 5
        net = FineNet(cfg)

        def batch(bank: FrameBank, step: int, rank: int):
            rng = np.random.default_rng([opts.seed, rank, step])
            img_t, img_k = bank.sample(opts.batch_size, opts.gap, rng)
            return fine_batch(img_t, img_k, opts.view, radius, rng, opts.highlights, opts.instruments)

        def validator():
            from s3tracker.train.validation import FineValidator

            return FineValidator(opts.val_clips)

        return Stage(cfg, KIND, net, LocalCycleObjective(net, radius), size, batch, validator)
    if opts.stage != "coarse":
        raise InputError(f"unknown training stage '{opts.stage}' (choose coarse or fine)")
    cfg = get_config(opts.config)
    if opts.size is not None:
        cfg = type(cfg)(**{**cfg.to_dict(), "image_size": tuple(opts.size)})
    size = cfg.image_size
    if size[0] % (cfg.stride * cfg.windows) or size[1] % (cfg.stride * cfg.windows):
        raise InputError(f"--size must be a multiple of {cfg.stride * cfg.windows} in both dimensions")
    grid = (size[0] // cfg.stride, size[1] // cfg.stride)
    net = S3Net(cfg)

    def validator():
        from s3tracker.train.validation import Validator

        return Validator(size, opts.val_clips)

    return Stage(cfg, "s3net", net, CycleObjective(net), (int(size[0] * 1.25), int(size[1] * 1.25)),
                 lambda bank, step, rank: make_batch(bank, opts, size, step, rank, grid), validator)


def _setup_distributed(device: str) -> tuple[int, int, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch_device(f"cuda:{local}" if device.startswith("cuda") else "cpu")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return rank, world, dev


def train(opts: TrainOptions) -> Path:
    """Train (or resume) a model; returns the path of the weights-only file."""
    opts.check()
    rank, world, device = _setup_distributed(opts.device)
    main_proc = rank == 0
    torch.manual_seed(opts.seed)
    stage = build_stage(opts)
    cfg, net = stage.config, stage.net
    if opts.init and not opts.resume:                  # on --resume the checkpoint has the weights
        load_init(net, opts.init, stage.kind, cfg)
    run = RunFolder(opts.out, "model.safetensors", main=main_proc)

    objective = stage.objective.to(device)
    if device.type == "cuda":
        objective = objective.to(memory_format=torch.channels_last)
    optimizer = make_optimizer(net, opts.lr, opts.weight_decay)
    start = 0
    if opts.resume:
        def same_run(saved_cfg, meta: dict) -> None:
            if saved_cfg != cfg or meta["options"].get("size") != (list(opts.size) if opts.size else None):
                raise InputError(f"{run.checkpoint} was trained with config {saved_cfg.name} "
                                 f"{meta['options'].get('size')}; this run asks for {cfg.name} {opts.size}")

        start = run.resume(net, optimizer, stage.kind, type(cfg), same_run, device)
    model = DistributedDataParallel(objective) if world > 1 else objective

    bank = FrameBank.load(opts.data, size=stage.bank_size,
                          crop_bottom=opts.crop_bottom, progress=opts.progress and main_proc)
    log = None
    validate = None
    if main_proc:
        from s3tracker.train.curves import plot_curves

        log = RunLog(run.out, lambda log_path, png: plot_curves(log_path, png, opts.stage))
        if opts.val_every and opts.val_clips:
            validator = stage.validator()

            def validate() -> dict:
                scores = validator(net)
                net.train()
                return scores
        print(f"training {cfg.name} on {bank.num_frames} frames from {len(bank.clips)} videos, "
              f"{world} process(es) on {device}, steps {start}..{opts.steps}")

    amp = device.type == "cuda"
    options = opts.logged()

    def forward(step: int, logging: bool):
        batch = [x.to(device, non_blocking=True) for x in stage.batch(bank, step, rank)]
        ramp = min(1.0, max(0.0, (step - opts.smooth_start) / max(1, opts.smooth_ramp)))
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            loss, stats, flow = model(*batch, opts.smooth_weight * ramp, logging)
        return loss, (stats, flow)

    def metrics(loss: torch.Tensor, aux, logged: bool) -> dict:
        stats, _ = aux
        return {"loss": float(loss.detach()), **{k: float(v) for k, v in stats.items()}} if logged else {}

    def flow_picture(rec: dict, aux) -> None:
        flow = aux[1]
        if flow is not None and rec["step"] % (opts.log_every * 10) == 0:
            from s3tracker.train.curves import flow_image

            log.writer.add_image("flow", flow_image(flow[0].float().cpu()), rec["step"], dataformats="HWC")

    def all_finite(flag: torch.Tensor) -> torch.Tensor:
        if world > 1:   # every rank must take (or skip) the same step
            dist.all_reduce(flag, op=dist.ReduceOp.MIN)
        return flag

    loop = Loop(steps=opts.steps, lr_at=lambda step: lr_at(step, opts), grad_clip=opts.grad_clip, forward=forward,
                metrics=metrics, log_every=opts.log_every, checkpoint_every=opts.checkpoint_every,
                save=lambda step: run.save(step, cfg, net, stage.kind, optimizer, options), log=log,
                validate=validate, val_every=opts.val_every, on_record=flow_picture, all_finite=all_finite,
                main=main_proc, progress=opts.progress, desc="train", postfix={"loss": "loss", "cyc": "cycle_acc"})
    try:
        fit(loop, net, optimizer, start)
    finally:
        if world > 1 and dist.is_initialized():
            dist.destroy_process_group()
    return run.weights
