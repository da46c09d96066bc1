"""What every trainer here shares: the run folder, the optimiser, and one loop with one set
of fault rules. `s3tracker.train.trainer` (the coarse and fine stages) and
`s3tracker.train.visibility` (the classifier) both train through `fit`.

Run folder RUN/: `checkpoint.safetensors` (weights `model.*`, optimiser moments
`optim.<i>.<k>` with i the parameter's position in `net.parameters()`, meta `step` and
`options`; written atomically every `checkpoint_every` steps, at the end and on Ctrl-C), a
weights-only file (what the tracker loads), `log.jsonl` (one JSON line per logged step),
`tb/` (TensorBoard) and `training_curves.png`.

Fault rules (`fit`): a step whose loss is not finite is skipped (no backward, no optimiser
step; the weights, the buffers such as batch-norm statistics, and the moments do not
change) and reported on one line; `MAX_BAD_STEPS` of
them in a row stop training with `InputError`. Ctrl-C saves a checkpoint and re-raises.
The log's `sec_per_step` is the wall time since the previous record over the steps taken
since it (skipped ones included).
"""

from __future__ import annotations

import json
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import torch
from tqdm import tqdm

from s3tracker.errors import InputError
from s3tracker.model.checkpoint import load_state_checked, read_checkpoint, save_checkpoint

MAX_BAD_STEPS = 5


def warmup_cosine(step: int, peak: float, warmup: int, steps: int, floor: float) -> float:
    """Learning rate at `step`: linear warm-up to `peak` over `warmup` steps, then cosine
    decay to `floor` x peak at `steps`."""
    if step < warmup:
        return peak * (step + 1) / warmup
    frac = (step - warmup) / max(1, steps - warmup)
    return peak * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, frac))))


def decay_groups(params: Iterable[torch.nn.Parameter], weight_decay: float) -> list[dict]:
    """AdamW parameter groups: weight decay on the >= 2-D parameters (convolution and linear
    weights) only, none on the 1-D ones (biases, norm scales and shifts). Empty groups are
    left out."""
    params = list(params)
    groups = [{"params": [p for p in params if p.ndim >= 2], "weight_decay": weight_decay},
              {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}]
    return [g for g in groups if g["params"]]


def make_optimizer(net: torch.nn.Module, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW over `net`'s parameters, weight decay on >= 2-D parameters only (`decay_groups`)."""
    return torch.optim.AdamW(decay_groups(net.parameters(), weight_decay), lr=lr)


def _positions(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter]) -> list[int]:
    """For each index of `opt.state_dict()["state"]`, the position of its parameter in `params`."""
    where = {id(p): i for i, p in enumerate(params)}
    return [where[id(p)] for g in opt.param_groups for p in g["params"]]


def optimizer_tensors(opt: torch.optim.Optimizer, params: Iterable[torch.nn.Parameter]) -> dict[str, torch.Tensor]:
    """The optimiser's state as tensors `optim.<i>.<k>`, i the parameter's position in `params`
    (`net.parameters()`), whatever the parameter groups: a checkpoint does not depend on how
    the parameters were grouped."""
    pos = _positions(opt, list(params))
    out = {}
    for j, state in opt.state_dict()["state"].items():
        for k, v in state.items():
            out[f"optim.{pos[j]}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def restore_optimizer(opt: torch.optim.Optimizer, params: Iterable[torch.nn.Parameter],
                      tensors: dict[str, torch.Tensor]) -> None:
    """Load the `optim.<i>.<k>` tensors written by `optimizer_tensors` (other names are ignored)."""
    index = {p: j for j, p in enumerate(_positions(opt, list(params)))}
    state: dict[int, dict] = {}
    for name, v in tensors.items():
        if name.startswith("optim."):
            _, i, k = name.split(".", 2)
            if int(i) not in index:
                raise InputError(f"checkpoint holds optimiser state for parameter {i}, which this model lacks")
            state.setdefault(index[int(i)], {})[k] = v
    sd = opt.state_dict()
    sd["state"] = state
    opt.load_state_dict(sd)


