"""`s3tracker serve` on the command line: without the serve extra, a bad --root, a port in
use and an unknown tracker are each one line on stderr and exit 2."""

from __future__ import annotations

import importlib.util
import socket

import pytest

from s3tracker.cli import main


def _refused(capsys, argv: list[str], *words: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("s3tracker: error: ") and all(w in err for w in words), err


def test_without_the_extra_it_says_what_to_install(monkeypatch, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "uvicorn" else real(name, *a))
    _refused(capsys, ["serve", "--port", "0"], "needs uvicorn", "pip install 's3tracker[serve]'")


def test_bad_root_port_in_use_and_unknown_tracker(tmp_path, capsys):
    pytest.importorskip("uvicorn", reason="the serve extra is not installed")
    _refused(capsys, ["serve", "--root", str(tmp_path / "absent")], "--root is not a folder")
    _refused(capsys, ["serve", "--tracker", "nope"], "unknown tracker 'nope'")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        _refused(capsys, ["serve", "--port", str(port)], f"cannot listen on 127.0.0.1:{port}")
