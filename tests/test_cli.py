"""The command line: track, evaluate, make-data, and bad input (one line, exit 2, no output)."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import HANG_S
from s3tracker.cli import main


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "s3tracker", *args], capture_output=True, text=True, timeout=HANG_S)


def test_track_writes_npz_and_overlay(moving_video, tmp_path):
    q = tmp_path / "q.csv"
    q.write_text("t,x,y\n0,40,40\n3,50.5,30\n")
    out, ov = tmp_path / "t.npz", tmp_path / "o.mp4"
    assert main(["track", str(moving_video), "--queries", str(q), "--output", str(out), "--overlay", str(ov),
                 "--tracker", "lk"]) == 0
    with np.load(out) as z:
        assert z["tracks"].dtype == np.float32 and z["tracks"].shape == (12, 2, 2)
        assert z["visible"].dtype == bool and z["visible"].shape == (12, 2)
        assert z["queries"].shape == (2, 3) and z["latency_ms"].shape == (12,)
        assert not z["visible"][:3, 1].any() and z["visible"][3, 1]
        assert z["visible_prob"].dtype == np.float32 and np.array_equal(z["visible_prob"], z["visible"])
        # the texture moves 1.5 px per frame to the right
        assert abs(z["tracks"][-1, 0, 0] - (40 + 1.5 * 11)) < 1.0
    assert ov.stat().st_size > 0


@pytest.mark.parametrize("case, message", [
    ("missing-video", "no such video"),
    ("corrupt-video", "cannot decode video"),
    ("empty-queries", "empty"),
    ("bad-header", "header"),
    ("outside", "outside"),
    ("past-end", "frame"),
    ("unknown-tracker", "unknown tracker"),
    ("bad-checkpoint", "checkpoint"),
    ("no-output-folder", "output folder does not exist"),
])
def test_bad_input_is_one_line_exit_2_and_no_output(case, message, moving_video, tmp_path):
    video, q = str(moving_video), tmp_path / "q.csv"
    q.write_text("t,x,y\n0,10,10\n")
    out = tmp_path / "out.npz"
    out.write_bytes(b"previous result")            # must survive a failed run
    extra = ["--tracker", "lk"]
    if case == "missing-video":
        video = str(tmp_path / "nope.mp4")
    elif case == "corrupt-video":
        (tmp_path / "bad.mp4").write_bytes(b"\x00\x01garbage" * 100)
        video = str(tmp_path / "bad.mp4")
    elif case == "empty-queries":
        q.write_text("")
    elif case == "bad-header":
        q.write_text("frame,x,y\n0,1,1\n")
    elif case == "outside":
        q.write_text("t,x,y\n0,500,10\n")
    elif case == "past-end":
        q.write_text("t,x,y\n99,10,10\n")
    elif case == "unknown-tracker":
        extra = ["--tracker", "raft"]
    elif case == "bad-checkpoint":
        (tmp_path / "w.safetensors").write_bytes(b"nonsense")
        extra = ["--tracker", "s3", "--checkpoint", str(tmp_path / "w.safetensors")]
    elif case == "no-output-folder":
        out = tmp_path / "missing" / "out.npz"
    proc = _run("track", video, "--queries", str(q), "--output", str(out), *extra)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("s3tracker: error:") and message in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    if case != "no-output-folder":
        assert out.read_bytes() == b"previous result"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]     # no temporary left


def test_evaluate_zero_equals_the_control(tmp_path):
    from s3tracker.data.synthetic import make_dataset

    make_dataset(tmp_path / "ds", clips=2, frames=6, width=160, height=128, seed=1000, points=12, progress=False)
    js = tmp_path / "zero.json"
    assert main(["evaluate", str(tmp_path / "ds"), "--tracker", "zero", "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["stir"] == res["stir_control"]
    assert res["tapvid"]["occlusion_accuracy"] is not None
    pos = json.loads((tmp_path / "zero_positions.json").read_text())
    assert len(pos) == 2 and all(len(v) > 0 for v in pos.values())
    js2 = tmp_path / "lk.json"
    assert main(["evaluate", str(tmp_path / "ds"), "--tracker", "lk", "--json", str(js2)]) == 0
    assert json.loads(js2.read_text())["stir"]["delta_avg"] >= res["stir"]["delta_avg"]


def test_help_on_every_subcommand():
    for sub in ("track", "evaluate", "make-data", "train", "train-visibility"):
        proc = _run(sub, "--help")
        assert proc.returncode == 0 and "usage" in proc.stdout


def _modules_after(code: str) -> set[str]:
    """The modules a fresh interpreter has loaded after running `code`."""
    proc = subprocess.run([sys.executable, "-c", code + "\nimport sys; print('\\nmodules:', *sorted(sys.modules))"],
                          capture_output=True, text=True, timeout=HANG_S)
    assert proc.returncode == 0, proc.stderr
    return set(proc.stdout.rsplit("\nmodules:", 1)[1].split())


def test_help_and_lk_tracking_do_not_import_torch(moving_video, tmp_path):
    loaded = _modules_after("from s3tracker.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass")
    assert "s3tracker.cli" in loaded and "torch" not in loaded
    out = tmp_path / "t.npz"
    loaded = _modules_after(f"from s3tracker.cli import main\nassert main(['track', {str(moving_video)!r}, '--grid', "
                            f"'2', '--tracker', 'lk', '--output', {str(out)!r}]) == 0")
    assert out.is_file() and "s3tracker.tracking.classical" in loaded and "torch" not in loaded


def test_no_module_below_the_cli_imports_it():
    """The package is a pure API under a thin CLI: only `__main__` imports `s3tracker.cli`."""
    import s3tracker

    package = Path(s3tracker.__file__).parent
    offenders = []
    for path in package.rglob("*.py"):
        if path.name == "__main__.py" or path == package / "cli.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            offenders += [f"{path.relative_to(package)}: {n}" for n in names if n.startswith("s3tracker.cli")]
    assert not offenders, offenders


def test_make_data_warns_once_when_its_seeds_cross_a_range(tmp_path):
    proc = _run("make-data", str(tmp_path / "d"), "--clips", "2", "--frames", "2", "--size", "64x64",
                "--seed", "899", "--points", "2")
    assert proc.returncode == 0, proc.stderr
    warned = [line for line in proc.stderr.replace("\r", "\n").splitlines() if "warning" in line]
    assert len(warned) == 1 and warned[0].startswith("s3tracker: warning: seeds 899-900 cross from the training "
                                                     "into the validation seeds"), proc.stderr
    proc = _run("make-data", str(tmp_path / "e"), "--clips", "2", "--frames", "2", "--size", "64x64",
                "--seed", "898", "--points", "2")
    assert proc.returncode == 0 and "warning" not in proc.stderr, proc.stderr


def test_track_takes_tracker_options_and_refuses_bad_ones(moving_video, tmp_path, capsys):
    out = tmp_path / "t.npz"
    args = ["track", str(moving_video), "--grid", "2", "--tracker", "lk", "--output", str(out)]
    assert main(args + ["--option", "win_size=9"]) == 0 and out.is_file()
    out.unlink()
    for bad in (["--option", "no_such_key=1"], ["--option", "win_size"]):
        assert main(args + bad) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("s3tracker: error:"), err
        assert not out.exists()


def test_s3_options_from_the_command_line_are_checked(moving_video, tmp_path, capsys):
    out = tmp_path / "t.npz"
    args = ["track", str(moving_video), "--grid", "2", "--output", str(out)]
    for bad, said in ((["--option", "appearance_lag=-1"], "appearance_lag"),
                      (["--option", "cycle_override=maybe"], "cycle_override must be bool")):
        assert main(args + bad) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and said in err[0], err
        assert not out.exists()


def test_training_help_shows_the_defaults(capsys):
    for sub, shown in (("train", ["(default: 2000)", "(default: 8)", "(default: 0.0004)"]),
                       ("train-visibility", ["(default: 3000)", "(default: 64)"]),
                       ("make-data", ["(default: 8)", "(default: 48)"])):
        with pytest.raises(SystemExit):
            main([sub, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert all(s in text for s in shown), (sub, text)
        assert "(default: None)" not in text and "(default: False)" not in text


def test_track_and_evaluate_help_name_every_tracker_and_what_track_requires(capsys):
    from s3tracker.tracking import tracker_names

    for sub in ("track", "evaluate"):
        with pytest.raises(SystemExit):
            main([sub, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert all(name in text for name in tracker_names()) and "(default: s3)" in text, sub
    with pytest.raises(SystemExit):
        main(["track", "--help"])
    usage = capsys.readouterr().out.splitlines()[0]
    assert "(--output NPZ | --jsonl PATH)" in usage and "(--queries CSV | --grid N)" in usage


@pytest.mark.parametrize("command", ["train", "train-visibility"])
def test_a_refused_training_run_leaves_no_empty_run_folder(command, tmp_path, capsys):
    empty = tmp_path / "no_videos"
    empty.mkdir()
    out = tmp_path / "runs" / "mine"
    assert main([command, "--data", str(empty), "--out", str(out), "--steps", "1"]) == 2
    assert "no video found" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()                       # neither it nor the parent it made
    kept = tmp_path / "existing"
    kept.mkdir()
    assert main([command, "--data", str(empty), "--out", str(kept), "--steps", "1"]) == 2
    assert kept.is_dir()                                          # a folder that was there stays


def test_every_option_of_every_command_has_a_help_line_that_shows_its_default():
    import argparse

    from s3tracker.cli import _Defaults, build_parser

    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    for name, parser in commands.items():
        assert parser.formatter_class is _Defaults, name
        bare = [a.dest for a in parser._actions if not a.help and not isinstance(a, argparse._HelpAction)]
        assert not bare, (name, bare)
