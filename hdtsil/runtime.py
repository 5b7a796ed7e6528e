"""Process-level settings that make CPU training fast: threads, the C allocator, Ray's start.

:func:`configure` (torch threads, and :func:`tune_allocator`: glibc keeps freed memory in the
process, so the policy's large temporaries do not page-fault on every allocation) and
:func:`init_ray`.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
from typing import Any

import torch

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3


@functools.cache
def tune_allocator() -> bool:
    """Keep freed memory in the process, once per process; True if applied.

    A PPO minibatch of the trajectory-conditioned policy allocates and frees a few tensors of
    about 6 MB (the attention's (1024, 11, 128) intermediates) dozens of times. With glibc's
    defaults, memory freed at the top of the heap beyond 128 KB goes back to the kernel, so
    each of those tensors lands on fresh pages and pays a page fault per 4 KB before it is
    written: timed inside a PPO minibatch on the 2-core machine, a fresh (1024, 11, 128) outer
    product took 1.2 ms, against 0.3 ms with these settings (trim threshold 1 GB, 64 MB of
    padding on each heap growth, blocks up to 32 MB from the heap instead of their own
    mappings): the reuse a caching allocator gives, at the cost of not returning up to about
    1 GB of freed memory to the system while the process runs. On a C library other than glibc
    (``mallopt`` missing) it does nothing and returns False.
    """
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt if name else None
    except (OSError, AttributeError):
        mallopt = None
    if mallopt is None:
        return False
    settings = ((_M_MMAP_THRESHOLD, 32 << 20), (_M_TRIM_THRESHOLD, 1 << 30), (_M_TOP_PAD, 64 << 20))
    return all(mallopt(param, value) == 1 for param, value in settings)


@functools.cache
def native_bfloat16() -> bool:
    """Whether this processor has bfloat16 instructions (the ``avx512_bf16`` or ``amx_bf16``
    flag of ``/proc/cpuinfo``): where it has none, torch emulates bfloat16 and a CNN computes
    far slower in it than in float32 (measured on an AMD EPYC without them, a forward and
    backward of the Atari CNN on 128 frames: 1.38 s against 0.105 s,
    ``bench/results/cnn_encoder_amd.json``). False where the flags cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool({"avx512_bf16", "amx_bf16"} & flags)
    except OSError:
        pass
    return False


def configure(torch_threads: int, allocator: bool) -> None:
    """Set torch's intra-op threads and, when ``allocator``, :func:`tune_allocator`."""
    torch.set_num_threads(torch_threads)
    if allocator:
        tune_allocator()


def init_ray(address: str | None = None, num_cpus: int | None = None) -> Any:
    """Start (``address`` None: a local Ray on ``num_cpus`` CPUs) or join a Ray cluster, once
    per process; returns the ``ray`` module. Local workers run at the ordinary niceness 0:
    Ray's default of 15 makes them yield to everything else on the machine (a collector actor
    measured 25 times slower than the same code in the driver beside two busy processes)."""
    import ray

    if ray.is_initialized():
        return ray
    if address is None:
        os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    return ray
