"""The web app: a Starlette application over the sessions (`create_app`).

HTTP, JSON in and out; a bad input answers 400 `{"error": "<one line>"}`, which the page
shows as it is. Each tab creates its own session (`POST /api/sessions`) and addresses it
by id; a WebSocket per tab pushes its state (progress, job end, messages) and, while a live
source runs, the newest tracked frame with its points.

    GET  /                                  the page (static/)
    GET  /api/config                        trackers, the default one, videos under --root
    POST /api/sessions                      -> {"id"}
    POST /api/s/{id}/upload?name=NAME       body: the video file's bytes
    POST /api/s/{id}/open                   {"path": relative to --root}
    GET  /api/s/{id}/frame/{t}              frame t as JPEG
    POST /api/s/{id}/track                  {"tracker", "points": [[t, x, y], ...], "grid": N, "fov": bool}
    POST /api/s/{id}/live                   {"source", "tracker", "grid", "fov"}
    POST /api/s/{id}/live/add               {"t", "x", "y"}: a point clicked on source frame t
    POST /api/s/{id}/live/drop              {"id"}
    POST /api/s/{id}/stop                   stop the running job (what it tracked is kept)
    GET  /api/s/{id}/result                 the last result, for drawing
    GET  /api/s/{id}/download/{npz|csv|json|queries}
    WS   /api/s/{id}/ws                     {"type": "state", ...} and {"type": "frame", ...}
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import secrets
import shutil
import tempfile
import threading
import time
from pathlib import Path

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from s3tracker.errors import InputError
from s3tracker.serve.results import FILES
from s3tracker.serve.sessions import LiveJob, Session

STATIC = Path(__file__).resolve().parent / "static"
MAX_SESSIONS = 32
"""Sessions kept at once; opening one more closes the one untouched longest."""
MAX_UPLOAD_BYTES = 4 * 2**30
MAX_LISTED = 500
PUSH_S = 0.03
"""How often a tab's WebSocket looks for news (s)."""


class NoSession(Exception):
    """A session id the server does not know (it restarted, or the session was closed)."""


class Registry:
    """The sessions by id, each in its own folder under one temporary folder."""

    def __init__(self):
        self.folder = Path(tempfile.mkdtemp(prefix="s3tracker-serve-"))
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()

    def create(self) -> Session:
        with self._lock:
            session = Session(secrets.token_urlsafe(16), self.folder)
            self._sessions[session.id] = session
            stale = sorted(self._sessions.values(), key=lambda s: s.touched)[:-MAX_SESSIONS]
            for old in stale:
                del self._sessions[old.id]
        for old in stale:
            old.close()
        return session

    def get(self, session_id: str) -> Session:
        session = self._sessions.get(session_id)
        if session is None:
            raise NoSession(session_id)
        session.touched = time.monotonic()
        return session

    def close(self) -> None:
        with self._lock:
            sessions, self._sessions = list(self._sessions.values()), {}
        for s in sessions:
            s.close()
        shutil.rmtree(self.folder, ignore_errors=True)


def _error(exc: Exception, status: int = 400) -> JSONResponse:
    return JSONResponse({"error": str(exc)}, status_code=status)


