"""The trainer: a run, resume step for step, DDP with two CPU processes, the CLI."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conftest import HANG_S
from s3tracker.cli import main
from s3tracker.errors import InputError
from s3tracker.model.checkpoint import read_checkpoint
from s3tracker.train.trainer import TrainOptions, train


def _opts(video: Path, out: Path, steps: int, **kw) -> TrainOptions:
    return TrainOptions(data=[str(video)], out=str(out), config="small", steps=steps, batch_size=2, size=(64, 80),
                        warmup=2, checkpoint_every=2, log_every=1, val_every=0, progress=False, device="cpu", **kw)


@pytest.mark.slow
def test_resume_matches_an_uninterrupted_run(moving_video, tmp_path):
    train(_opts(moving_video, tmp_path / "full", 4))
    train(_opts(moving_video, tmp_path / "split", 2))
    train(_opts(moving_video, tmp_path / "split", 4, resume=True))
    _, a, _, meta_a = read_checkpoint(tmp_path / "full" / "checkpoint.safetensors")
    _, b, _, meta_b = read_checkpoint(tmp_path / "split" / "checkpoint.safetensors")
    assert meta_a["step"] == meta_b["step"] == 4
    for k in a:
        assert torch.equal(a[k], b[k]), k
    log = (tmp_path / "full" / "log.jsonl").read_text().splitlines()
    assert len(log) == 4 and '"cycle_acc"' in log[0]
    assert (tmp_path / "full" / "training_curves.png").stat().st_size > 0
    assert any((tmp_path / "full" / "tb").iterdir())


def test_cli_train_and_refused_inputs(moving_video, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "--data", str(moving_video), "--out", str(out), "--steps", "1", "--batch-size", "1",
               "--size", "80x64", "--val-every", "0", "--device", "cpu"])
    assert rc == 0 and (out / "model.safetensors").is_file()
    rc = main(["train", "--data", str(tmp_path / "nothing.mp4"), "--out", str(out), "--steps", "1"])
    assert rc == 2 and "no such training data" in capsys.readouterr().err
    # a run of another size cannot resume this one
    rc = main(["train", "--data", str(moving_video), "--out", str(out), "--steps", "2", "--size", "96x64",
               "--val-every", "0", "--resume", "--device", "cpu"])
    assert rc == 2 and "this run asks for" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--data", str(moving_video), "--out", str(tmp_path / "other"), "--stage", "fine",
              "--highlights", "1.5"])
    assert exit_.value.code == 2 and "must be a probability" in capsys.readouterr().err
    assert not (tmp_path / "other").exists()


@pytest.mark.slow
def test_ddp_two_cpu_processes(moving_video, tmp_path):
    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent)) or shutil.which("torchrun")
    if torchrun is None:
        pytest.skip("torchrun is not installed")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [torchrun, "--nproc_per_node=2", "--master_port=29517", "-m", "s3tracker", "train",
           "--data", str(moving_video), "--out", str(tmp_path / "ddp"), "--steps", "2", "--batch-size", "1",
           "--size", "80x64", "--val-every", "0", "--checkpoint-every", "1", "--device", "cpu"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=HANG_S, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    _, _, _, meta = read_checkpoint(tmp_path / "ddp" / "checkpoint.safetensors")
    assert meta["step"] == 2


@pytest.mark.parametrize("name, value, message", [("steps", 0, "--steps must be at least 1"),
                                                  ("lr", float("nan"), "--lr must be a positive finite"),
                                                  ("weight_decay", -1.0, "--weight-decay"),
                                                  ("val_clips", 101, r"the validation seeds 900-999"),
                                                  ("highlights", 0.5, "--highlights applies to --stage fine"),
                                                  ("instruments", 0.5, "--instruments applies to --stage fine")])
def test_options_are_checked_before_anything_is_written(tmp_path, name, value, message):
    with pytest.raises(InputError, match=message):
        train(TrainOptions(data=[], out=str(tmp_path / "run"), device="cpu", **{name: value}))
    assert not (tmp_path / "run").exists()
