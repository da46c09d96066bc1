"""Tests of s3tracker.data.queries: parsing, validation, grids, writing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from s3tracker.data.queries import MAX_QUERIES, grid_queries, read_queries, write_queries_csv
from s3tracker.errors import InputError

W, H, T = 640, 480, 50


def _write(tmp_path: Path, name: str, content: str | bytes) -> Path:
    p = tmp_path / name
    if isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_text(content, encoding="utf-8")
    return p


def _read(p: Path, num_frames: int | None = T) -> np.ndarray:
    return read_queries(p, W, H, num_frames)


# --- valid input ---------------------------------------------------------------------

def test_csv_basic(tmp_path):
    q = _read(_write(tmp_path, "q.csv", "t,x,y\n0,10,20\n3,1.5,2.25\n"))
    assert q.dtype == np.float64 and q.shape == (2, 3)
    np.testing.assert_array_equal(q, [[0, 10, 20], [3, 1.5, 2.25]])


def test_csv_whitespace_blank_lines_crlf_bom(tmp_path):
    text = "\ufeff\n  t , x ,y  \r\n\r\n 0 , 1 , 2 \r\n\n\n49,639,479\r\n\n"
    q = _read(_write(tmp_path, "q.csv", text))
    np.testing.assert_array_equal(q, [[0, 1, 2], [49, 639, 479]])


def test_csv_float_forms(tmp_path):
    q = _read(_write(tmp_path, "q.csv", "t,x,y\n2.0,1e2,.5\n+1,3.,2E1\n"))
    np.testing.assert_array_equal(q, [[2, 100, 0.5], [1, 3, 20]])


def test_json_list_and_object(tmp_path):
    a = _read(_write(tmp_path, "a.json", "[[0, 1, 2], [4, 5.5, 6]]"))
    b = _read(_write(tmp_path, "b.json", json.dumps({"queries": [[0, 1, 2], [4, 5.5, 6]]})))
    np.testing.assert_array_equal(a, [[0, 1, 2], [4, 5.5, 6]])
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.float64


def test_suffix_case_insensitive(tmp_path):
    assert _read(_write(tmp_path, "q.CSV", "t,x,y\n0,0,0\n")).shape == (1, 3)


def test_num_frames_none_skips_upper_bound(tmp_path):
    q = _read(_write(tmp_path, "q.csv", "t,x,y\n100000,0,0\n"), num_frames=None)
    assert q[0, 0] == 100000


def test_edges_of_frame_allowed(tmp_path):
    q = _read(_write(tmp_path, "q.csv", f"t,x,y\n0,0,0\n{T - 1},{W - 1},{H - 1}\n"))
    assert q.shape == (2, 3)


# --- every error case ----------------------------------------------------------------

CSV_ERRORS = [
    ("", "empty"),
    ("\n \n\t\n", "empty"),
    ("t,x,y\n", "no queries"),
    ("t,x,y\n\n\n", "no queries"),
    ("x,y,t\n0,1,2\n", "header"),
    ("T,X,Y\n0,1,2\n", "header"),
    ("0,1,2\n", "header"),
    ("t,x,y,z\n0,1,2,3\n", "header"),
    ("t;x;y\n0;1;2\n", "header"),
    ("t,x,y\n0,1\n", "3 columns"),
    ("t,x,y\n0,1,2,3\n", "3 columns"),
    ("t,x,y\n0,1,2,\n", "3 columns"),
    ("t,x,y\n0,a,2\n", "not a number"),
    ("t,x,y\n0,,2\n", "not a number"),
    ("t,x,y\n0,1_0,2\n", "not a number"),
    ("t,x,y\n0,0x10,2\n", "not a number"),
    ("t,x,y\n0,nan,2\n", "finite"),
    ("t,x,y\n0,1,inf\n", "finite"),
    ("t,x,y\n-inf,1,2\n", "finite"),
    ("t,x,y\n0,1e999,2\n", "finite"),
    ("t,x,y\n-1,1,2\n", ">= 0"),
    ("t,x,y\n1.5,1,2\n", "integer"),
    (f"t,x,y\n{T},1,2\n", "past the video's end"),
    ("t,x,y\n0,-0.5,2\n", "outside"),
    (f"t,x,y\n0,{W - 0.5},2\n", "outside"),
    (f"t,x,y\n0,1,{H}\n", "outside"),
    ("t,x,y\n0,1,-1\n", "outside"),
]


@pytest.mark.parametrize("text, needle", CSV_ERRORS)
def test_csv_errors(tmp_path, text, needle):
    p = _write(tmp_path, "q.csv", text)
    with pytest.raises(InputError) as ei:
        _read(p)
    msg = str(ei.value)
    assert needle in msg, msg
    assert str(p) in msg and "\n" not in msg


def test_csv_error_names_line(tmp_path):
    p = _write(tmp_path, "q.csv", "t,x,y\n0,1,2\n\n0,1,2\n0,abc,2\n")
    with pytest.raises(InputError, match=r"line 5: x is not a number"):
        _read(p)


def test_out_of_frame_message_names_query_and_size(tmp_path):
    p = _write(tmp_path, "q.csv", "t,x,y\n0,1,2\n0,700,2\n")
    with pytest.raises(InputError) as ei:
        _read(p)
    msg = str(ei.value)
    assert "line 3" in msg and "query 1" in msg and "640x480" in msg and "x = 700" in msg


def test_past_end_message(tmp_path):
    p = _write(tmp_path, "q.json", "[[0,1,2],[60,1,2]]")
    with pytest.raises(InputError, match=r"query 1 has t = 60, past the video's end \(it has 50 frames"):
        _read(p)


JSON_ERRORS = [
    ("", "empty"),
    ("   \n", "empty"),
    ("[]", "no queries"),
    ('{"queries": []}', "no queries"),
    ("[[0, 1, 2]", "invalid JSON"),
    ("{'queries': 1}", "invalid JSON"),
    ('{"points": [[0, 1, 2]]}', "'queries'"),
    ('"hello"', "found a JSON str"),
    ("3", "found a JSON int"),
    ('{"queries": {"a": 1}}', "found a JSON dict"),
    ("[[0, 1]]", "found 2 values"),
    ("[[0, 1, 2, 3]]", "found 4 values"),
    ("[5]", "found a JSON int"),
    ('[[0, "1", 2]]', "not a number"),
    ("[[0, null, 2]]", "not a number"),
    ("[[true, 1, 2]]", "not a number"),
    ("[[0, [1], 2]]", "not a number"),
    ("[[0, NaN, 2]]", "finite"),
    ("[[0, Infinity, 2]]", "finite"),
    ("[[0, 1e999, 2]]", "finite"),
    ("[[0, 1" + "0" * 400 + ", 2]]", "finite"),
    ("[[0, 1" + "0" * 5000 + ", 2]]", "invalid JSON"),
    ("[" * 100000 + "]" * 100000, "invalid JSON"),
    ("[[-2, 1, 2]]", ">= 0"),
    ("[[0.25, 1, 2]]", "integer"),
    ("[[0, 1, 480]]", "outside"),
]


@pytest.mark.parametrize("text, needle", JSON_ERRORS)
def test_json_errors(tmp_path, text, needle):
    p = _write(tmp_path, "q.json", text)
    with pytest.raises(InputError) as ei:
        _read(p)
    msg = str(ei.value)
    assert needle in msg, msg
    assert str(p) in msg and "\n" not in msg


def test_json_syntax_error_names_line(tmp_path):
    p = _write(tmp_path, "q.json", "[\n[0, 1, 2],\n[0, 1 2]\n]")
    with pytest.raises(InputError, match=r"line 3: invalid JSON"):
        _read(p)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such queries file"):
        _read(tmp_path / "absent.csv")


def test_directory_is_not_a_file(tmp_path):
    d = tmp_path / "dir.csv"
    d.mkdir()
    with pytest.raises(InputError, match="not a file"):
        _read(d)


@pytest.mark.parametrize("name", ["q.txt", "q", "q.npz"])
def test_unsupported_suffix(tmp_path, name):
    p = _write(tmp_path, name, "t,x,y\n0,1,2\n")
    with pytest.raises(InputError, match="unsupported queries file type"):
        _read(p)


def test_undecodable_bytes(tmp_path):
    p = _write(tmp_path, "q.csv", b"t,x,y\n0,1,2\n0,\xff\xfe,2\n")
    with pytest.raises(InputError, match=r"line 3: bytes that are not UTF-8"):
        _read(p)
    p = _write(tmp_path, "q.json", b"[[0, 1, \x80]]")
    with pytest.raises(InputError, match="not UTF-8"):
        _read(p)


def test_too_many_queries_csv(tmp_path):
    rows = "\n".join("0,1,2" for _ in range(MAX_QUERIES + 1))
    p = _write(tmp_path, "q.csv", "t,x,y\n" + rows + "\n")
    with pytest.raises(InputError, match=f"more than {MAX_QUERIES}"):
        _read(p)


def test_max_queries_allowed(tmp_path):
    rows = "\n".join("0,1,2" for _ in range(MAX_QUERIES))
    p = _write(tmp_path, "q.csv", "t,x,y\n" + rows + "\n")
    assert _read(p).shape == (MAX_QUERIES, 3)


def test_too_many_queries_json(tmp_path):
    p = _write(tmp_path, "q.json", json.dumps([[0, 1, 2]] * (MAX_QUERIES + 1)))
    with pytest.raises(InputError, match=f"more than {MAX_QUERIES}"):
        _read(p)


# --- fuzzing: arbitrary bytes raise nothing but InputError -----------------------------

_TOKENS = st.sampled_from(["t", "x", "y", ",", "\n", " ", "0", "1", "-", ".", "e", "nan", "[", "]",
                           "{", "}", '"queries"', ":", "null", "true", "\r", "\xff", "1e999", "9" * 30])
_CONTENT = st.one_of(
    st.binary(max_size=200),
    st.lists(_TOKENS, max_size=40).map(lambda ts: "".join(ts).encode("utf-8", "surrogateescape")
                                       if "\xff" not in ts else "".join(ts).encode("latin-1")),
    st.lists(st.tuples(st.floats(allow_nan=True, allow_infinity=True), st.floats(), st.floats()),
             max_size=5).map(lambda rows: ("t,x,y\n" + "\n".join(",".join(map(repr, r)) for r in rows)).encode()),
)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(content=_CONTENT, suffix=st.sampled_from([".csv", ".json"]))
def test_arbitrary_bytes_only_raise_input_error(tmp_path, content, suffix):
    p = tmp_path / f"fuzz{suffix}"
    p.write_bytes(content)
    try:
        q = read_queries(p, W, H, T)
    except InputError as exc:
        assert "\n" not in str(exc)
    else:
        assert q.ndim == 2 and q.shape[1] == 3 and q.shape[0] >= 1
        assert np.all(np.isfinite(q))


# --- round trip and grids ------------------------------------------------------------

def test_round_trip_csv(tmp_path):
    rng = np.random.default_rng(0)
    q = np.stack([rng.integers(0, T, 200).astype(float), rng.uniform(0, W - 1, 200),
                  rng.uniform(0, H - 1, 200)], axis=1)
    p = tmp_path / "out.csv"
    write_queries_csv(p, q)
    assert p.read_text().splitlines()[0] == "t,x,y"
    back = read_queries(p, W, H, T)
    np.testing.assert_array_equal(back, q)
    assert not [f for f in tmp_path.iterdir() if f.name.startswith(".")]  # no temp left


def test_write_rejects_bad_arrays(tmp_path):
    with pytest.raises(ValueError):
        write_queries_csv(tmp_path / "a.csv", np.zeros((3, 2)))
    with pytest.raises(ValueError):
        write_queries_csv(tmp_path / "a.csv", np.array([[0.5, 1, 2]]))
    with pytest.raises(ValueError):
        write_queries_csv(tmp_path / "a.csv", np.array([[0, np.nan, 2]]))
    assert not (tmp_path / "a.csv").exists()


def test_write_into_missing_folder(tmp_path):
    with pytest.raises(InputError, match="output folder does not exist"):
        write_queries_csv(tmp_path / "nope" / "a.csv", np.zeros((1, 3)))


@pytest.mark.parametrize("n", [1, 2, 5, 16])
def test_grid_shape_and_bounds(n):
    g = grid_queries(n, W, H, t=3)
    assert g.shape == (n * n, 3) and g.dtype == np.float64
    assert np.all(g[:, 0] == 3)
    assert np.all((g[:, 1] > 0) & (g[:, 1] < W - 1)) and np.all((g[:, 2] > 0) & (g[:, 2] < H - 1))
    xs, ys = np.unique(g[:, 1]), np.unique(g[:, 2])
    assert len(xs) == n and len(ys) == n
    if n > 1:  # evenly spaced, margin = half a spacing
        dx = np.diff(xs)
        np.testing.assert_allclose(dx, dx[0])
        np.testing.assert_allclose(xs[0], dx[0] / 2)
        np.testing.assert_allclose(W - 1 - xs[-1], dx[0] / 2)
    # row-major: y outer, x inner
    np.testing.assert_array_equal(g[:n, 2], ys[0])


def test_grid_single_point_is_centre():
    np.testing.assert_allclose(grid_queries(1, 641, 481), [[0, 320, 240]])


def test_grid_explicit_margin_and_validity(tmp_path):
    g = grid_queries(3, W, H, margin=10)
    assert g[:, 1].min() == 10 and g[:, 1].max() == W - 11
    assert g[:, 2].min() == 10 and g[:, 2].max() == H - 11
    p = tmp_path / "g.csv"
    write_queries_csv(p, g)
    np.testing.assert_array_equal(read_queries(p, W, H, 1), g)
    with pytest.raises(ValueError):
        grid_queries(0, W, H)
    with pytest.raises(ValueError):
        grid_queries(3, W, H, margin=300)
