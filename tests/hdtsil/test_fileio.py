"""Atomic file writes (hdtsil.state.files)."""

from __future__ import annotations

import os
import stat

import pytest

from hdtsil.state.files import atomic_write, atomic_write_bytes, atomic_write_text


def test_atomic_write_replaces_and_leaves_no_temp_files(tmp_path):
    target = tmp_path / "sub" / "f.txt"
    atomic_write_text(target, "one")
    atomic_write_text(target, "two")
    assert target.read_text() == "two"
    assert sorted(os.listdir(target.parent)) == ["f.txt"]


def test_atomic_write_failure_keeps_old_file(tmp_path):
    target = tmp_path / "f.txt"
    atomic_write_text(target, "old")

    def boom(f):
        f.write(b"partial")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        atomic_write(target, boom)
    assert target.read_text() == "old"
    assert sorted(os.listdir(tmp_path)) == ["f.txt"]


def test_atomic_write_bytes_creates_parent_and_round_trips(tmp_path):
    target = tmp_path / "a" / "b" / "blob.bin"
    data = bytes(range(256)) * 5000  # over 1 MiB: two chunks
    atomic_write_bytes(target, data)
    assert target.read_bytes() == data
    assert sorted(os.listdir(target.parent)) == ["blob.bin"]


def test_atomic_write_bytes_continues_short_writes(tmp_path, monkeypatch):
    real_write = os.write
    sizes = []

    def short_write(fd, chunk):  # the OS may write less than asked
        sizes.append(len(chunk))
        return real_write(fd, bytes(chunk)[:7])

    monkeypatch.setattr(os, "write", short_write)
    data = bytes(range(100))
    atomic_write_bytes(tmp_path / "f.bin", data, chunk=16)
    monkeypatch.setattr(os, "write", real_write)
    assert (tmp_path / "f.bin").read_bytes() == data
    assert max(sizes) == 16 and len(sizes) == 15  # ceil(100 / 7) calls, none over the chunk


def test_written_file_gets_the_mode_open_would_give(tmp_path):
    mask = os.umask(0o022)
    try:
        target = tmp_path / "out.bin"
        atomic_write_bytes(target, b"x")
        assert stat.S_IMODE(target.stat().st_mode) == 0o644
    finally:
        os.umask(mask)