def create_app(root: Path | None = None, tracker: str = "s3", tracker_options: dict | None = None,
               timeout: float = 10.0) -> Starlette:
    """The app. root: a folder whose videos the page may open by path (None: uploads only);
    tracker: the page's default; tracker_options: for the s3 trackers (e.g. {"device": "cuda"});
    timeout: seconds a live source may go without a frame."""
    from s3tracker.data.video import VIDEO_SUFFIXES
    from s3tracker.tracking import check_tracker, tracker_names

    registry = Registry()
    root = Path(root).resolve() if root is not None else None
    options = dict(tracker_options or {})

    def session_of(request) -> Session:
        return registry.get(request.path_params["sid"])

    def options_for(name: str) -> dict:
        check_tracker(name)
        return options if name.startswith("s3") else {}

    async def body(request: Request) -> dict:
        try:
            data = await request.json()
        except ValueError:
            raise InputError("the request is not JSON") from None
        if not isinstance(data, dict):
            raise InputError("the request must be a JSON object")
        return data

    def integer(data: dict, key: str, low: int = 0) -> int:
        value = data.get(key) or 0
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise InputError(f"{key} must be an integer >= {low}, got {value!r}")
        return value

    async def page(request: Request) -> Response:
        return FileResponse(STATIC / "index.html")

    async def config(request: Request) -> Response:
        files = []
        if root is not None:
            for p in sorted(root.rglob("*")):
                if p.suffix.lower() in VIDEO_SUFFIXES and p.is_file():
                    files.append(p.relative_to(root).as_posix())
                    if len(files) >= MAX_LISTED:
                        break
        return JSONResponse({"trackers": tracker_names(), "tracker": tracker, "files": files,
                             "root": str(root) if root else None})

    async def new_session(request: Request) -> Response:
        return JSONResponse({"id": (await run_in_threadpool(registry.create)).id})

    async def upload(request: Request) -> Response:
        session = session_of(request)
        name = Path(request.query_params.get("name") or "upload").name
        path = session.dir / f"upload-{secrets.token_hex(4)}{Path(name).suffix.lower()[:8]}"
        size = 0
        try:
            with open(path, "wb") as f:
                async for chunk in request.stream():
                    size += len(chunk)
                    if size > MAX_UPLOAD_BYTES:
                        raise InputError(f"{name} is larger than {MAX_UPLOAD_BYTES >> 30} GiB")
                    f.write(chunk)
            if size == 0:
                raise InputError(f"{name}: the upload is empty (0 bytes): choose a video file")
            previous = session.video
            video = await run_in_threadpool(session.open, path, name)
        except BaseException:
            path.unlink(missing_ok=True)
            raise
        if previous is not None and previous.path.parent == session.dir:
            previous.path.unlink(missing_ok=True)
        return JSONResponse(video.info())

    async def open_path(request: Request) -> Response:
        session = session_of(request)
        rel = str((await body(request)).get("path") or "")
        if root is None:
            raise InputError("this server was started without --root: upload the video instead")
        path = (root / rel).resolve()
        if not path.is_relative_to(root):
            raise InputError(f"{rel} is not under the served folder")
        return JSONResponse((await run_in_threadpool(session.open, path, rel)).info())

    async def frame(request: Request) -> Response:
        session = session_of(request)
        t = request.path_params["t"]
        if session.video is None or not 0 <= t < len(session.video.frames):
            return _error(InputError(f"no frame {t}"), 404)
        return Response(session.video.frames[t], media_type="image/jpeg",
                        headers={"Cache-Control": "private, max-age=3600"})

    async def track(request: Request) -> Response:
        session = session_of(request)
        data = await body(request)
        name = str(data.get("tracker") or tracker)
        points = data.get("points") or []
        if not isinstance(points, list):
            raise InputError("points must be a list of [t, x, y]")
        job = await run_in_threadpool(session.track, name, options_for(name), points, integer(data, "grid"),
                                      bool(data.get("fov")))
        return JSONResponse(job.info(), status_code=202)

    async def live(request: Request) -> Response:
        session = session_of(request)
        data = await body(request)
        name = str(data.get("tracker") or tracker)
        job = session.live(str(data.get("source") or ""), name, options_for(name), integer(data, "grid"),
                           bool(data.get("fov")), timeout)
        return JSONResponse(job.info(), status_code=202)

    async def live_add(request: Request) -> Response:
        data = await body(request)
        try:
            t = None if data.get("t") is None else int(data["t"])
            x, y = float(data["x"]), float(data["y"])
        except (KeyError, TypeError, ValueError):
            raise InputError("a point is {\"t\": frame, \"x\": px, \"y\": px}") from None
        session_of(request).live_job().add(t, x, y)
        return JSONResponse({"queued": True})

    async def live_drop(request: Request) -> Response:
        data = await body(request)
        session_of(request).live_job().drop(integer(data, "id"))
        return JSONResponse({"queued": True})

    async def stop(request: Request) -> Response:
        session_of(request).stop()
        return JSONResponse({"stopping": True})

    async def result(request: Request) -> Response:
        session = session_of(request)
        if session.result is None:
            return _error(InputError("nothing tracked yet"), 404)
        return JSONResponse(await run_in_threadpool(session.result.drawing))

    async def download(request: Request) -> Response:
        session, fmt = session_of(request), request.path_params["fmt"]
        res = session.result
        if res is None:
            return _error(InputError("nothing tracked yet"), 404)
        if fmt not in FILES:
            return _error(InputError(f"unknown format {fmt!r} (choose from: {', '.join(FILES)})"), 404)
        stem = Path(res.source).stem if res.kind == "track" else "live"
        name = f"{stem}_{res.tracker}_{FILES[fmt]}"
        return FileResponse(res.folder / FILES[fmt], filename=name)

    async def socket(websocket: WebSocket) -> None:
        try:
            session = registry.get(websocket.path_params["sid"])
        except NoSession:
            await websocket.close(code=4404)
            return
        await websocket.accept()
        closed = asyncio.Event()

        async def receive() -> None:
            with contextlib.suppress(Exception):
                while True:
                    if (await websocket.receive())["type"] == "websocket.disconnect":
                        break
            closed.set()

        listener = asyncio.create_task(receive())
        seen, frame_seen = -1, -1
        try:
            while not closed.is_set():
                if session.version != seen:
                    seen = session.version
                    await websocket.send_json({"type": "state", **session.state()})
                job = session.job
                if isinstance(job, LiveJob) and job.frame is not None and job.frame_version != frame_seen:
                    frame_seen, f = job.frame_version, job.frame
                    await websocket.send_json({"type": "frame", "t": f["t"], "ids": f["ids"], "points": f["points"],
                                               "width": job.width, "height": job.height,
                                               "jpeg": base64.b64encode(f["jpeg"]).decode("ascii")})
                await asyncio.sleep(PUSH_S)
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass
        finally:
            listener.cancel()

    async def on_input_error(request: Request, exc: InputError) -> Response:
        return _error(exc)

    async def on_missing(request: Request, exc: NoSession) -> Response:
        return _error(InputError("no such session (the server restarted?): reload the page"), 404)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        yield
        await run_in_threadpool(registry.close)

    api = "/api/s/{sid}"
    routes = [
        Route("/", page), Route("/api/config", config), Route("/api/sessions", new_session, methods=["POST"]),
        Route(f"{api}/upload", upload, methods=["POST"]), Route(f"{api}/open", open_path, methods=["POST"]),
        Route(api + "/frame/{t:int}", frame), Route(f"{api}/track", track, methods=["POST"]),
        Route(f"{api}/live", live, methods=["POST"]), Route(f"{api}/live/add", live_add, methods=["POST"]),
        Route(f"{api}/live/drop", live_drop, methods=["POST"]), Route(f"{api}/stop", stop, methods=["POST"]),
        Route(f"{api}/result", result), Route(api + "/download/{fmt}", download),
        WebSocketRoute(f"{api}/ws", socket), Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes, lifespan=lifespan,
                    exception_handlers={InputError: on_input_error, NoSession: on_missing})
    app.state.registry = registry
    return app