@contextmanager
def kept_only_if_used(out: str | Path):
    """Run a training command whose run folder is `out`: if it fails (a refused input, an
    interrupt) before writing anything there, the folders it created for `out` go too."""
    out = Path(out)
    created = [p for p in (out, *out.parents) if not p.exists()]       # deepest first
    try:
        yield
    except BaseException:
        for folder in created:
            try:
                folder.rmdir()
            except OSError:                                             # not empty: keep it and above
                break
        raise


class RunFolder:
    """RUN/ (created if missing): its checkpoint, its weights-only file and its temporaries."""

    def __init__(self, out: str | Path, weights_name: str, main: bool = True):
        self.out = Path(out)
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create run folder {self.out}: {exc.strerror or exc}") from None
        self.checkpoint = self.out / "checkpoint.safetensors"
        self.weights = self.out / weights_name
        self.main = main
        if main:    # temporaries left by a run killed while saving (atomic_output's names)
            for pattern in (".checkpoint.*.safetensors", f".{self.weights.stem}.*.safetensors",
                            ".training_curves.*.png"):
                for stale in self.out.glob(pattern):
                    stale.unlink(missing_ok=True)

    def resume(self, net: torch.nn.Module, optimizer: torch.optim.Optimizer, kind: str, config_type: type,
               check: Callable[[object, dict], None], device: torch.device | str = "cpu") -> int:
        """Load the checkpoint into `net` and `optimizer` and return its step; 0 (and one line
        saying so) when there is none. `check(saved config, meta)` raises `InputError` when
        the checkpoint is not this run's."""
        if not self.checkpoint.is_file():
            if self.main:
                print(f"no checkpoint in {self.out}; starting from step 0")
            return 0
        saved, state, extra, meta = read_checkpoint(self.checkpoint, kind=kind, config_type=config_type)
        check(saved, meta)
        load_state_checked(net, state, str(self.checkpoint))
        restore_optimizer(optimizer, net.parameters(), {k: v.to(device) for k, v in extra.items()})
        return int(meta["step"])

    def save(self, step: int, config, net: torch.nn.Module, kind: str, optimizer: torch.optim.Optimizer,
             options: dict) -> None:
        """The checkpoint (weights, optimiser, step, options), then the weights-only file."""
        meta = {"step": step, "options": options}
        save_checkpoint(self.checkpoint, config, net.state_dict(), kind=kind,
                        extra=optimizer_tensors(optimizer, net.parameters()), meta=meta)
        save_checkpoint(self.weights, config, net.state_dict(), kind=kind, meta=meta)


