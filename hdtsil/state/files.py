"""Atomic file writes, shared by every part of the project that writes files.

A file is written to a temporary file in the same directory, flushed and fsynced, renamed over
the target with :func:`os.replace`, and the directory is fsynced so that the rename itself is
durable: a crash leaves either the old file or the new one, never half of one. The parent
directory is created when missing.

Standard library only, so that light packages (``maze_generator``) can use it without pulling
in torch.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

__all__ = ["atomic_write", "atomic_write_bytes", "atomic_write_text"]


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> None:
    """Write a file atomically: ``write(f)`` fills a temporary file that then replaces ``path``.

    If ``write`` raises, the temporary file is removed and any previous file at ``path`` is
    left as it was.
    """

    def fill(fd: int) -> None:
        with os.fdopen(fd, "wb", closefd=False) as f:  # flushed on leaving the block
            write(f)

    _replace_atomically(Path(path), fill)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, chunk: int = 1 << 20) -> None:
    """Write ``data`` to ``path`` atomically, straight to the file descriptor in ``chunk``-byte
    :func:`os.write` calls (no copy of ``data``; a short write is continued)."""

    def fill(fd: int) -> None:
        view = memoryview(data)
        pos = 0
        while pos < len(view):
            pos += os.write(fd, view[pos : pos + chunk])

    _replace_atomically(Path(path), fill)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def _replace_atomically(path: Path, fill: Callable[[int], None]) -> None:
    """``fill(fd)`` writes a temporary file in ``path``'s directory, which is fsynced and renamed
    over ``path``; the directory is then fsynced. On any error the temporary file is removed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        try:
            # mkstemp creates the file private (0600); give it the mode open() would have.
            os.fchmod(fd, 0o666 & ~_umask())
            fill(fd)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(directory: Path) -> None:
    """Make a rename durable (POSIX); a no-op where directories cannot be opened."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
