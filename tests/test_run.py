"""The trainers' shared run helper: weight decay groups, optimiser state that does not depend
on the grouping (old checkpoints resume), and the fault rules, for the visibility trainer
here (the coarse trainer's are in test_reliability.py, through the same `fit`)."""

import json

import numpy as np
import pytest
import torch

import s3tracker.train.visibility as visibility
from conftest import texture
from s3tracker.errors import InputError
from s3tracker.model.checkpoint import read_checkpoint
from s3tracker.model.config import get_config
from s3tracker.model.fine import FineConfig, FineNet
from s3tracker.model.network import S3Net
from s3tracker.model.visibility import VisibilityConfig
from s3tracker.train.frames import FrameBank
from s3tracker.train.run import MAX_BAD_STEPS, decay_groups, make_optimizer, optimizer_tensors, restore_optimizer
from s3tracker.train.options import VisibilityOptions
from s3tracker.train.trainer import MAX_BAD_STEPS as TRAINER_MAX_BAD_STEPS
from s3tracker.train.trainer import TrainOptions

P = 16


@pytest.mark.parametrize("net", [S3Net(get_config("small")), FineNet(FineConfig()),
                                 visibility.VisibilityNet(VisibilityConfig(patch_size=P))],
                         ids=["s3net", "fine", "visibility"])
def test_weight_decay_only_on_matrices_and_kernels(net):
    groups = make_optimizer(net, 1e-3, 0.01).param_groups
    assert sum(len(g["params"]) for g in groups) == len(list(net.parameters()))
    for g in groups:
        assert all((p.ndim >= 2) == (g["weight_decay"] == 0.01) for p in g["params"])
    assert {g["weight_decay"] for g in groups} == {0.0, 0.01}
    only_biases = decay_groups([torch.nn.Parameter(torch.zeros(3))], 0.01)
    assert len(only_biases) == 1 and only_biases[0]["weight_decay"] == 0.0     # no empty group


def _adam_steps(net: torch.nn.Module, opt: torch.optim.Optimizer, n: int = 2) -> None:
    for i in range(n):
        opt.zero_grad()
        sum((p * (i + 1 + torch.arange(p.numel()).reshape(p.shape))).sum() for p in net.parameters()).backward()
        opt.step()


def test_an_ungrouped_optimiser_state_restores_into_the_grouped_one():
    """Checkpoints written before the decay groups (one group over net.parameters(), state
    index = parameter position) name the same tensors and land on the same parameters."""
    torch.manual_seed(0)
    net = FineNet(FineConfig(channels=(8, 8, 8, 8, 8), dim=16))
    old = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    _adam_steps(net, old)
    old_format = {f"optim.{i}.{k}": v if torch.is_tensor(v) else torch.tensor(v)
                  for i, state in old.state_dict()["state"].items() for k, v in state.items()}
    assert optimizer_tensors(old, net.parameters()).keys() == old_format.keys()
    new = make_optimizer(net, 1e-3, 1e-4)
    assert len(new.param_groups) == 2
    restore_optimizer(new, net.parameters(), old_format)
    for p in net.parameters():
        for k in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(new.state[p][k], old.state[p][k]), k
    again = optimizer_tensors(new, net.parameters())
    assert again.keys() == old_format.keys() and all(torch.equal(again[k], old_format[k]) for k in again)
    with pytest.raises(InputError, match="parameter 999"):
        restore_optimizer(new, net.parameters(), {"optim.999.exp_avg": torch.zeros(1)})


@pytest.fixture(scope="module")
def bank() -> FrameBank:
    return FrameBank([np.stack([texture(64, 100, 0)[:, t:t + 80] for t in range(6)])])


