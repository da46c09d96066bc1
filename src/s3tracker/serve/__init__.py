"""`s3tracker serve`: click to track in the browser (docs/serve.md).

A local web page over the trackers: open a recording (upload, or a path under `root`),
click query points on any frame, track on the CLI's own path (the same tracks as
`s3tracker track`, bitwise), play the result, download it (npz, CSV, STIR positions JSON);
or point it at a live source and add and drop points while it runs. Needs the `serve`
extra (`pip install 's3tracker[serve]'`).
"""

from __future__ import annotations

import importlib.util
import socket
from pathlib import Path

from s3tracker.errors import InputError

NEEDS = ("starlette", "uvicorn", "websockets")


def require() -> None:
    """`InputError` naming the extra to install when a package the server needs is absent."""
    missing = [name for name in NEEDS if importlib.util.find_spec(name) is None]
    if missing:
        raise InputError(f"s3tracker serve needs {', '.join(missing)}: pip install 's3tracker[serve]'")


def listen(host: str, port: int) -> socket.socket:
    """A listening TCP socket on host:port (port 0: any free one); `InputError` if it cannot be bound."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(64)
    except OSError as exc:
        sock.close()
        raise InputError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    return sock


def address(sock: socket.socket) -> str:
    """The page's URL for a listening socket."""
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


def serve(host: str = "127.0.0.1", port: int = 8000, root: str | Path | None = None, tracker: str = "s3",
          tracker_options: dict | None = None, timeout: float = 10.0) -> None:
    """Serve the page on host:port until Ctrl-C (prints its address once it listens); see
    `create_app` for the rest."""
    require()
    if root is not None and not Path(root).is_dir():
        raise InputError(f"--root is not a folder: {root}")
    import uvicorn

    from s3tracker.serve.app import create_app

    sock = listen(host, port)
    app = create_app(root=root, tracker=tracker, tracker_options=tracker_options, timeout=timeout)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    print(f"s3tracker serve: {address(sock)}  (Ctrl-C to stop)", flush=True)
    server.run(sockets=[sock])
