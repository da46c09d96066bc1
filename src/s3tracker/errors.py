"""The project's one user-facing error type and atomic output writing (any file, an npz)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator


class InputError(Exception):
    """A bad input (file, query, checkpoint, option). The CLI prints its message as one
    line on stderr and exits with status 2."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _output_folder(path: Path) -> Path:
    """The folder `path` will be written in, after checking that it can be; `InputError` if not."""
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise InputError(f"output folder does not exist: {parent}")
    if not parent.is_dir():
        raise InputError(f"output folder is not a folder (it is a file): {parent}")
    if not os.access(parent, os.W_OK):
        raise InputError(f"output folder is not writable: {parent}")
    if path.is_dir():
        raise InputError(f"output path is a folder, not a file: {path}")
    return parent


def check_writable(path: str | os.PathLike) -> None:
    """Fail now, with `InputError`, if `path` could not be written: its folder is missing,
    not a folder or not writable (tried by creating and removing a temporary file beside
    it, which also catches read-only file systems and root-proof folders). Neither
    creates nor changes `path` itself."""
    path = Path(path)
    parent = _output_folder(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=parent)
    except OSError as exc:
        raise InputError(f"cannot write in output folder {parent}: {exc.strerror or exc}") from None
    os.close(fd)
    os.unlink(tmp)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block
    succeeds, so a failure never leaves a half-written or destroyed output.

    `suffix` defaults to the target's own suffix (some writers choose the format by it).
    An `OSError` while writing (a full disk, a read-only file system) becomes an
    `InputError` naming `path`. The file gets the usual permissions (0666 less the umask),
    not the temporary file's 0600.
    """
    path = Path(path)
    parent = _output_folder(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=suffix or path.suffix, dir=parent)
    except OSError as exc:
        raise InputError(f"cannot write in output folder {parent}: {exc.strerror or exc}") from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_npz(path: str | os.PathLike, **arrays) -> None:
    """Write `arrays` (name -> array) into the npz `path` atomically (`atomic_output`)."""
    import numpy as np

    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)
