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


def test_configure_sets_threads_and_leaves_the_allocator_alone_when_asked():
    before = torch.get_num_threads()
    try:
        runtime.configure(1, allocator=False)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
