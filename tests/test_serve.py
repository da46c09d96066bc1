"""`s3tracker serve` through its HTTP API (Starlette's test client, no browser): the page's
tracks are bitwise those of `s3tracker track` with the same queries; bad inputs answer one
line and lose nothing; two sessions are independent; a live MPEG-TS stream on 127.0.0.1
with points added and dropped while it runs, and one that dies."""

from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("starlette", reason="the serve extra (starlette) is not installed")
try:
    import httpx2  # noqa: F401  (Starlette's test client: httpx2, or httpx before it)
except ImportError:
    pytest.importorskip("httpx", reason="neither httpx2 nor httpx (Starlette's test client) is installed")

from starlette.testclient import TestClient  # noqa: E402

from conftest import HANG_S, write_moving_video  # noqa: E402
from s3tracker.cli import main  # noqa: E402
from s3tracker.serve.app import create_app  # noqa: E402
from test_live import TcpServer, frame_chunks, mpegts  # noqa: E402

POINTS = [[0, 30.5, 40.0], [0, 60.0, 20.25], [3, 45.0, 60.0]]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("served")
    write_moving_video(d / "clip.mp4", frames=12)
    write_moving_video(d / "other.mp4", frames=6, width=64, height=48)
    write_moving_video(d / "short.mp4", frames=4)             # for s3, slow on a busy 2-core machine
    (d / "notes.txt").write_text("not a video")
    return d


@pytest.fixture
def client(root):
    with TestClient(create_app(root=root, tracker="lk")) as c:
        yield c


def new_session(client) -> str:
    return client.post("/api/sessions").json()["id"]


def wait_job(client, sid: str, app_state) -> dict:
    """Wait for the session's job to end -> its info."""
    session = app_state.registry.get(sid)
    deadline = time.monotonic() + HANG_S
    while session.job.is_alive():
        assert time.monotonic() < deadline, "the job never ended"
        time.sleep(0.05)
    return session.job.info()


def npz(client, sid: str) -> dict:
    r = client.get(f"/api/s/{sid}/download/npz")
    assert r.status_code == 200, r.text
    with np.load(io.BytesIO(r.content)) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("clip, tracker, grid, fov", [("clip.mp4", "lk", 0, False), ("clip.mp4", "lk", 3, True),
                                                     ("short.mp4", "s3", 2, False)])
def test_the_page_tracks_bitwise_as_the_track_command(client, root, tmp_path, clip, tracker, grid, fov):
    sid = new_session(client)
    info = client.post(f"/api/s/{sid}/open", json={"path": clip}).json()
    frames = info["frames"]
    assert (info["width"], info["height"]) == (96, 80)
    r = client.post(f"/api/s/{sid}/track", json={"tracker": tracker, "points": POINTS, "grid": grid, "fov": fov})
    assert r.status_code == 202, r.text
    assert wait_job(client, sid, client.app.state)["state"] == "done"
    page = npz(client, sid)
    queries = tmp_path / "queries.json"
    queries.write_bytes(client.get(f"/api/s/{sid}/download/queries").content)
    out = tmp_path / "cli.npz"
    assert main(["track", str(root / clip), "--queries", str(queries), "--tracker", tracker,
                 "--output", str(out)] + (["--fov", "auto"] if fov else [])) == 0
    with np.load(out) as cli:
        assert sorted(cli.files) == sorted(page)
        for key in cli.files:
            if key != "latency_ms":
                np.testing.assert_array_equal(page[key], cli[key], err_msg=key)
    assert len(page["queries"]) == len(POINTS) + grid * grid or fov        # in the field of view: about N x N
    np.testing.assert_array_equal(page["queries"][:3], np.float32(POINTS))       # the clicks first, as placed
    drawn = client.get(f"/api/s/{sid}/result").json()
    np.testing.assert_array_equal(np.float32(drawn["tracks"]), page["tracks"])
    assert drawn["visible"] == page["visible"].tolist()
    csv = client.get(f"/api/s/{sid}/download/csv").text.splitlines()
    assert csv[0] == "t,id,x,y,visible,visible_prob" and len(csv) == 1 + frames * len(page["queries"])
    positions = client.get(f"/api/s/{sid}/download/json").json()
    np.testing.assert_allclose(positions[clip], page["tracks"][-1], atol=1e-5)


