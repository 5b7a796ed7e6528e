"""A run directory: its file names, the lock that gives it to one process at a time, and the
provenance its ``config.json`` records.

:func:`lock_run_dir` takes an exclusive ``fcntl.flock`` on ``run.lock`` in the directory and
writes the holder (pid, host, start time, command line) into it as JSON; a second process gets
:class:`RunDirInUse` naming that holder. The kernel drops the lock when its process dies, so a
killed run leaves at most a stale file, which never blocks the next one.
"""

from __future__ import annotations

import fcntl
import json
import os
import shlex
import socket
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from hdtsil.state.provenance import code_provenance

__all__ = [
    "BUFFER_FILE",
    "CHECKPOINT_FILE",
    "CONFIG_FILE",
    "LOCK_FILE",
    "METRICS_FILE",
    "PROVENANCE_KEY",
    "SNAPSHOT_DIR",
    "RunDirInUse",
    "RunDirLock",
    "lock_run_dir",
    "provenance",
    "read_provenance",
    "run_dir_holder",
]

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.pt"
BUFFER_FILE = "buffer"
METRICS_FILE = "metrics.csv"
LOCK_FILE = "run.lock"
SNAPSHOT_DIR = "snapshots"
"""Where buffer snapshots go (``RunConfig.snapshot_every``): ``<name>_<steps>`` files."""

PROVENANCE_KEY = "provenance"
"""The top-level key of ``config.json`` that records which code wrote it (not a config field)."""


class RunDirInUse(RuntimeError):
    """Another process (or another thread of this one) holds the run directory."""

    def __init__(self, run_dir: Path, holder: Mapping[str, Any] | None) -> None:
        self.run_dir = run_dir
        self.holder = dict(holder) if holder else None
        if not holder:
            who = f"another process (its {LOCK_FILE} does not say which yet)"
        else:
            who = (
                f"pid {holder.get('pid')} on {holder.get('host')}, started "
                f"{holder.get('started')}: {holder.get('command')}"
            )
            if holder.get("pid") == os.getpid() and holder.get("host") == socket.gethostname():
                who = f"another thread of this process ({who})"
        super().__init__(
            f"run directory {run_dir} is in use by {who}; wait for it to end or stop it"
        )


@dataclass
class _Held:
    fd: int
    path: Path
    thread: int
    holder: dict[str, Any]
    count: int = 1


_held: dict[str, _Held] = {}
_guard = threading.Lock()


def _holder() -> dict[str, Any]:
    argv = getattr(sys, "orig_argv", None) or [sys.executable, *sys.argv]
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": shlex.join(argv),
    }


def _read_holder(fd: int) -> dict[str, Any] | None:
    try:
        data = json.loads(os.pread(fd, 1 << 16, 0).decode("utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _open_locked(path: Path) -> int:
    """An fd of ``path`` holding its exclusive flock (RunDirInUse when another has it)."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise RunDirInUse(path.parent, holder) from None
        except BaseException:
            os.close(fd)
            raise
        # A holder removes the file when it lets go: the lock must be on the file now there.
        try:
            now, ours = os.stat(path), os.fstat(fd)
            if (now.st_dev, now.st_ino) == (ours.st_dev, ours.st_ino):
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)


class RunDirLock:
    """This process's hold on a run directory (a context manager); see :func:`lock_run_dir`."""

    def __init__(self, key: str) -> None:
        self._key: str | None = key

    def release(self) -> None:
        """Let go (once; later calls do nothing). The last hold removes ``run.lock``."""
        with _guard:
            key, self._key = self._key, None
            if key is None:
                return
            held = _held[key]
            held.count -= 1
            if held.count:
                return
            del _held[key]
            try:
                now, ours = os.stat(held.path), os.fstat(held.fd)
                if (now.st_dev, now.st_ino) == (ours.st_dev, ours.st_ino):
                    held.path.unlink()  # while still locked, so no one else holds this file
            except OSError:
                pass
            os.close(held.fd)

    def __enter__(self) -> RunDirLock:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()


def lock_run_dir(run_dir: str | os.PathLike[str]) -> RunDirLock:
    """Hold the (existing) directory ``run_dir`` for this process until the returned lock is
    released; :class:`RunDirInUse` naming the holder when another process holds it. Nested
    holds by the same thread share the lock (the command line holds the directory around the
    driver, which holds it too)."""
    run_dir = Path(run_dir)
    key = os.path.realpath(run_dir)
    with _guard:
        held = _held.get(key)
        if held is not None:
            if held.thread != threading.get_ident():
                raise RunDirInUse(run_dir, held.holder)
            held.count += 1
            return RunDirLock(key)
        path = run_dir / LOCK_FILE
        fd = _open_locked(path)
        holder = _holder()
        try:
            data = (json.dumps(holder) + "\n").encode("utf-8")
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
        except OSError:
            os.close(fd)
            raise
        _held[key] = _Held(fd, path, threading.get_ident(), holder)
        return RunDirLock(key)


def run_dir_holder(run_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The holder record (pid, host, started, command) of the process holding ``run_dir``
    now, or None when none does (no ``run.lock``, or a stale one a dead process left). Probes
    the lock without taking it for long: a free lock is released at once."""
    path = Path(run_dir) / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:  # held: its record is the holder's
            return _read_holder(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def read_provenance(config_path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The provenance a ``config.json`` records; None when it records none (or cannot be
    read)."""
    try:
        data = json.loads(Path(config_path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    value = data.get(PROVENANCE_KEY) if isinstance(data, dict) else None
    return dict(value) if isinstance(value, dict) else None


def provenance(resumed_from: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What ``config.json`` records: this code's commit, clean tree and version; for a run
    resumed from a checkpoint also ``first_commit`` and ``first_clean``, those of the code
    that started it (``resumed_from``: the provenance its config.json held, empty when it
    held none: None then)."""
    record = code_provenance()
    if resumed_from is not None:
        record["first_commit"] = resumed_from.get("first_commit", resumed_from.get("commit"))
        record["first_clean"] = resumed_from.get("first_clean", resumed_from.get("clean"))
    return record
