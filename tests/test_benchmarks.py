"""The benchmark scripts end to end, at tiny sizes: latency.py, settings_speed.py and tune_visibility.py."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import HANG_S, load_benchmark

LATENCY = Path(__file__).resolve().parents[1] / "benchmarks" / "latency.py"


def test_latency_json_rows(tmp_path: Path):
    out = tmp_path / "latency.json"
    proc = subprocess.run(
        [sys.executable, str(LATENCY), "--size", "160x128", "--frames", "8", "--warmup", "2",
         "--trackers", "lk", "dis", "--threads", "1", "--json", str(out)],
        capture_output=True, text=True, timeout=HANG_S)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "| lk | cpu | 160x128 | 32 |" in proc.stdout          # the Markdown table
    report = json.loads(out.read_text())
    assert report["machine"]["cpu"] and report["machine"]["logical_cpus"] >= 1
    rows = report["rows"]
    # lk on the 32 points and on the 30 x 30 grid, dis on the points only
    assert [(r["tracker"], r["points"]) for r in rows] == [("lk", 32), ("lk", 900), ("dis", 32)]
    for r in rows:
        assert not r["error"]
        for key in ("median_ms", "p95_ms", "p99_ms", "stir_ms", "fps", "peak_rss_mb", "ratio_to_lk", "stir_ratio_to_lk",
                    "resolution", "device"):
            assert key in r, key
        assert r["resolution"] == "160x128" and r["device"] == "cpu" and r["precision"] == "fp32"
        assert r["median_ms"] > 0 and r["p95_ms"] >= r["median_ms"]
        assert math.isclose(r["fps"], 1000.0 / r["median_ms"])
        assert r["timed_frames"] == 6 and len(r["latency_ms"]) == 8
        assert 0 < r["peak_rss_mb"] < 4096
    lk32, lk900, dis = rows
    assert lk32["ratio_to_lk"] == 1.0 and lk900["ratio_to_lk"] == 1.0
    assert math.isclose(dis["ratio_to_lk"], dis["median_ms"] / lk32["median_ms"])
    assert math.isclose(dis["stir_ratio_to_lk"], (dis["p99_ms"] + dis["p95_ms"] + dis["mean_ms"]) / 3 / lk32["median_ms"])
    # ground truth exists for the clip's query points, not for the grid
    assert lk32["mean_err_px"] is not None and lk32["mean_err_px"] >= 0 and lk900["mean_err_px"] is None


@pytest.mark.slow
def test_tune_visibility_prints_every_setting():
    tune = LATENCY.with_name("tune_visibility.py")
    proc = subprocess.run([sys.executable, str(tune), "--clips", "1", "--frames", "5", "--points", "6",
                           "--size", "160x128"], capture_output=True, text=True, timeout=HANG_S)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| ") and not line.startswith("| setting")]
    labels = [line.split(" | ")[0][2:] for line in rows]
    expected = [label for label, _, _ in load_benchmark("tune_visibility").SETTINGS]
    assert labels[:3] == ["lk", "s3-novis", "s3 (defaults)"] and labels == expected
    for line in rows:                 # OA, AJ, delta_avg and STIR delta_avg are fractions
        values = [float(v) for v in line.strip("| ").split(" | ")[1:5]]
        assert all(0.0 <= v <= 1.0 for v in values), line


def test_tune_visibility_runs_only_the_rows_asked_for_on_the_seeds_asked_for():
    tune = LATENCY.with_name("tune_visibility.py")
    base = [sys.executable, str(tune), "--clips", "1", "--frames", "4", "--points", "4", "--size", "96x80"]
    proc = subprocess.run(base + ["--first", "906", "--only", "lk"], capture_output=True, text=True, timeout=HANG_S)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "seeds 906-906" in proc.stdout
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| ") and not line.startswith("| setting")]
    assert [line.split(" | ")[0] for line in rows] == ["| lk"]
    proc = subprocess.run(base + ["--only", "lk", "--without", "specular", "smoke"], capture_output=True, text=True,
                          timeout=HANG_S)
    assert proc.returncode == 0 and "without: specular, smoke" in proc.stdout, proc.stdout + proc.stderr
    for bad in (["--only", "no such row"], ["--first", "999", "--clips", "2"], ["--without", "rain"]):
        proc = subprocess.run(base + bad, capture_output=True, text=True, timeout=HANG_S)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_every_sweep_row_is_a_valid_tracker_setting():
    tune = load_benchmark("tune_visibility")
    for sweep, rows in tune.SWEEPS.items():
        labels = [label for label, _, _ in rows]
        assert len(labels) == len(set(labels)), sweep
        for _, name, options in rows:         # a typo or an idle option is refused here, not mid-sweep
            assert tune.build(name, options).name == name


def test_latency_takes_s3_options_and_refuses_bad_ones_in_one_line(tmp_path: Path):
    out = tmp_path / "latency.json"
    base = [sys.executable, str(LATENCY), "--size", "160x128", "--frames", "4", "--warmup", "1", "--grid", "0",
            "--points", "4", "--threads", "1"]
    proc = subprocess.run(base + ["--trackers", "s3", "--s3-options", "own_track=false", "--json", str(out)],
                          capture_output=True, text=True, timeout=HANG_S)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "s3 options own_track=false" in proc.stdout
    report = json.loads(out.read_text())
    assert report["s3_options"] == {"own_track": False} and not report["rows"][0]["error"]
    for bad in ("no_such_option=1", "own_cycle=1"):          # unknown; one that does nothing with own_track off
        proc = subprocess.run(base + ["--trackers", "lk", "--s3-options", bad, "own_track=false"],
                              capture_output=True, text=True, timeout=HANG_S)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: "), proc.stderr


def test_latency_stereo_with_fewer_frames_than_the_warm_up_times_every_frame():
    proc = subprocess.run([sys.executable, str(LATENCY), "--stereo", "--size", "160x128", "--frames", "3",
                           "--warmup", "5", "--points", "4", "--threads", "1"],
                          capture_output=True, text=True, timeout=HANG_S)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| s3 + ")]
    assert len(rows) == 2 and "nan" not in " ".join(rows)


def test_live_ratios_are_against_lk_of_the_same_run():
    live = load_benchmark("live")
    s3 = {"tracker": "s3", "s3tracker_latency_ms": {"median": 200.0}, "result_rate_hz": 5.0}
    rows = [{"tracker": "lk", "s3tracker_latency_ms": {"median": 4.0}, "result_rate_hz": 30.0}, s3]
    live.add_ratios(rows)
    assert s3["latency_ratio_to_lk"] == 50.0 and math.isclose(s3["rate_ratio_to_lk"], 5.0 / 30.0)
    live.add_ratios([s3])                                          # no lk in the run: no ratio
    assert s3["latency_ratio_to_lk"] is None and s3["rate_ratio_to_lk"] is None


SETTINGS_SPEED = LATENCY.with_name("settings_speed.py")


def test_settings_speed_steps_each_variant_and_refuses_bad_ones_in_one_line(tmp_path: Path):
    out = tmp_path / "speed.json"
    base = [sys.executable, str(SETTINGS_SPEED), "--size", "160x128", "--frames", "4", "--warmup", "1", "--points", "4"]
    proc = subprocess.run(base + ["--variant", "plain", "--variant", "alone:support_grid=0,own_track=false",
                                  "--json", str(out)], capture_output=True, text=True, timeout=HANG_S)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "| plain | defaults |" in proc.stdout and "| alone | support_grid=0, own_track=False |" in proc.stdout
    variants = json.loads(out.read_text())["variants"]
    assert [v["name"] for v in variants] == ["plain", "alone"]
    assert variants[1]["options"] == {"support_grid": 0, "own_track": False}
    assert all(v["p95"] >= v["median"] > 0 for v in variants)
    for bad in ("x:no_such_option=1", ":own_track=false"):
        proc = subprocess.run(base + ["--variant", bad], capture_output=True, text=True, timeout=HANG_S)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: "), proc.stderr


def test_settings_speed_statistics():
    stats = load_benchmark("settings_speed").stats
    s = stats(np.arange(1.0, 101.0))
    assert s["median"] == 50.5 and s["mean"] == 50.5
    assert math.isclose(s["stir_score"], (s["p99"] + s["p95"] + s["mean"]) / 3)
