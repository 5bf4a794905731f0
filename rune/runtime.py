"""Process-wide settings for a process that trains on the CPU."""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MAX_MMAP_THRESHOLD = 32 << 20  # glibc refuses larger values on 64-bit machines


def retain_freed_memory() -> bool:
    """Have glibc reuse freed blocks of up to 32 MiB instead of handing their pages back.

    glibc serves a block over its mmap threshold with fresh pages from the kernel and returns them
    when the block is freed, and each fresh page faults on first touch. A SAC update at the paper's
    size frees and reallocates activations and gradients of 0.25-1 MiB all the time: about 600 page
    faults, 0.6 ms of a 38 ms update on a 2-core machine. With the thresholds raised they come from
    the heap, which keeps its peak size. Returns False where the C library is not glibc.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _MAX_MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))