def test_bad_inputs_answer_one_line_and_lose_nothing(client, root):
    sid = new_session(client)
    client.post(f"/api/s/{sid}/open", json={"path": "clip.mp4"})
    client.post(f"/api/s/{sid}/track", json={"tracker": "lk", "points": POINTS})
    wait_job(client, sid, client.app.state)
    before = client.get(f"/api/s/{sid}/download/npz").content

    def refused(r, *words):
        assert r.status_code == 400, r.text
        message = r.json()["error"]
        assert "\n" not in message and all(w in message for w in words), message
        assert "/tmp" not in message and "upload-" not in message, message     # no server paths in it

    refused(client.post(f"/api/s/{sid}/upload?name=notes.txt", content=b"this is not a video"), "notes.txt",
            "cannot decode")
    refused(client.post(f"/api/s/{sid}/upload?name=empty.mp4", content=b""), "empty.mp4", "empty")
    refused(client.post(f"/api/s/{sid}/open", json={"path": "notes.txt"}), "notes.txt")
    refused(client.post(f"/api/s/{sid}/open", json={"path": "../../etc/passwd"}), "not under the served folder")
    refused(client.post(f"/api/s/{sid}/track", json={"points": [[0, 200.0, 10.0]]}), "outside the 96x80 frame")
    refused(client.post(f"/api/s/{sid}/track", json={"points": [[12, 10.0, 10.0]]}), "past the video's end")
    refused(client.post(f"/api/s/{sid}/track", json={"points": []}), "no query points")
    refused(client.post(f"/api/s/{sid}/track", json={"tracker": "nope", "points": POINTS}), "unknown tracker")
    refused(client.post(f"/api/s/{sid}/live/add", json={"t": 0, "x": 1, "y": 1}), "not running")
    refused(client.post(f"/api/s/{sid}/live", json={"source": "clip.mp4"}), "not a live source")
    assert client.get(f"/api/s/{sid}/download/npz").content == before              # the last result stays
    state = client.app.state.registry.get(sid).state()
    assert state["video"]["name"] == "clip.mp4" and state["result"]["points"] == 3
    assert client.get(f"/api/s/{sid}/frame/0").headers["content-type"] == "image/jpeg"
    r = client.get("/api/s/no-such-session/result")
    assert r.status_code == 404 and "reload the page" in r.json()["error"]
    assert client.get("/").status_code == 200                                       # still serving


def test_two_sessions_are_independent(client):
    a, b = new_session(client), new_session(client)
    assert a != b
    client.post(f"/api/s/{a}/open", json={"path": "clip.mp4"})
    client.post(f"/api/s/{a}/track", json={"points": POINTS})
    wait_job(client, a, client.app.state)
    assert client.get(f"/api/s/{b}/result").status_code == 404
    assert client.get(f"/api/s/{b}/frame/0").status_code == 404
    assert client.post(f"/api/s/{b}/open", json={"path": "other.mp4"}).json()["width"] == 64
    client.post(f"/api/s/{b}/track", json={"points": [[0, 10.0, 10.0]]})
    wait_job(client, b, client.app.state)
    assert npz(client, a)["tracks"].shape == (12, 3, 2) and npz(client, b)["tracks"].shape == (6, 1, 2)
    with client.websocket_connect(f"/api/s/{a}/ws") as ws:
        first = ws.receive_json()
        assert first["type"] == "state" and first["result"]["points"] == 3 and first["video"]["name"] == "clip.mp4"


@pytest.fixture(scope="module")
def stream(tmp_path_factory) -> list[bytes]:
    data, starts = mpegts(write_moving_video(tmp_path_factory.mktemp("ts") / "live.mp4", frames=40))
    return frame_chunks(data, starts)


def _wait(predicate, what: str) -> None:
    deadline = time.monotonic() + HANG_S
    while not predicate():
        assert time.monotonic() < deadline, f"never: {what}"
        time.sleep(0.02)


def test_live_stream_with_points_added_and_dropped(client, stream):
    server = TcpServer(stream, fps=10)
    sid = new_session(client)
    assert client.post(f"/api/s/{sid}/live", json={"source": server.url, "tracker": "lk", "grid": 2}).status_code == 202
    session = client.app.state.registry.get(sid)
    _wait(lambda: session.job.frame is not None, "a first live frame")
    shown = session.job.frame["t"]
    assert session.job.frame["ids"] == [0, 1, 2, 3]
    assert client.post(f"/api/s/{sid}/live/add", json={"t": shown, "x": 50.0, "y": 40.0}).json()["queued"]
    _wait(lambda: 4 in session.job.frame["ids"], "the added point")
    assert client.post(f"/api/s/{sid}/live/drop", json={"id": 0}).json()["queued"]
    _wait(lambda: 0 not in session.job.frame["ids"], "the drop")
    with client.websocket_connect(f"/api/s/{sid}/ws") as ws:
        kinds = {ws.receive_json()["type"] for _ in range(3)}
    assert kinds == {"state", "frame"}
    info = wait_job(client, sid, client.app.state)
    assert info["state"] == "ended" and "the source ended" in info["message"]
    z = npz(client, sid)
    assert z["ids"].tolist() == [0, 1, 2, 3, 4] and z["tracks"].shape == (len(z["t"]), 5, 2)
    assert z["dropped_t"][0] > shown and (z["dropped_t"][1:] == -1).all()
    assert z["queries"][4].tolist() == [shown, 50.0, 40.0]
    k = int(np.flatnonzero(z["t"] == shown)[0])
    assert not z["reported"][:k, 4].any() and z["reported"][k + 1:, 4].all()
    np.testing.assert_array_equal(z["tracks"][k + 1:, 4][0] != 0, [True, True])


def test_a_stream_that_dies_keeps_what_was_tracked(client, stream):
    server = TcpServer(stream[:15], fps=20, end="reset")
    sid = new_session(client)
    client.post(f"/api/s/{sid}/live", json={"source": server.url, "tracker": "lk", "grid": 2})
    info = wait_job(client, sid, client.app.state)
    assert info["state"] == "failed" and "kept" in info["message"], info
    assert 0 < len(npz(client, sid)["t"]) <= 15
    r = client.post(f"/api/s/{sid}/live", json={"source": "tcp://127.0.0.1:9", "tracker": "lk"})
    assert r.status_code == 202
    info = wait_job(client, sid, client.app.state)
    assert info["state"] == "failed" and info["message"]                         # nothing listens there
    assert len(npz(client, sid)["t"]) > 0                                        # the last result stays
