"""benchmarks/instrument_points.py: the committed labels, the scores, the sheets."""

import json

import numpy as np
import pytest

from conftest import load_benchmark

inst = load_benchmark("instrument_points")


def test_the_committed_labels_hold_ten_points_every_ten_frames():
    points = inst.load_labels()
    assert len(points) >= 10 and len({p.id for p in points}) == len(points)
    for p in points:
        assert p.state[0] == "v" and p.frames[0] == 0
        assert set(np.diff(p.frames[:-1])) == {10} and p.frames[-1] - p.frames[-2] <= 10
        assert np.isfinite(p.xy[p.state == "v"]).all() and np.isnan(p.xy[p.state != "v"]).all()
    states = np.concatenate([p.state for p in points])
    assert (states == "o").sum() >= 10 and (states == "v").sum() >= 100


def _point(states, xy):
    xy = np.array([v if v is not None else [np.nan, np.nan] for v in xy], float)
    return inst.InstrumentPoint("p", "endonerf_pulling", np.arange(0, 10 * len(states), 10), xy, np.array(states))


def test_scores_count_positions_after_the_query_and_flags_on_every_judged_frame():
    p = _point(["v", "v", "o", "?", "v"], [[10, 10], [20, 10], None, None, [30, 10]])
    tracks = np.zeros((41, 1, 2))
    tracks[10, 0], tracks[40, 0] = [21, 10], [30, 20]          # 1 px and 10 px off, at width 640
    visible = np.ones((41, 1), bool)
    visible[20, 0] = False                                     # the occluded frame called hidden
    visible[40, 0] = False                                     # a visible one called hidden
    dist, agree, labels = inst.point_scores([p], tracks, visible, 640)
    np.testing.assert_allclose(dist, [2.0, 20.0])              # 1280-scale px
    assert agree.tolist() == [True, True, False] and labels.tolist() == ["v", "o", "v"]
    s = inst.summary(dist, agree, labels)
    assert s["delta_avg"] == pytest.approx((0.5 * 3 + 1 + 1) / 5)     # 2 px within every tau, 20 px from 32 on
    assert s["oa"] == pytest.approx(2 / 3) and s["visible_called_visible"] == 0.5
    assert s["occluded_called_hidden"] == 1.0


def test_malformed_labels_are_one_input_error(tmp_path):
    bad = tmp_path / "labels.json"
    bad.write_text(json.dumps({"points": [{"id": "a", "clip": "endonerf_pulling", "labels": {"0": "o"}}]}))
    with pytest.raises(inst.InputError, match="no position at its first frame"):
        inst.load_labels(bad)
    assert inst.main(["--labels", str(tmp_path / "absent.json")]) == 2


def test_score_and_sheet_end_to_end_on_a_shared_clip(shared_data, tmp_path, capsys):
    out = tmp_path / "out"
    assert inst.main(["--clips", "endonerf_pulling", "--trackers", "zero", "lk", "--grid", "0",
                      "--data", str(shared_data), "--out", str(out)]) == 0
    report = json.loads((out / "instrument_points_grid0.json").read_text())["trackers"]
    assert set(report) == {"zero", "lk"} and set(report["lk"]) == {"all", "endonerf_pulling"}
    zero = report["zero"]["all"]
    assert zero["oa"] < 1 and zero["occluded_called_hidden"] == 0.0           # zero calls everything visible
    assert report["lk"]["all"]["delta_avg"] > zero["delta_avg"]
    assert "lk" in capsys.readouterr().out
    assert inst.main(["sheet", "--clips", "endonerf_pulling", "--data", str(shared_data), "--out", str(out)]) == 0
    assert len(list((out / "sheets").glob("*.png"))) == 3
