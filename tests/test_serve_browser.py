"""The page in a real browser: headless Chromium (Debian's chromium, `make browser`) driven by
Playwright against `s3tracker serve` on 127.0.0.1. Open the demo clip, click outside the
frame, click three points, track, check the drawn points against the npz of the same
server (and that npz against `s3tracker track`), download it; bad uploads; two tabs; a live
MPEG-TS stream with a point added and one dropped while it runs, and a stream that dies.

Skipped, with the reason, where /usr/bin/chromium or Playwright is absent. Screenshots go
to outputs/serve_browser/ (or $S3TRACKER_SCREENSHOTS).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from conftest import write_moving_video
from s3tracker.cli import main
from test_live import TcpServer, frame_chunks, mpegts

CHROMIUM = Path("/usr/bin/chromium")
if not CHROMIUM.exists():
    pytest.skip(f"no browser: {CHROMIUM} is absent (make browser installs Debian's chromium)", allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright for Python is not installed (the dev extra)")
pytest.importorskip("starlette", reason="the serve extra (starlette) is not installed")

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
WAIT_MS = 120_000            # generous: the machine's 2 cores may be busy elsewhere
SHOTS = Path(os.environ.get("S3TRACKER_SCREENSHOTS", Path(__file__).resolve().parents[1] / "outputs" / "serve_browser"))
CLICKS = [(0, 30.0, 25.0), (0, 66.0, 50.0), (3, 40.0, 62.0)]      # t, x, y px on the 96x80 clip


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("served")
    write_moving_video(d / "clip.mp4", frames=12)
    return d


@pytest.fixture(scope="module")
def server(root):
    """`s3tracker serve --port 0` in a subprocess -> its URL."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "s3tracker", "serve", "--port", "0", "--root", str(root),
                             "--tracker", "lk"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline()
    assert line.startswith("s3tracker serve: http://127.0.0.1:"), line + proc.stderr.read()
    yield line.split()[2]
    proc.terminate()
    proc.wait(timeout=30)


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p, tempfile.TemporaryDirectory() as profile:
        context = p.chromium.launch_persistent_context(profile, executable_path=str(CHROMIUM), headless=True,
                                                       args=ARGS, viewport={"width": 1000, "height": 980},
                                                       accept_downloads=True)
        context.set_default_timeout(WAIT_MS)
        yield context
        context.close()


@pytest.fixture(scope="module")
def tab(browser, server):
    """The first tab, with the clip tracked (the tests below go on from there, in order)."""
    page = browser.new_page()
    page.goto(server)
    page.wait_for_function("document.querySelectorAll('#files option').length > 0 && window.s3.state.sid")
    return page