def _spy_visibility(monkeypatch, bank, nan_steps):
    """The visibility trainer with the patches of `nan_steps` (a set, or None for all) NaN;
    returns ([the net], {step: its state (weights and batch-norm statistics) at the start of that step})."""
    nets, snapshots, calls = [], {}, []
    real = visibility.make_visibility_batch

    class SpyNet(visibility.VisibilityNet):
        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            nets.append(self)

    def batch(*args, **kw):
        step = len(calls)
        calls.append(step)
        snapshots[step] = {k: v.detach().clone() for k, v in nets[-1].state_dict().items()}
        b = real(*args, **kw)
        if nan_steps is None or step in nan_steps:
            b.ref = torch.full_like(b.ref, float("nan"))
        return b

    monkeypatch.setattr(visibility, "VisibilityNet", SpyNet)
    monkeypatch.setattr(visibility, "make_visibility_batch", batch)
    monkeypatch.setattr(FrameBank, "load", classmethod(lambda cls, *a, **k: bank))
    return nets, snapshots


def _opts(tmp_path, steps):
    return visibility.VisibilityOptions(data=[], out=str(tmp_path / "run"), steps=steps, batch_size=8, patch_size=P,
                                        size=(64, 80), warmup=1, checkpoint_every=1, log_every=1, val_every=0,
                                        threads=1, progress=False)


def _equal(a, b) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_visibility_trainer_skips_non_finite_losses(bank, tmp_path, monkeypatch, capsys):
    nets, snaps = _spy_visibility(monkeypatch, bank, nan_steps={1, 2})
    visibility.train_visibility(_opts(tmp_path, 5))
    out = capsys.readouterr().out
    assert "step 1: non-finite loss, step skipped (1 in a row)" in out
    assert "step 2: non-finite loss, step skipped (2 in a row)" in out
    assert not _equal(snaps[0], snaps[1])                             # a good step moves the weights
    assert _equal(snaps[1], snaps[2]) and _equal(snaps[2], snaps[3])  # a NaN step moves nothing, BN stats included
    _, state, extra, _ = read_checkpoint(tmp_path / "run" / "checkpoint.safetensors", "visibility", VisibilityConfig)
    assert all(torch.isfinite(v).all() for v in [*state.values(), *extra.values()])
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 4, 5] and all(np.isfinite(r["loss"]) for r in log)
    assert log[1]["sec_per_step"] > 0


def test_visibility_trainer_stops_after_max_bad_steps(bank, tmp_path, monkeypatch):
    assert MAX_BAD_STEPS == TRAINER_MAX_BAD_STEPS       # one rule for both trainers
    nets, snaps = _spy_visibility(monkeypatch, bank, nan_steps=None)
    with pytest.raises(InputError, match=f"training stopped: {MAX_BAD_STEPS} non-finite losses in a row at step 4"):
        visibility.train_visibility(_opts(tmp_path, 50))
    assert len(snaps) == MAX_BAD_STEPS
    assert _equal(snaps[0], nets[-1].state_dict())                   # the weights never moved
    assert not (tmp_path / "run" / "checkpoint.safetensors").exists()


@pytest.mark.parametrize("options", [TrainOptions, VisibilityOptions], ids=["train", "train-visibility"])
@pytest.mark.parametrize("name, value, message", [
    ("steps", 0, "--steps must be at least 1"),
    ("checkpoint_every", 0, "--checkpoint-every must be at least 1"),
    ("val_every", -1, "--val-every must be non-negative"),
    ("seed", -1, "--seed must be non-negative"),
    ("lr", float("nan"), "--lr must be a positive finite"),
    ("lr", -1.0, "--lr must be a positive finite"),
    ("grad_clip", float("inf"), "--grad-clip must be a positive finite"),
    ("weight_decay", -1.0, "--weight-decay must be a non-negative finite"),
    ("val_clips", 101, "--val-clips must be at most")])
def test_both_trainers_refuse_the_same_options(options, name, value, message):
    """One set of rules (RunOptions.check) for what both trainers take."""
    options(data=[], out="run").check()
    with pytest.raises(InputError, match=message):
        options(data=[], out="run", **{name: value}).check()
