"""SurgT scoring (`s3tracker.eval.surgt`, `evaluate` on SurgT cases): the truth and the
errors on hand-computed cases, and a generated stereo clip written as a SurgT case and
evaluated end to end."""

import json

import numpy as np
import pytest

from s3tracker.cli import main
from s3tracker.data.surgt import read_surgt, read_surgt_calibration, write_case_from_stereo_clip
from s3tracker.data.synthetic import make_dataset
from s3tracker.errors import InputError
from s3tracker.eval.evaluate import evaluate
from s3tracker.eval.surgt import case_errors, find_surgt_cases, surgt_summary, surgt_truth
from test_surgt import VH, VW, make_case


def _truth(tmp_path):
    case = read_surgt(make_case(tmp_path / "case"))
    rect = read_surgt_calibration(case.case_dir / "calibration.yaml").rectification(VW, VH)
    return surgt_truth(case, rect)


def test_truth_by_hand(tmp_path):
    truth = _truth(tmp_path)
    # keypoint 0: frame 0 is its query (box [1, 2, 10, 6]: centre 6, 5); frame 1 is difficult,
    # frame 2 hidden, so frames 3 and 4 are scored. Keypoint 1 is the same list reversed.
    np.testing.assert_allclose(truth.queries, [[0, 6, 5], [0, 9, 7]])
    assert truth.scored.tolist() == [[False, False], [False, True], [False, False], [True, False], [True, True]]
    # frame 3 of keypoint 0: left centre (8, 7), right (6, 7): disparity 2 px, f 30 px, baseline
    # 4 mm -> Z = 60 mm, X = (8 - 16) 60 / 30 = -16, Y = (7 - 12) 60 / 30 = -10
    np.testing.assert_allclose(truth.points_3d[3, 0], [-16, -10, 60], atol=1e-9)
    np.testing.assert_allclose(truth.centres[3, 0], [8, 7])


def test_errors_and_summary_by_hand(tmp_path):
    truth = _truth(tmp_path)
    tracks = np.nan_to_num(truth.centres).copy()
    tracks[3, 0] += [3, 4]                                   # 5 px off on one scored frame
    pts = np.nan_to_num(truth.points_3d).copy()
    pts[3, 0, 2] += 3.0                                      # 3 mm deep
    pts[4, 1] = np.nan                                       # no 3-D position: a miss
    e2, e3 = case_errors(truth, tracks, pts)
    assert sorted(e2.tolist()) == [0.0, 0.0, 0.0, 5.0]
    assert np.isnan(e3).sum() == 1 and sorted(e3[np.isfinite(e3)].tolist()) == [0.0, 0.0, 3.0]
    s = surgt_summary([e2], [e3], [640])                     # 640 px wide: errors count double at 1280
    assert s["n_scored"] == 4 and s["error_2d_px"]["mean"] == pytest.approx(1.25)
    assert s["acc_2d"]["4"] == 0.75 and s["acc_2d"]["16"] == 1.0
    assert s["acc_3d"]["2"] == 0.5 and s["acc_3d"]["4"] == 0.75 and s["acc_3d"]["32"] == 0.75
    assert s["coverage_3d"] == 0.75 and s["error_3d_mm"]["mean"] == pytest.approx(1.0)
    assert "acc_3d" not in surgt_summary([e2], None, [640])


def test_a_case_never_scored_is_refused(tmp_path):
    case = read_surgt(make_case(tmp_path / "c", gt=False))
    rect = read_surgt_calibration(case.case_dir / "calibration.yaml").rectification(VW, VH)
    with pytest.raises(InputError, match="no SurgT ground truth"):
        surgt_truth(case, rect)


@pytest.fixture(scope="module")
def surgt_case(tmp_path_factory):
    root = tmp_path_factory.mktemp("surgt")
    seq = make_dataset(root / "stir", clips=1, frames=10, width=160, height=128, seed=1000, points=6,
                       progress=False, stereo=True)[0]
    return write_case_from_stereo_clip(seq, root / "cases" / "case_1")


def test_generated_case_round_trips_its_truth(surgt_case):
    case = read_surgt(surgt_case)
    assert case.view_width == 160 and len(case.keypoints) == 6 and case.num_frames == 10
    assert find_surgt_cases(surgt_case.parent) == [surgt_case]


def test_evaluate_surgt_ranks_a_tracker_above_zero_motion(surgt_case, tmp_path):
    zero = evaluate(surgt_case.parent, "zero", tmp_path / "zero.json", progress=False, three_d=True,
                    disparity="sgbm")
    lk = evaluate(surgt_case.parent, "lk", tmp_path / "lk.json", progress=False, three_d=True, disparity="sgbm")
    assert lk["protocol"] == "surgt" and lk["n_cases"] == 1
    assert lk["surgt"]["error_2d_px"]["mean"] < zero["surgt"]["error_2d_px"]["mean"]
    assert 0 < lk["surgt"]["coverage_3d"] <= 1 and np.isfinite(lk["surgt"]["error_3d_mm"]["mean"])
    saved = json.loads((tmp_path / "lk.json").read_text())
    assert saved["surgt"]["n_scored"] == lk["surgt"]["n_scored"] > 0


def test_cli_evaluates_a_surgt_case_in_2d(surgt_case, tmp_path, capsys):
    assert main(["evaluate", str(surgt_case), "--tracker", "lk", "--json", str(tmp_path / "e.json")]) == 0
    assert "SurgT 2-D error" in capsys.readouterr().out
    assert "acc_3d" not in json.loads((tmp_path / "e.json").read_text())["surgt"]
