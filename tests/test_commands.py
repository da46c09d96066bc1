"""The commands as functions of typed requests (what the CLI and the web page call)."""

import numpy as np
import pytest

from s3tracker.commands.outputs import announce, check_outputs
from s3tracker.commands.queries import QuerySpec, prepare_queries
from s3tracker.commands.track import TrackRequest, run
from s3tracker.errors import InputError


def test_a_track_request_runs_without_a_command_line(moving_video, tmp_path, capsys):
    out = tmp_path / "t.npz"
    assert run(TrackRequest(str(moving_video), QuerySpec(grid=3), "lk", output=str(out))) == 0
    with np.load(out) as z:
        assert z["tracks"].shape == (12, 9, 2) and z["queries"].shape == (9, 3)
    assert capsys.readouterr().out.startswith(f"tracks: {out}  (9 points, 12 frames")


def test_the_request_is_checked_before_any_work(moving_video, tmp_path):
    with pytest.raises(InputError, match="--disparity applies to --stereo only"):
        run(TrackRequest(str(moving_video), QuerySpec(grid=3), output=str(tmp_path / "t.npz"), disparity="sgbm"))
    with pytest.raises(InputError, match="--timeout applies to live sources"):
        run(TrackRequest(str(moving_video), QuerySpec(grid=3), output=str(tmp_path / "t.npz"), timeout=1.0))
    with pytest.raises(InputError, match="--output"):
        run(TrackRequest(str(moving_video), QuerySpec(grid=3)))
    assert not (tmp_path / "t.npz").exists()


def test_query_specs_and_outputs(tmp_path, capsys):
    queries, fov = prepare_queries(QuerySpec(grid=2), 100, 80, 5, lambda: pytest.fail("no frame needed"))
    assert queries.shape == (4, 3) and fov is None
    with pytest.raises(InputError, match="grid side"):
        prepare_queries(QuerySpec(grid=0), 100, 80, 5, lambda: None)
    with pytest.raises(InputError):
        check_outputs(str(tmp_path / "missing" / "t.npz"))
    check_outputs(None, "-", str(tmp_path / "t.npz"))                    # standard output, a writable file
    announce("-", "3 points", str(tmp_path / "o.mp4"), "(left | right)")
    assert capsys.readouterr().out.splitlines() == ["tracks: standard output  (3 points)",
                                                    f"overlay: {tmp_path / 'o.mp4'} (left | right)"]
