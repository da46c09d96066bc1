"""`s3tracker train`: the training loop, checkpoints, logs, resume and DDP.

Run directory RUN/: `checkpoint.safetensors` (weights, optimiser moments, step; written
atomically every `checkpoint_every` steps and on Ctrl-C), `model.safetensors` (weights
only, the file `s3tracker track --checkpoint` takes), `log.jsonl` (one JSON line per
logged step), `tb/` (TensorBoard) and `training_curves.png`.

Randomness is derived from (seed, rank, step) at every step, so a resumed run repeats an
uninterrupted one step for step, and DDP ranks draw different batches.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from s3tracker.errors import InputError
from s3tracker.model.checkpoint import load_state_checked, read_checkpoint, save_checkpoint
from s3tracker.model.config import get_config
from s3tracker.model.network import S3Net
from s3tracker.train.frames import FrameBank
from s3tracker.train.objective import CycleObjective
from s3tracker.train.views import apply_view, photometric, random_views, warp_labels

MAX_BAD_STEPS = 5


@dataclass
class TrainOptions:
    data: list[str]
    out: str
    config: str = "small"
    stage: str = "coarse"                    # "coarse": the global matcher S3Net; "fine": FineNet
    steps: int = 2000
    batch_size: int = 8
    size: tuple[int, int] | None = None      # (H, W); coarse: the config's image_size; fine: the frames' size
    view: int = 64                           # fine: side of the square views, samples
    gap: int = 2
    lr: float = 4e-4
    weight_decay: float = 1e-4
    warmup: int = 100
    grad_clip: float = 1.0
    smooth_weight: float = 0.5
    smooth_start: int = 500                  # steps before the smoothness term ramps in
    smooth_ramp: int = 500
    seed: int = 0
    checkpoint_every: int = 100
    log_every: int = 10
    val_every: int = 250
    val_clips: int = 2
    crop_bottom: int = 0
    resume: bool = False
    device: str = "auto"
    progress: bool = True
    extra: dict = field(default_factory=dict)


def warmup_cosine(step: int, peak: float, warmup: int, steps: int, floor: float) -> float:
    """Learning rate at `step`: linear warm-up to `peak` over `warmup` steps, then cosine
    decay to `floor` x peak at `steps`."""
    if step < warmup:
        return peak * (step + 1) / warmup
    frac = (step - warmup) / max(1, steps - warmup)
    return peak * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, frac))))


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
            return fine_batch(img_t, img_k, opts.view, radius, rng)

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


def _flatten_optimizer(opt: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    out = {}
    for i, state in opt.state_dict()["state"].items():
        for k, v in state.items():
            out[f"optim.{i}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def _restore_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor]) -> None:
    sd = opt.state_dict()
    state: dict[int, dict] = {}
    for name, v in tensors.items():
        if name.startswith("optim."):
            _, i, k = name.split(".", 2)
            state.setdefault(int(i), {})[k] = v
    sd["state"] = state
    opt.load_state_dict(sd)


def _setup_distributed(device: str) -> tuple[int, int, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda asked for, but torch sees no CUDA device")
    dev = torch.device(f"cuda:{local}" if device.startswith("cuda") else "cpu")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return rank, world, dev


def train(opts: TrainOptions) -> Path:
    """Train (or resume) a model; returns the path of the weights-only file."""
    rank, world, device = _setup_distributed(opts.device)
    main_proc = rank == 0
    torch.manual_seed(opts.seed)
    stage = build_stage(opts)
    cfg, net = stage.config, stage.net
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.safetensors"
    if main_proc:   # temporaries left by a run killed while saving (atomic_output's names)
        for pattern in (".checkpoint.*.safetensors", ".model.*.safetensors", ".training_curves.*.png"):
            for stale in out.glob(pattern):
                stale.unlink(missing_ok=True)

    objective = stage.objective.to(device)
    if device.type == "cuda":
        objective = objective.to(memory_format=torch.channels_last)
    optimizer = torch.optim.AdamW(net.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    start = 0
    if opts.resume and ckpt_path.is_file():
        saved_cfg, state, extra, meta = read_checkpoint(ckpt_path, kind=stage.kind, config_type=type(cfg))
        if saved_cfg != cfg or meta["options"].get("size") != (list(opts.size) if opts.size else None):
            raise InputError(f"{ckpt_path} was trained with config {saved_cfg.name} {meta['options'].get('size')}; "
                             f"this run asks for {cfg.name} {opts.size}")
        load_state_checked(net, state, str(ckpt_path))
        _restore_optimizer(optimizer, {k: v.to(device) for k, v in extra.items()})
        start = int(meta["step"])
    elif opts.resume and main_proc:
        print(f"no checkpoint in {out}; starting from step 0")
    model = DistributedDataParallel(objective) if world > 1 else objective

    bank = FrameBank.load(opts.data, size=stage.bank_size,
                          crop_bottom=opts.crop_bottom, progress=opts.progress and main_proc)
    writer = None
    log = None
    validator = None
    if main_proc:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"))
        log = open(out / "log.jsonl", "a")
        if opts.val_every and opts.val_clips:
            validator = stage.validator()
        print(f"training {cfg.name} on {bank.num_frames} frames from {len(bank.clips)} videos, "
              f"{world} process(es) on {device}, steps {start}..{opts.steps}")

    def save(step: int) -> None:
        meta = {"step": step, "options": {k: v for k, v in asdict(opts).items() if k != "progress"}}
        save_checkpoint(ckpt_path, cfg, net.state_dict(), kind=stage.kind, extra=_flatten_optimizer(optimizer),
                        meta=meta)
        save_checkpoint(out / "model.safetensors", cfg, net.state_dict(), kind=stage.kind, meta=meta)

    bad = 0
    amp = device.type == "cuda"
    bar = tqdm(total=opts.steps, initial=start, disable=not (opts.progress and main_proc), desc="train", unit="step")
    step = start
    t_last = time.perf_counter()
    try:
        while step < opts.steps:
            batch = [x.to(device, non_blocking=True) for x in stage.batch(bank, step, rank)]
            ramp = min(1.0, max(0.0, (step - opts.smooth_start) / max(1, opts.smooth_ramp)))
            for group in optimizer.param_groups:
                group["lr"] = lr_at(step, opts)
            logging = (step + 1) % opts.log_every == 0 or step + 1 == opts.steps
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                loss, stats, flow = model(*batch, opts.smooth_weight * ramp, logging)
            optimizer.zero_grad(set_to_none=True)
            finite = torch.isfinite(loss.detach()).float()
            if world > 1:   # every rank must take (or skip) the same step
                dist.all_reduce(finite, op=dist.ReduceOp.MIN)
            if not bool(finite):
                bad += 1
                if main_proc:
                    tqdm.write(f"step {step}: non-finite loss, step skipped ({bad} in a row)")
                if bad >= MAX_BAD_STEPS:
                    raise InputError(f"training stopped: {bad} non-finite losses in a row at step {step}")
                step += 1
                continue
            bad = 0
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), opts.grad_clip)
            optimizer.step()
            step += 1
            bar.update(1)
            if main_proc and logging:
                now = time.perf_counter()
                rec = {"step": step, "loss": float(loss.detach()), **{k: float(v) for k, v in stats.items()},
                       "lr": lr_at(step - 1, opts), "grad_norm": float(grad_norm),
                       "sec_per_step": (now - t_last) / opts.log_every}
                t_last = now
                bar.set_postfix(loss=f"{rec['loss']:.3f}", cyc=f"{rec['cycle_acc']:.3f}")
                if validator is not None and (step % opts.val_every == 0 or step == opts.steps):
                    rec.update(validator(net))
                    net.train()
                for k, v in rec.items():
                    if k != "step":
                        writer.add_scalar(f"train/{k}" if not k.startswith("val_") else f"val/{k[4:]}", v, step)
                if flow is not None and step % (opts.log_every * 10) == 0:
                    from s3tracker.train.curves import flow_image

                    writer.add_image("flow", flow_image(flow[0].float().cpu()), step, dataformats="HWC")
                log.write(json.dumps(rec) + "\n")
                log.flush()
            if main_proc and (step % opts.checkpoint_every == 0 or step == opts.steps):
                save(step)
    except KeyboardInterrupt:
        if main_proc:
            save(step)
            print(f"\ninterrupted at step {step}; checkpoint saved, continue with --resume")
        raise
    finally:
        bar.close()
        if main_proc:
            writer.close()
            log.close()
            from s3tracker.train.curves import plot_curves

            plot_curves(out / "log.jsonl", out / "training_curves.png", opts.stage)
        if world > 1 and dist.is_initialized():
            dist.destroy_process_group()
    return out / "model.safetensors"