class RunLog:
    """`log.jsonl` and TensorBoard (`tb/`); `close` draws `training_curves.png` with `plot`."""

    def __init__(self, out: Path, plot: Callable[[Path, Path], object]):
        from torch.utils.tensorboard import SummaryWriter

        self.out, self.plot = Path(out), plot
        self.writer = SummaryWriter(str(self.out / "tb"))
        self.file = open(self.out / "log.jsonl", "a")

    def write(self, rec: dict) -> None:
        """One record {"step", key: number, ...}: `val_*` keys go to TensorBoard as val/*, others as train/*."""
        step = rec["step"]
        for k, v in rec.items():
            if k != "step":
                self.writer.add_scalar(f"val/{k[4:]}" if k.startswith("val_") else f"train/{k}", v, step)
        self.file.write(json.dumps(rec) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.writer.close()
        self.file.close()
        self.plot(self.out / "log.jsonl", self.out / "training_curves.png")


@dataclass
class Loop:
    """One training run's schedule and its hooks, for `fit`.

    forward(step, logging) -> (loss, aux): the step's loss (and anything the hooks want) from
    a batch drawn from the step alone; `logging` tells whether this step is logged.
    metrics(loss, aux, logged) -> dict: called after every applied step, `logged` true on the
    steps that are logged; the keys it returns then start the log record.
    validate() -> dict, or None: `val_*` keys, every `val_every` steps and at the end.
    on_record(rec, aux): after a record is made and before it is written (progress, images).
    all_finite(flag) -> flag: the loss-is-finite flag agreed by every process (DDP)."""

    steps: int
    lr_at: Callable[[int], float]
    grad_clip: float
    forward: Callable[[int, bool], tuple[torch.Tensor, object]]
    metrics: Callable[[torch.Tensor, object, bool], dict]
    log_every: int
    checkpoint_every: int
    save: Callable[[int], None]
    log: RunLog | None = None
    validate: Callable[[], dict] | None = None
    val_every: int = 0
    on_record: Callable[[dict, object], None] | None = None
    all_finite: Callable[[torch.Tensor], torch.Tensor] = field(default=lambda flag: flag)
    main: bool = True
    progress: bool = True
    desc: str = "train"
    postfix: dict[str, str] = field(default_factory=dict)     # progress-bar label -> record key


def fit(loop: Loop, net: torch.nn.Module, optimizer: torch.optim.Optimizer, start: int) -> int:
    """Steps start..loop.steps under the fault rules of this module; returns the last step.
    Only the main process logs and saves. The log is closed (and the curves drawn) at the end,
    on an error and on Ctrl-C."""
    params, buffers = list(net.parameters()), list(net.buffers())
    bar = tqdm(total=loop.steps, initial=start, disable=not (loop.progress and loop.main), desc=loop.desc,
               unit="step")
    step, bad = start, 0
    t_last, step_last = time.perf_counter(), start
    try:
        while step < loop.steps:
            for group in optimizer.param_groups:
                group["lr"] = loop.lr_at(step)
            logging = (step + 1) % loop.log_every == 0 or step + 1 == loop.steps
            kept = [b.detach().clone() for b in buffers]      # a forward pass in training mode moves them
            loss, aux = loop.forward(step, logging)
            optimizer.zero_grad(set_to_none=True)
            if not bool(loop.all_finite(torch.isfinite(loss.detach()).float())):
                with torch.no_grad():
                    for b, k in zip(buffers, kept):
                        b.copy_(k)
                bad += 1
                if loop.main:
                    tqdm.write(f"step {step}: non-finite loss, step skipped ({bad} in a row)")
                if bad >= MAX_BAD_STEPS:
                    raise InputError(f"training stopped: {bad} non-finite losses in a row at step {step}")
                step += 1
                continue
            bad = 0
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, loop.grad_clip)
            optimizer.step()
            step += 1
            bar.update(1)
            rec = loop.metrics(loss, aux, logging)
            if loop.main and logging:
                now = time.perf_counter()
                rec = {"step": step, **rec, "lr": loop.lr_at(step - 1), "grad_norm": float(grad_norm),
                       "sec_per_step": (now - t_last) / (step - step_last)}
                t_last, step_last = now, step
                if loop.validate is not None and (step % loop.val_every == 0 or step == loop.steps):
                    rec.update(loop.validate())
                bar.set_postfix({label: f"{rec[key]:.3f}" for label, key in loop.postfix.items()})
                if loop.on_record is not None:
                    loop.on_record(rec, aux)
                if loop.log is not None:
                    loop.log.write(rec)
            if loop.main and (step % loop.checkpoint_every == 0 or step == loop.steps):
                loop.save(step)
    except KeyboardInterrupt:
        if loop.main:
            loop.save(step)
            print(f"\ninterrupted at step {step}; checkpoint saved, continue with --resume")
        raise
    finally:
        bar.close()
        if loop.log is not None:
            loop.log.close()
    return step


def load_init(net: torch.nn.Module, path: str, kind: str, cfg) -> None:
    """Start from the weights of `path` (a model or checkpoint file of the same stage and
    config: fine-tuning); `InputError` otherwise. The optimiser and the schedule start afresh."""
    from s3tracker.model.checkpoint import load_state_checked, read_checkpoint

    saved, state, _, _ = read_checkpoint(path, kind=kind, config_type=type(cfg))
    if saved != cfg:
        raise InputError(f"--init {path} holds a model of another shape than this run's ({saved} against {cfg})")
    load_state_checked(net, state, path)