def shot(page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def click_video(page, x: float, y: float) -> None:
    """Click the canvas at video pixel (x, y)."""
    cx, cy = page.evaluate("([x, y]) => s3.toCanvas(x, y)", [x, y])
    page.locator("#view").click(position={"x": cx, "y": cy})


def message(page) -> str:
    page.wait_for_selector("#message:not([hidden])")
    return page.inner_text("#message")


def download(page, fmt: str, path: Path) -> Path:
    with page.expect_download() as d:
        page.click(f"#dl-{fmt}")
    d.value.save_as(path)
    return path


def test_open_click_track_and_check_the_drawn_points(tab, root, tmp_path):
    page = tab
    page.select_option("#files", "clip.mp4")
    page.click("#open")
    page.wait_for_function("document.getElementById('status').textContent.includes('12 frames')")
    page.locator("#view").click(position={"x": 6, "y": 6})                 # the margin: outside the frame
    assert "outside the 96x80 frame" in message(page)
    for t, x, y in CLICKS:
        while page.evaluate("s3.state.t") < t:
            page.focus("#scrub")
            page.keyboard.press("ArrowRight")
        click_video(page, x, y)
    placed = page.evaluate("s3.state.queries.map(q => [q.t, q.x, q.y])")
    np.testing.assert_allclose(placed, CLICKS, atol=0.15)                     # a click lands on a whole CSS px
    assert page.is_hidden("#message")
    page.select_option("#tracker", "lk")
    page.click("#track")
    page.wait_for_function("s3.state.result !== null && document.getElementById('status').textContent.startsWith('tracked')")
    z = np.load(download(page, "npz", tmp_path / "page.npz"))
    np.testing.assert_array_equal(z["queries"], np.float32(placed))
    for t in (0, 5, 11):
        page.evaluate("t => s3.setFrame(t)", t)
        drawn = page.evaluate("s3.drawn()")
        assert [d["id"] for d in drawn] == [j for j, c in enumerate(CLICKS) if c[0] <= t]
        for d in drawn:
            np.testing.assert_array_equal(np.float32([d["x"], d["y"]]), z["tracks"][t, d["id"]])
            assert d["visible"] == bool(z["visible"][t, d["id"]])
    # the pixels: each visible point is filled with its colour where it is drawn (frame 11: no query crosses)
    filled = page.evaluate("""() => s3.drawn().filter(p => p.visible).map(p => {
        const [cx, cy] = s3.toCanvas(p.x, p.y), px = document.getElementById('view').getContext('2d')
            .getImageData(Math.round(cx), Math.round(cy), 1, 1).data;
        const probe = document.createElement('canvas').getContext('2d');
        probe.fillStyle = `hsl(${(p.id * 137.508) % 360}, 85%, 55%)`; probe.fillRect(0, 0, 1, 1);
        const want = probe.getImageData(0, 0, 1, 1).data;
        return [0, 1, 2].every(k => Math.abs(px[k] - want[k]) <= 2); })""")
    assert filled and all(filled)
    shot(page, "tracked")
    cli = tmp_path / "cli.npz"
    queries = download(page, "queries", tmp_path / "queries.json")
    assert main(["track", str(root / "clip.mp4"), "--queries", str(queries), "--tracker", "lk", "--output", str(cli)]) == 0
    with np.load(cli) as c:
        for key in ("tracks", "visible", "visible_prob", "queries", "t"):
            np.testing.assert_array_equal(z[key], c[key])
    assert download(page, "csv", tmp_path / "t.csv").read_text().startswith("t,id,x,y,visible,visible_prob\n")


def test_bad_uploads_show_a_message_and_keep_the_result(tab, tmp_path):
    page = tab
    page.set_input_files("#upload", files=[{"name": "notes.txt", "mimeType": "text/plain", "buffer": b"no video"}])
    assert "notes.txt" in message(page) and "cannot decode" in message(page)
    shot(page, "not_a_video")
    page.set_input_files("#upload", files=[{"name": "empty.mp4", "mimeType": "video/mp4", "buffer": b""}])
    page.wait_for_function("document.getElementById('message').textContent.includes('empty')")
    assert "clip.mp4 is still open" in page.inner_text("#status")
    assert page.evaluate("s3.drawn().length") == 3                              # still drawn
    z = np.load(download(page, "npz", tmp_path / "again.npz"))                 # and still downloadable
    assert z["tracks"].shape == (12, 3, 2)
    assert page.evaluate("fetch('/api/config').then(r => r.ok)")              # the server keeps serving


def test_two_tabs_are_two_sessions(tab, browser, server):
    other = browser.new_page()
    other.goto(server)
    other.wait_for_function("window.s3.state.sid")
    assert other.evaluate("s3.state.sid") != tab.evaluate("s3.state.sid")
    assert other.is_hidden("#downloads") and other.evaluate("s3.state.result") is None
    other.click("#track")
    assert "open a video first" in message(other)
    assert tab.evaluate("s3.drawn().length") == 3
    assert tab.evaluate("s3.state.result.ids") == [0, 1, 2]
    other.close()


@pytest.fixture(scope="module")
def chunks(tmp_path_factory) -> list[bytes]:
    data, starts = mpegts(write_moving_video(tmp_path_factory.mktemp("ts") / "live.mp4", frames=40))
    return frame_chunks(data, starts)


@pytest.fixture(scope="module")
def long_chunks(tmp_path_factory) -> list[bytes]:
    """100 s of stream at 6 fps: it outlasts the clicks however loaded the machine is. The
    texture creeps (0.1 px a frame), so a point stays within the click radius of where the
    test read it while the click travels, and in the frame for the whole stream."""
    data, starts = mpegts(write_moving_video(tmp_path_factory.mktemp("ts") / "long.mp4", frames=600, step=0.1))
    return frame_chunks(data, starts)


def test_live_stream_add_and_drop_points_while_it_runs(browser, server, long_chunks, tmp_path):
    stream = TcpServer(long_chunks, fps=6)
    page = browser.new_page()
    page.goto(server)
    page.wait_for_function("window.s3.state.sid")
    page.fill("#source", stream.url)
    page.fill("#grid", "2")
    page.select_option("#tracker", "lk")
    page.click("#live")
    page.wait_for_function("s3.state.live.ids.length === 4 && s3.state.live.image !== null")
    click_video(page, 50.0, 40.0)                                                # add a point mid-stream
    page.wait_for_function("s3.state.live.ids.includes(4)")
    added_at = page.evaluate("s3.state.live.t")
    first = page.evaluate("s3.drawn().find(p => p.id === 0)")
    click_video(page, first["x"], first["y"])                                   # click a point: drop it
    page.wait_for_function("!s3.state.live.ids.includes(0)")
    dropped_at = page.evaluate("s3.state.live.t")
    page.wait_for_function(f"s3.state.live.t > {dropped_at}")               # a frame tracked without it
    shot(page, "live")
    page.click("#stop")                                                          # the user ends the stream
    page.wait_for_function("!s3.state.live.running")
    z = np.load(download(page, "npz", tmp_path / "live.npz"))
    assert z["ids"].tolist() == [0, 1, 2, 3, 4]
    assert z["dropped_t"][0] >= 0 and (z["dropped_t"][1:] == -1).all()
    assert z["reported"][-1].tolist() == [False, True, True, True, True]
    assert z["queries"][4, 0] <= added_at and z["reported"][:, 4].sum() >= 1
    page.close()


def test_a_live_stream_that_dies_shows_why_and_keeps_its_frames(browser, server, chunks, tmp_path):
    stream = TcpServer(chunks[:12], fps=12, end="reset")
    page = browser.new_page()
    page.goto(server)
    page.wait_for_function("window.s3.state.sid")
    page.fill("#source", stream.url)
    page.fill("#grid", "2")
    page.click("#live")
    page.wait_for_function("document.getElementById('message').textContent.includes('kept')")
    text = page.inner_text("#message")
    assert "kept" in text and page.get_attribute("#message", "class") == "error", text
    shot(page, "live_died")
    z = np.load(download(page, "npz", tmp_path / "died.npz"))
    assert 0 < len(z["t"]) <= 12
    page.fill("#source", "not a source")
    page.click("#live")
    page.wait_for_function("document.getElementById('message').textContent.includes('not a live source')")
    assert page.evaluate("fetch('/api/config').then(r => r.ok)")
    page.close()
