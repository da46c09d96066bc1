"""benchmarks/visibility_audit.py: the frames judged, the sheets, the scores, the committed labels."""

import json

import numpy as np
import pytest

from conftest import load_benchmark

audit = load_benchmark("visibility_audit")


def test_audit_frames_are_the_middle_three_quarters_and_the_end():
    assert audit.audit_frames(63) == [31, 46, 62]
    assert audit.audit_frames(156) == [78, 116, 155]
    assert audit.audit_frames(10) == [4, 7, 9]
    assert all(t > 0 for t in audit.audit_frames(3))          # never the query frame


def test_score_cells_counts_each_kind_of_error():
    labels = ["v", "v", "v", "v", "o", "o", "l", "l"]
    called = [True, True, True, False, True, False, True, False]
    r = audit.score_cells(labels, called)
    assert (r["cells"], r["visible"], r["occluded"], r["lost"]) == (8, 4, 2, 2)
    assert r["false_hidden"] == 0.25 and r["false_visible"] == 0.5
    assert r["oa"] == pytest.approx(4 / 6) and r["lost_share"] == 0.25 and r["lost_called_visible"] == 0.5
    empty = audit.score_cells(["v"], [True])
    assert empty["false_visible"] is None and empty["oa"] == 1.0


def test_a_sheet_shows_both_patches_centred_on_the_point():
    frame0 = np.zeros((100, 120, 3), np.uint8)
    frame = np.zeros_like(frame0)
    frame0[40, 30] = (255, 0, 0)                    # the query pixel, red
    frame[70, 90] = (0, 0, 255)                     # where the point is reported now, blue
    queries = np.array([[0, 30.0, 40.0]])
    sheet = audit.render_sheet(frame0, frame, queries, np.array([[90.0, 70.0]]), [0], "title", cols=1)
    c, top = audit.CELL_PX // 2, 30 + 18
    left, right = sheet[top:top + audit.CELL_PX, 4:4 + audit.CELL_PX], \
        sheet[top:top + audit.CELL_PX, 8 + audit.CELL_PX:8 + 2 * audit.CELL_PX]
    assert left[c, c, 0] > 200 and left[c, c, 2] < 50          # the ring leaves the centre pixel as it is
    assert right[c, c, 2] > 200 and right[c, c, 0] < 50
    assert left[2, 2].max() == 0                               # past the frame's edge: black


def test_a_position_that_moved_is_not_scored():
    cells = {"clip": {"5": {"0": {"xy": [10.0, 10.0], "label": "v"}}}}
    assert not audit._moved(cells, "clip", 5, 0, np.array([11.0, 11.0]), 640)
    assert audit._moved(cells, "clip", 5, 0, np.array([14.0, 10.0]), 640)
    assert audit._moved(cells, "clip", 5, 0, np.array([14.0, 10.0]), 320) is True
    assert audit._moved(cells, "clip", 6, 0, np.array([10.0, 10.0]), 640)       # never judged


def test_the_committed_labels_are_complete_and_on_the_audit_frames():
    doc = json.loads(audit.LABELS["audit"].read_text())
    assert doc["how"] and doc["tracker"]
    labels = [c["label"] for frames in doc["cells"].values() for pts in frames.values() for c in pts.values()]
    assert len(labels) >= 300 and set(labels) <= set(audit.LABEL_NAMES)
    assert sum(lab != "?" for lab in labels) >= 300
    assert set(doc["cells"]) == set(audit.CLIPS)
    lengths = {"endonerf_pulling": 63, "endonerf_cutting": 156, "laparoscopy_abdomen": 150, "surgt_left": 10}
    for clip, frames in doc["cells"].items():
        assert sorted(int(t) for t in frames) == audit.audit_frames(lengths[clip])
        for pts in frames.values():
            assert all(len(c["xy"]) == 2 for c in pts.values())
    assert doc["counts"] == audit.label_counts(doc["cells"])


def test_score_end_to_end_on_a_shared_clip(shared_data, tmp_path, capsys):
    out = tmp_path / "scores.json"
    assert audit.main(["score", "--clips", "surgt_left", "--trackers", "lk", "--data", str(shared_data),
                       "--json", str(out)]) == 0
    report = json.loads(out.read_text())["lk"]
    assert set(report) == {"surgt_left", "all"}
    r = report["all"]
    assert r["cells"] + r["moved"] == 96                       # 32 points judged on 3 frames
    assert "| lk | surgt_left |" in capsys.readouterr().out


def test_a_missing_clip_is_one_line_exit_2(tmp_path, capsys):
    assert audit.main(["score", "--clips", "surgt_left", "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing" in err[0]


def test_a_cell_judged_at_several_positions_answers_for_the_nearest(tmp_path, capsys):
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps({"cells": {"clip": {"5": {"0": {"xy": [10.0, 10.0], "label": "v"}}}}}))
    cells = audit._read_labels(labels)
    assert audit._judged(cells, "clip", 5, 0, np.array([30.0, 10.0]), 640) is None
    judged = tmp_path / "judged.json"
    judged.write_text(json.dumps({"clip": {"5": {"0": {"xy": [30.0, 10.0], "label": "o"}}}}))
    assert audit.main(["merge", str(judged), "--labels", str(labels)]) == 0
    cells = audit._read_labels(labels)
    assert audit._judged(cells, "clip", 5, 0, np.array([30.5, 10.0]), 640) == "o"
    assert audit._judged(cells, "clip", 5, 0, np.array([10.5, 10.0]), 640) == "v"
    assert json.loads(labels.read_text())["counts"] == {"v": 1, "o": 1, "l": 0, "?": 0}
    judged.write_text(json.dumps({"clip": {"5": {"0": {"xy": [50.0, 10.0], "label": ""}}}}))
    assert audit.main(["merge", str(judged), "--labels", str(labels)]) == 2     # a cell left unjudged
    assert "not one of" in capsys.readouterr().err


def test_the_round_trip_split_judges_every_fourth_query_on_the_round_trips_own_frames(shared_data):
    clip = audit.judged_clip("surgt_left", "roundtrip", 6, shared_data)
    steps = len(clip.frames) - 1
    assert clip.fov is None and steps == 18                      # 10 clip frames, there and back
    assert clip.judged_frames == [2, 5, 9, 13, 16]              # round(f * 18) for f in ROUNDTRIP_FRACTIONS
    assert clip.points == list(range(0, len(clip.queries), audit.ROUNDTRIP_EVERY))
    assert (clip.queries[:, 0] == 0).all()


def test_the_committed_round_trip_labels_cover_its_cells():
    doc = json.loads(audit.LABELS["roundtrip"].read_text())
    assert doc["how"] and doc["tracker"] and set(doc["cells"]) == set(audit.CLIPS)
    steps = {"endonerf_pulling": 40, "endonerf_cutting": 50, "laparoscopy_abdomen": 58, "surgt_left": 18}
    for clip, frames in doc["cells"].items():
        assert sorted(int(t) for t in frames) == sorted({round(f * steps[clip]) for f in audit.ROUNDTRIP_FRACTIONS})
        for pts in frames.values():
            assert sorted(int(i) for i in pts) == list(range(0, 64, audit.ROUNDTRIP_EVERY))
            assert all(c["label"] in audit.LABEL_NAMES and len(c["xy"]) == 2 for c in pts.values())
    assert doc["counts"] == audit.label_counts(doc["cells"])
