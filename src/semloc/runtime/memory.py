"""Keep freed memory in the process: the models' large tensors without page faults.

A dense network on a 640×480 image allocates and frees tensors of 20–160 MB per layer (ALIKED's
full-resolution maps). glibc's ``malloc`` serves every block above its mmap threshold (at most
32 MiB) with a fresh ``mmap`` and returns it with ``munmap`` on free, so each such tensor is
page-faulted in again on every image: the kernel zeroes every page it touches. On the two-core
machine this was 30 % of ALIKED's CPU time (docs/benchmarks.md, "ALIKED's detection and memory").

:func:`keep_freed_memory` tells glibc to serve every block from its heaps (``M_MMAP_MAX`` = 0) and
not to give freed memory back below 1 GiB of free space at the top (``M_TRIM_THRESHOLD``), so the
second image reuses the first one's pages. Results do not change (allocation only); the resident
size stays at the process's peak instead of falling between images. The CLI, the service and the
worker processes call it at start-up (through :func:`semloc.runtime.threads.apply_thread_policy`);
a program using semloc as a library may call it itself. ``SEMLOC_MALLOC=system`` keeps glibc's
defaults. On a C library other than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys

logger = logging.getLogger(__name__)

#: glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
#: free memory kept at the top of the heap before it is given back to the system
TRIM_THRESHOLD = 1 << 30
#: environment switch: "system" keeps the C library's defaults
ENV = "SEMLOC_MALLOC"

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Apply the allocation policy above once per process; True when glibc accepted it."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if os.environ.get(ENV, "").strip().lower() == "system" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        logger.debug("no mallopt in the C library: allocation policy unchanged")
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _applied = bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    logger.debug("glibc keeps freed memory (M_MMAP_MAX=0, M_TRIM_THRESHOLD=1 GiB): %s", _applied)
    return _applied
