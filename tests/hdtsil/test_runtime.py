"""Tests of hdtsil.runtime: process settings for CPU training."""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

import pytest
import torch

from hdtsil import runtime


def _glibc() -> bool:
    return platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not _glibc(), reason="mallopt settings are glibc's")
def test_tune_allocator_applies_on_glibc_and_only_once():
    assert runtime.tune_allocator() is True
    assert runtime.tune_allocator() is True  # cached: the settings are applied once
    assert runtime.tune_allocator.cache_info().misses == 1
    # The C library really has the entry point the module calls.
    assert hasattr(ctypes.CDLL(ctypes.util.find_library("c")), "mallopt")


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
                     "uordblks", "fordblks", "keepcost")
    ]  # fmt: skip


@pytest.mark.skipif(not _glibc(), reason="mallopt settings are glibc's")
def test_tune_allocator_keeps_large_blocks_on_the_heap_and_untrimmed():
    """The settings take effect, not just return 1: after tuning, a 16 MB block (under the
    32 MB mmap threshold) comes from the heap, not a mapping of its own, and freeing it does
    not hand the top of the heap back to the kernel (trim threshold 1 GB)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    if not hasattr(libc, "mallinfo2"):
        pytest.skip("glibc before 2.33 has no mallinfo2")
    libc.mallinfo2.restype = _MallInfo2
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    assert runtime.tune_allocator() is True
    size = 16 << 20
    mapped = libc.mallinfo2().hblks
    block = libc.malloc(size)
    assert block
    try:
        ctypes.memset(block, 1, size)
        assert libc.mallinfo2().hblks == mapped  # no new mapping: from the heap
    finally:
        libc.free(block)
    assert libc.mallinfo2().keepcost >= size  # the freed top stays in the process


def test_configure_tunes_the_allocator_only_when_asked(monkeypatch):
    calls = []
    monkeypatch.setattr(runtime, "tune_allocator", lambda: calls.append(1) or True)
    before = torch.get_num_threads()
    try:
        runtime.configure(1, allocator=False)
        assert calls == []
        runtime.configure(2, allocator=True)
        assert calls == [1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_configure_sets_threads_and_leaves_the_allocator_alone_when_asked():
    before = torch.get_num_threads()
    try:
        runtime.configure(1, allocator=False)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
